"""A ``geomprompt`` process held at a chosen file write and killed there (``SIGKILL``).

Used by the kill-and-resume tests of ``sweep`` and ``demo``. The process is started with a
``sitecustomize`` module (:data:`HOOKS`, written by :func:`hooks_folder`) on ``PYTHONPATH`` that
wraps ``os.replace``, the last step of every atomic write of the package
(:func:`geomprompt.utils.atomic_write`): each file that lands in a folder named
``GP_HOLD_DIR`` is logged to ``GP_HOLD_LOG``, and after the ``GP_HOLD_AFTER``-th one the process
holds (writes ``GP_HOLD_MARK`` and sleeps) for the test to kill it; with ``GP_HOLD_NEXT=1`` it
holds instead after the next file written anywhere else (inside the work that comes next). The
library has no test hook.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HOOKS = """
import os

if os.environ.get("GP_HOLD_MARK"):
    import time

    _mark = os.environ["GP_HOLD_MARK"]
    _folder = os.environ["GP_HOLD_DIR"]
    _log = os.environ["GP_HOLD_LOG"]
    _after = int(os.environ.get("GP_HOLD_AFTER", "0"))
    _next = os.environ.get("GP_HOLD_NEXT") == "1"
    _replace = os.replace
    _count = 0
    _armed = False

    def _hold(dst):
        with open(_mark + ".part", "w") as f:
            f.write(dst)
        _replace(_mark + ".part", _mark)
        time.sleep(300)

    def _replace_and_count(src, dst, *args, **kwargs):
        global _count, _armed
        result = _replace(src, dst, *args, **kwargs)
        dst = os.fspath(dst)
        if os.path.basename(os.path.dirname(dst)) == _folder:
            _count += 1
            with open(_log, "a") as f:
                f.write(os.path.basename(dst) + "\\n")
            if _count == _after:
                if not _next:
                    _hold(dst)
                _armed = True
        elif _armed:
            _hold(dst)
        return result

    os.replace = _replace_and_count
"""


def hooks_folder(root: Path) -> Path:
    """A folder holding the ``sitecustomize`` of :data:`HOOKS`."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "sitecustomize.py").write_text(HOOKS)
    return root


class Held:
    """``python ARGS...`` in a new session, writing its logs to ``logs``.

    ``folder``: the name of the folder whose file writes are counted; ``after``: hold after
    that many (0: never), or with ``then=True`` after the next file written elsewhere.
    """

    def __init__(
        self,
        args: list[str],
        logs: Path,
        hooks: Path,
        folder: str,
        after: int = 0,
        then: bool = False,
    ):
        self.logs = logs
        logs.mkdir(parents=True)
        self.mark, self.written = logs / "held", logs / "written"
        env = {
            **os.environ,
            "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(hooks), os.environ.get("PYTHONPATH", "")]),
            "GP_HOLD_MARK": str(self.mark),
            "GP_HOLD_DIR": folder,
            "GP_HOLD_LOG": str(self.written),
            "GP_HOLD_AFTER": str(after),
            "GP_HOLD_NEXT": "1" if then else "0",
        }
        self.stdout = open(logs / "stdout", "w")  # noqa: SIM115
        self.stderr = open(logs / "stderr", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, *args],
            env=env,
            stdout=self.stdout,
            stderr=self.stderr,
            start_new_session=True,  # killed as a group: any worker process goes with it
        )

    def output(self) -> str:
        self.stdout.flush()
        self.stderr.flush()
        return (self.logs / "stdout").read_text() + (self.logs / "stderr").read_text()[-3000:]

    def files_written(self) -> list[str]:
        """The names of the files this process wrote into the counted folder, in order."""
        return self.written.read_text().split() if self.written.exists() else []

    def kill_when_held(self, timeout: float = 240) -> str:
        """Wait until the process holds, then SIGKILL its group; returns the file it held at."""
        end = time.monotonic() + timeout
        while not self.mark.exists():
            if self.proc.poll() is not None:
                pytest.fail(f"ended (rc {self.proc.returncode}) before it held:\n{self.output()}")
            if time.monotonic() > end:
                self.close()
                pytest.fail(f"did not hold within {timeout} s:\n{self.output()}")
            time.sleep(0.05)
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        assert self.proc.returncode == -signal.SIGKILL
        return self.mark.read_text()

    def finish(self, timeout: float = 240) -> str:
        """Wait for a clean exit; returns what the process printed."""
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.close()
            raise
        assert rc == 0, self.output()
        return self.output()

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.stdout.close()
        self.stderr.close()
