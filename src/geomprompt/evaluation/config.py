"""Configs of ``geomprompt eval`` and ``geomprompt sweep``: the flags, the YAML keys and the
keywords of :func:`~geomprompt.evaluation.evaluate.evaluate` / :func:`~.sweep.run_sweep`.

A test checks that every :class:`EvalOptions` field is a keyword of ``evaluate`` with the same
default, so the command and the library function cannot drift apart.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from geomprompt.config import (
    RECORDED,
    data_field,
    device_field,
    force_field,
    option,
    out_field,
    precision_field,
    prompt_checkpoint_field,
    recovery_checkpoint_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
    workers_field,
)
from geomprompt.constants import EVAL_PROTOCOLS

__all__ = ["DEFAULT_SEVERITIES", "EvalConfig", "EvalOptions", "SweepConfig"]

DEFAULT_SEVERITIES: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


@dataclass
class EvalOptions:
    """What every evaluation takes: the data, the frozen segmenter and the protocol."""

    data: str | None = data_field()
    segmenter: str | None = segmenter_field(help=RECORDED)
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(required=True)
    protocol: str | None = option(
        None,
        "inference protocol: dformer, authors, geminifusion or single (none: the segmenter "
        "family's protocol in the paper)",
        choices=EVAL_PROTOCOLS,
    )
    scales: list[float] | None = option(None, "test-time scales, e.g. 0.5,1,1.5 (none: protocol's)")
    flip: bool | None = option(None, "add flipped passes (none: the protocol's choice)")
    short_side: int | None = option(None, "geminifusion protocol: short side (none: 480)")
    split: str = option("test", "split file to evaluate")
    max_images: int | None = option(None, "evaluate only the first N images (none: all)")
    device: str = device_field()
    precision: str = precision_field()
    seed: int = seed_field(
        "evaluation seed: corruption draws and DFormer's NMF bases (0: authors')"
    )
    workers: int = workers_field()
    progress: bool = option(True, "progress bars")

    def check(self) -> None:
        """Ranges of the settings every evaluation takes (see
        :func:`geomprompt.config.check_config`)."""
        from geomprompt import checks as c

        c.at_least(self, 1, "max_images")
        c.at_least(self, 0, "workers", "seed")
        c.positive(self, "scales")
        if self.scales is not None and not self.scales:
            raise ValueError("--scales: expected at least one positive scale, e.g. 0.5,1,1.5")


@dataclass
class EvalConfig(EvalOptions):
    """``geomprompt eval``: one depth source under one protocol -> one result JSON."""

    depth_source: str | None = option(
        None, "what feeds the depth input (see --help)", required=True
    )
    prompt_checkpoint: str | None = prompt_checkpoint_field()
    recovery_checkpoint: str | None = recovery_checkpoint_field()
    corruption: str | None = option(
        None, "broken / recovery / auto: the corruption (e.g. quantize); auto: also stream"
    )
    router: str | None = option(
        None, "auto: router folder or router.json of `geomprompt fit-router` (none: default rules)"
    )
    severity: float | None = option(None, "broken / recovery: severity in [0, 1]")
    depth_model: str | None = option(
        None, "da2*: local model folder or cached HF id; metric3d: the ONNX file"
    )
    focal: float | None = option(None, "metric3d: focal length in pixels (none: 518.86)")
    examples: int = option(0, "save N examples for figures (.examples.npz beside the result)")
    label: str | None = option(None, "tag stored in the result (e.g. an ablation name)")
    out: str | None = out_field(
        "result JSON to write (the resolved config goes beside it as .config.yaml)"
    )
    force: bool = force_field("replace a result already at --out (and its .config.yaml)")

    def check(self) -> None:
        from geomprompt import checks as c

        super().check()
        c.in_range(self, 0, 1, "severity")
        c.at_least(self, 0, "examples")
        if self.router is not None and self.depth_source != "auto":
            raise ValueError("--router is read by --depth-source auto only: drop it or use auto")
        c.positive(self, "focal")


@dataclass
class SweepConfig(EvalOptions):
    """``geomprompt sweep``: corruptions x severities, degraded depth vs Recovery."""

    recovery_checkpoint: str | None = recovery_checkpoint_field()
    corruptions: list[str] | None = option(None, "corruptions to sweep (none: all seven)")
    severities: list[float] = option(list(DEFAULT_SEVERITIES), "severities per corruption")
    sources: list[str] = option(["broken", "recovery"], "corrupted-depth sources to compare")
    references: list[str] = option(
        [],
        "clean reference lines: gt, zeros or the handcrafted luminance, laplacian, scharr, canny",
    )
    resume: bool = option(True, "reuse cells already computed with the same settings")
    figure: bool = option(True, "draw robustness.png")
    out: str | None = out_field("output folder (cells/, sweep.json, sweep.csv, robustness.png)")
    force: bool = force_field(
        "with --no-resume: replace the results an earlier sweep left at --out"
    )

    def check(self) -> None:
        from geomprompt import checks as c

        super().check()
        c.in_range(self, 0, 1, "severities")
        if not self.severities:
            raise ValueError("--severities: expected at least one severity in [0, 1], e.g. 0.5")
        bad = [s for s in self.sources if s not in ("broken", "recovery")]
        if bad:
            raise ValueError(f"--sources takes broken and/or recovery, got {bad}")
        if not self.sources:
            raise ValueError("--sources: expected broken and/or recovery")
        if self.corruptions is not None and not self.corruptions:
            raise ValueError("--corruptions: expected at least one corruption (none given: all)")
        from geomprompt.baselines.sources import source_names

        allowed = source_names("reference", "control")
        bad = [r for r in self.references if r not in allowed]
        if bad:
            import difflib

            close = difflib.get_close_matches(bad[0], allowed, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(
                f"--references {','.join(bad)}{hint}: a sweep draws clean references that need "
                f"no model: {', '.join(allowed)}; evaluate the others with `geomprompt eval` "
                "and pass both to `geomprompt report`"
            )


def evaluate_kwargs(cfg: EvalOptions) -> dict[str, Any]:
    """The :class:`EvalOptions` part of ``cfg`` as keywords of ``evaluate``."""
    names = [f.name for f in dataclasses.fields(EvalOptions)]
    return {name: getattr(cfg, name) for name in names}
