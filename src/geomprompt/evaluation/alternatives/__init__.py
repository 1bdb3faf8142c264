"""``geomprompt alternatives``: what a user whose depth sensor fails can do, measured side by side.

* :mod:`~.config`: :class:`AlternativesConfig` (flags, YAML keys, ``config.yaml``);
* :mod:`~.compute`: every alternative on every frame of a split, per depth condition;
* :mod:`~.hold`: holding the last good depth frame of a sequence;
* :mod:`~.table`: the rows, their costs, the Markdown table and the summary in words;
* :mod:`~.commands`: the command.

See docs/alternatives.md.
"""

from __future__ import annotations

from geomprompt.evaluation.alternatives.config import AlternativesConfig
from geomprompt.evaluation.alternatives.table import (
    ROW_KEYS,
    alternatives_markdown,
    alternatives_summary,
)

__all__ = [
    "ROW_KEYS",
    "AlternativesConfig",
    "alternatives_markdown",
    "alternatives_summary",
    "run_alternatives",
]


def run_alternatives(cfg: AlternativesConfig) -> dict:
    """Measure every alternative ``cfg`` gives on its dataset and write ``OUT/alternatives.json``,
    ``OUT/alternatives.md`` and ``OUT/config.yaml``; returns ``alternatives.json``'s content
    (see :func:`geomprompt.evaluation.alternatives.compute.run_alternatives`)."""
    from geomprompt.evaluation.alternatives.compute import run_alternatives as run

    return run(cfg)
