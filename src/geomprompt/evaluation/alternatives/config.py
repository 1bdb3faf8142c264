"""The config of ``geomprompt alternatives``: its flags, YAML keys and the ``config.yaml`` written
beside its table."""

from __future__ import annotations

from dataclasses import dataclass

from geomprompt.config import (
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

__all__ = ["AlternativesConfig"]

#: The corruption columns measured when ``--corruptions`` is not given.
DEFAULT_CORRUPTIONS = ["quantize", "dropout", "noise"]


@dataclass
class AlternativesConfig:
    """``geomprompt alternatives``: the frozen RGB-D segmenter fed its sensor depth, the
    missing-depth input, GeomPrompt, GeomPrompt-Recovery or the router's choice per frame, next
    to a model retrained with modality dropout, an RGB-only model and (on sequences) the last
    good depth frame held; mIoU per depth condition and what each alternative costs."""

    data: str | None = data_field()
    segmenter: str | None = segmenter_field(required=True)
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(
        required=True, help="the frozen RGB-D segmenter's weights (official file, ours or a run)"
    )
    prompt_checkpoint: str | None = prompt_checkpoint_field(required=True)
    recovery_checkpoint: str | None = recovery_checkpoint_field(required=True)
    router: str | None = option(
        None, "router folder or router.json from `geomprompt fit-router` (none: default rules)"
    )
    dropout_checkpoint: str | None = option(
        None,
        "a `geomprompt train-segmenter --modality-dropout P` run of the same segmenter (none: "
        "leave its row out)",
    )
    rgb_only_checkpoint: str | None = option(
        None,
        "a `geomprompt train-segmenter --depth-input zeros` run of the same segmenter (none: "
        "leave its row out)",
    )
    sequences: str | None = option(
        None,
        "a folder written by `geomprompt synth --sequences`: adds its sequences' own depth "
        "failures as a column and the row that holds the last good depth frame",
        metavar="DIR",
    )
    corruptions: list[str] = option(
        DEFAULT_CORRUPTIONS, "corruptions measured, one column each (`geomprompt corruptions`)"
    )
    severity: float = option(0.5, "severity of every corruption column, in [0, 1]")
    split: str = option("test", "split file of --data (and of --sequences)")
    protocol: str | None = option(
        None,
        "inference protocol: dformer, authors, geminifusion or single (none: the segmenter "
        "family's protocol in the paper)",
        choices=EVAL_PROTOCOLS,
    )
    max_images: int | None = option(None, "use only the first N images (none: all)")
    seed: int = seed_field("evaluation seed: corruption draws, NMF bases (0: default)")
    device: str = device_field()
    precision: str = precision_field()
    workers: int = workers_field()
    progress: bool = option(True, "progress bars")
    out: str | None = out_field("output folder (alternatives.json, alternatives.md, config.yaml)")
    force: bool = force_field()

    def check(self) -> None:
        from geomprompt import checks as c
        from geomprompt.corruptions import CORRUPTIONS

        c.in_range(self, 0, 1, "severity")
        c.at_least(self, 1, "max_images")
        c.at_least(self, 0, "seed", "workers")
        unknown = [k for k in self.corruptions if k not in CORRUPTIONS]
        if unknown:
            raise ValueError(
                f"--corruptions {','.join(self.corruptions)}: {', '.join(unknown)} is not a "
                f"corruption; choose from {', '.join(CORRUPTIONS)}"
            )
        if len(set(self.corruptions)) != len(self.corruptions):
            raise ValueError(
                f"--corruptions {','.join(self.corruptions)}: a corruption is named twice"
            )
