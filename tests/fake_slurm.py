"""A SLURM that runs on this machine: ``sbatch``, ``srun``, ``sacct``, ``squeue``, ``scancel``
and ``scontrol requeue`` as submitit calls them, answering as SLURM does.

:func:`install` writes one-line shell wrappers named after the tools into a folder (put it first
on ``PATH``); each runs this file with the tool's name. State lives in ``$FAKE_SLURM_STATE``:
``ID.json`` per job (its state and start/end times), ``ID.sh`` (the script sbatch was given),
``ID.tasks`` (the pids of its tasks, for ``scancel --signal``).

- ``sbatch SCRIPT``: reads its ``#SBATCH`` lines, prints ``Submitted batch job ID`` and runs the
  script in the background (``run``) with SLURM's variables; the job is ``PENDING`` while a file
  ``hold`` is in the state folder, then ``RUNNING``, then
  ``COMPLETED`` or ``FAILED`` by its exit code, or ``REQUEUED`` and run again after
  ``scontrol requeue``.
- ``srun ... --output O --error E CMD``: ``--ntasks-per-node`` tasks of CMD with
  ``SLURM_PROCID`` / ``SLURM_LOCALID``, their output in ``O`` / ``E`` (``%j``, ``%t`` replaced).
- ``sacct -o JobID,State,NodeList --parsable2 -j ID ...``, ``squeue -h -j ID -o %T``.
- ``scancel ID`` (``CANCELLED``), ``scancel ID --signal SIG`` (to its tasks).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

TOOLS = ("sbatch", "srun", "sacct", "squeue", "scancel", "scontrol")


def install(bin_dir: Path, state: Path) -> None:
    """Write the tools into ``bin_dir`` (state kept in ``state``)."""
    bin_dir.mkdir(parents=True, exist_ok=True)
    state.mkdir(parents=True, exist_ok=True)
    for tool in TOOLS:
        path = bin_dir / tool
        path.write_text(
            f'#!/bin/sh\nFAKE_SLURM_STATE="{state}" exec "{sys.executable}" "{__file__}" '
            f'{tool} "$@"\n'
        )
        path.chmod(0o755)


def _state() -> Path:
    return Path(os.environ["FAKE_SLURM_STATE"])


def _job(jid: str) -> dict:
    return json.loads((_state() / f"{jid}.json").read_text())


def _save(jid: str, **changes) -> None:
    path = _state() / f"{jid}.json"
    record = {**json.loads(path.read_text()), **changes} if path.exists() else changes
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(record))
    tmp.replace(path)


def _options(script: str) -> dict[str, str]:
    out = {}
    for line in script.splitlines():
        if line.startswith("#SBATCH --"):
            key, _, value = line[len("#SBATCH --") :].partition("=")
            out[key] = value
    return out


def sbatch(args: list[str]) -> int:
    script = Path(args[-1]).read_text()
    ids = sorted(int(p.stem) for p in _state().glob("*.json"))
    jid = str((ids[-1] + 1) if ids else 1000)
    (_state() / f"{jid}.sh").write_text(script)
    _save(jid, State="PENDING", options=_options(script), restarts=0)
    subprocess.Popen(
        [sys.executable, __file__, "run", jid],
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    print(f"Submitted batch job {jid}")
    return 0


def run(args: list[str]) -> int:
    jid = args[0]
    options = _job(jid)["options"]
    tasks = int(options.get("ntasks-per-node", "1")) * int(options.get("nodes", "1"))
    env = {
        **os.environ,
        "SLURM_JOB_ID": jid,
        "SLURM_NTASKS": str(tasks),
        "SLURM_JOB_NUM_NODES": options.get("nodes", "1"),
        "SLURM_NODEID": "0",
        "SLURM_JOB_NODELIST": "localhost",
    }
    while (_state() / "hold").exists():  # a full cluster: the job waits in the queue
        time.sleep(0.1)
    while True:
        _save(jid, State="RUNNING", start=time.time(), requeue=False)
        code = subprocess.call(["bash", str(_state() / f"{jid}.sh")], env=env)
        job = _job(jid)
        if job["State"] == "CANCELLED":
            return 0
        if job.get("requeue"):
            _save(jid, State="REQUEUED", restarts=job["restarts"] + 1)
            continue
        _save(jid, State="COMPLETED" if code == 0 else "FAILED", end=time.time())
        return 0


def srun(args: list[str]) -> int:
    flags: dict[str, str] = {}
    while args and args[0].startswith("--"):
        key = args.pop(0)[2:]
        if key == "unbuffered":
            continue
        flags[key] = args.pop(0)
    jid, tasks = os.environ["SLURM_JOB_ID"], int(os.environ["SLURM_NTASKS"])
    procs = []
    for rank in range(tasks):
        env = {**os.environ, "SLURM_PROCID": str(rank), "SLURM_LOCALID": str(rank)}
        names = {k: flags[k].replace("%j", jid).replace("%t", str(rank)) for k in flags}
        out = open(names["output"], "a")
        err = open(names["error"], "a") if "error" in names else out
        procs.append(subprocess.Popen(args, env=env, stdout=out, stderr=err))
    (_state() / f"{jid}.tasks").write_text(" ".join(str(p.pid) for p in procs))
    codes = [p.wait() for p in procs]
    return max(codes, key=abs)


def sacct(args: list[str]) -> int:
    ids = [args[i + 1] for i, a in enumerate(args) if a == "-j"]
    print("JobID|State|NodeList")
    for jid in ids:
        if (_state() / f"{jid}.json").exists():
            print(f"{jid}|{_job(jid)['State']}|localhost")
    return 0


def squeue(args: list[str]) -> int:
    jid = args[args.index("-j") + 1]
    print(_job(jid)["State"])
    return 0


def scancel(args: list[str]) -> int:
    jid = args[0]
    if "--signal" in args:
        sig = args[args.index("--signal") + 1]
        sig = getattr(signal, sig if sig.startswith("SIG") else f"SIG{sig}")
        for pid in (_state() / f"{jid}.tasks").read_text().split():
            os.kill(int(pid), sig)
        return 0
    _save(jid, State="CANCELLED", end=time.time())
    for pid in (_state() / f"{jid}.tasks").read_text().split():
        try:
            os.kill(int(pid), signal.SIGKILL)
        except ProcessLookupError:
            pass
    return 0


def scontrol(args: list[str]) -> int:
    if args[0] != "requeue":
        print(f"scontrol {args[0]}: not in this fake", file=sys.stderr)
        return 1
    _save(args[1], requeue=True)
    return 0


if __name__ == "__main__":
    sys.exit(globals()[sys.argv[1]](sys.argv[2:]))
