"""``geomprompt recover``: repair an MCAP recording cut short (e.g. a ``predict`` run killed
while writing it) into a valid file with its summary and index.

    geomprompt recover run_seg.mcap                      # -> run_seg.recovered.mcap
    geomprompt recover pred/clip/clip.mcap --out clip_fixed.mcap

The input is only read. ``predict --resume`` continues a killed recording run instead
(docs/recordings.md).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from geomprompt.config import add_config_arguments, config_from_args, force_field, option

__all__ = ["COMMANDS", "RecoverConfig", "run_recover"]


@dataclass
class RecoverConfig:
    """``geomprompt recover FILE``: the readable messages of an MCAP file as a valid one."""

    file: str | None = option(
        None, "the MCAP file to repair (positional)", required=True, positional=True,
        metavar="FILE",
    )  # fmt: skip
    out: str | None = option(None, "the repaired file to write (none: FILE.recovered.mcap)")
    force: bool = force_field("replace an existing --out")


def recovered_name(path: Path) -> Path:
    """Where ``recover`` writes by default: ``NAME.recovered.mcap`` beside ``NAME.mcap``."""
    return path.with_name(f"{path.stem}.recovered.mcap")


def run_recover(cfg: RecoverConfig) -> Path:
    """Repair ``cfg.file`` into ``cfg.out``; prints what was kept; returns the written path."""
    from geomprompt import checks
    from geomprompt.outputs import check_apart, claim, in_folder
    from geomprompt.recordings.recover import recover_mcap

    src = Path(str(cfg.file))
    if src.is_dir():
        found = sorted(src.glob("*.mcap"))
        hint = f": give its {found[0]}" if len(found) == 1 else ""
        raise ValueError(f"FILE {src} is a folder; expected an .mcap file{hint}")
    if not src.is_file():
        raise FileNotFoundError(f"FILE {src} does not exist")
    out = Path(cfg.out) if cfg.out else recovered_name(src)
    checks.output_file("--out", out, "fixed.mcap")
    check_apart([("--out", out)], [("FILE", src)], whole=True)
    in_folder("--out", out)
    claim([out], cfg.force)
    scan = recover_mcap(src, out)
    state = "it ended properly" if scan.complete else f"reading stopped there: {scan.stopped}"
    print(f"recovered {scan.count} messages of {src} into {out} ({state})")
    return out


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, RecoverConfig)


def _run(args: argparse.Namespace) -> int:
    run_recover(config_from_args(args, RecoverConfig))
    return 0


COMMANDS = {
    "recover": (
        "repair an MCAP recording cut short (a killed run) into a valid file",
        _add,
        _run,
    ),
}
