"""How settings are named to users: a config field as its command-line flag, and the first line
of the ``config.yaml`` each command writes. Shared by :mod:`geomprompt.config` and
:mod:`geomprompt.outputs` (which :mod:`geomprompt.config` uses)."""

from __future__ import annotations

__all__ = ["HEADER", "dump_header", "flag"]

#: The first line of every ``config.yaml`` written here: which command's settings it holds.
HEADER = "# geomprompt {command}: the resolved settings (a --config file for it)\n"


def flag(name: str) -> str:
    """A field name as its flag: ``batch_size`` -> ``--batch-size``."""
    return "--" + name.replace("_", "-")


def dump_header(command: str) -> str:
    """The first line of the ``config.yaml`` of ``command``."""
    return HEADER.format(command=command)
