"""TensorBoard scalars of a training run, written to ``RUN/tb/`` when ``tensorboard`` is installed.

TensorBoard comes with the ``train`` extra (``pip install -e ".[train]"``). Without it a run
trains all the same, writes no ``tb/`` logs, and says so in one line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["NO_TENSORBOARD", "ScalarLog"]

#: What a run prints when the ``tensorboard`` package cannot be imported.
NO_TENSORBOARD = (
    "geomprompt: tensorboard is not installed, so this run writes no TensorBoard logs "
    '(pip install -e ".[train]" adds them)'
)


class ScalarLog:
    """``log.add(tag, value, step)`` into ``folder`` (TensorBoard event files).

    Args:
        folder: where the event files go; ``None`` (e.g. on ranks other than 0) logs nothing.
    """

    def __init__(self, folder: Path | None) -> None:
        self._writer: Any = None
        if folder is None:
            return
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            print(NO_TENSORBOARD)
            return
        self._writer = SummaryWriter(str(folder))

    @property
    def enabled(self) -> bool:
        """Whether scalars are written."""
        return self._writer is not None

    def add(self, tag: str, value: float, step: int) -> None:
        """One scalar (nothing when disabled)."""
        if self._writer is not None:
            self._writer.add_scalar(tag, value, step)

    def add_all(self, prefix: str, values: dict[str, float], step: int) -> None:
        """``prefix/name`` for every ``name: value`` of ``values``."""
        for k, v in values.items():
            self.add(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
