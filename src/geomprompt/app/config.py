"""The config of ``geomprompt app``: where its models come from and where it serves.

The model flags are those of ``geomprompt predict`` (:class:`~geomprompt.predict.config.
PredictConfig`: ``--segmenter``, ``--segmenter-checkpoint``, ``--prompt-checkpoint``,
``--recovery-checkpoint``, ``--router``, ``--device``, ``--precision``, ``--seed``), or one
``--demo DIR`` that stands for all of them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from geomprompt.config import data_field, option
from geomprompt.predict.config import PredictConfig

__all__ = ["LOCAL_HOST", "AppConfig"]

#: The address served by default: this machine only.
LOCAL_HOST = "127.0.0.1"


def _as_in_predict(name: str, required: bool | None = None, help: str | None = None) -> Any:
    """The field ``name`` of ``predict``'s config (same flag, type and default); ``required``
    and ``help`` override whether it must be given and its help line."""
    f = PredictConfig.__dataclass_fields__[name]
    meta = dict(f.metadata)
    if required is not None:
        meta["required"] = required
    if help is not None:
        meta["help"] = help
    if f.default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=f.default_factory, metadata=meta)
    return dataclasses.field(default=f.default, metadata=meta)


@dataclass
class AppConfig:
    """``geomprompt app``: a local web app to break a frame's depth and watch each route
    repair it."""

    demo: str | None = option(
        None,
        "a folder written by `geomprompt demo` (its data, segmenters, GeomPrompt, Recovery "
        "and router); or give the checkpoint flags and --data",
    )
    demo_segmenter: str | None = option(
        None, "--demo: which of the demo's segmenters to serve (none: the first)"
    )
    segmenter: str | None = _as_in_predict("segmenter", required=False)
    segmenter_checkpoint: str | None = _as_in_predict("segmenter_checkpoint", required=False)
    prompt_checkpoint: str | None = _as_in_predict(
        "prompt_checkpoint", help="GeomPrompt checkpoint (the route that replaces the depth)"
    )
    recovery_checkpoint: str | None = _as_in_predict(
        "recovery_checkpoint", help="GeomPrompt-Recovery checkpoint (the route that repairs it)"
    )
    router: str | None = _as_in_predict(
        "router",
        help="the folder (or router.json) of `geomprompt fit-router` (none: default rules)",
    )
    data: str | None = data_field(
        required=False, help="dataset whose test frames the app shows (--demo: the demo's own)"
    )
    split: str = option("test", "the split of --data whose frames the app shows")
    stream_frames: int = option(48, "frames of the mixed-failure stream the player plays")
    burst: float = option(
        1.0, "mean run length of a condition in the stream (1: every frame drawn on its own)"
    )
    host: str = option(
        LOCAL_HOST, "address to serve on (another than 127.0.0.1 is reachable from elsewhere)"
    )
    port: int = option(7860, "port to serve on (0: a free port)")
    cache: int = option(64, "settings of frames kept computed (least recently used dropped)")
    device: str = _as_in_predict("device")
    precision: str = _as_in_predict("precision")
    seed: int = _as_in_predict("seed")

    def check(self) -> None:
        """Ranges of the settings and the flags that go together."""
        from geomprompt import checks as c

        c.at_least(self, 0, "port", "seed")
        c.at_least(self, 1, "stream_frames", "cache", "burst")
        if self.port > 65535:
            raise ValueError(f"--port {self.port}: expected a port in 0..65535 (0: a free one)")
        given = [n for n in _MODEL_FLAGS if getattr(self, n) is not None]
        if self.demo is not None and given:
            flags = ", ".join(c.flag(n) for n in given)
            raise ValueError(f"--demo brings its own models and data: drop {flags}")
        if self.demo is None:
            if self.demo_segmenter is not None:
                raise ValueError("--demo-segmenter picks a segmenter of --demo: add --demo DIR")
            if self.segmenter_checkpoint is None or self.data is None:
                raise ValueError(
                    "give --demo DIR (a folder of `geomprompt demo`), or --segmenter-checkpoint "
                    "with --prompt-checkpoint / --recovery-checkpoint and --data"
                )
            missing = [
                c.flag(n)
                for n in ("prompt_checkpoint", "recovery_checkpoint")
                if getattr(self, n) is None
            ]
            if missing:
                raise ValueError(
                    f"the app runs every route (sensor depth, Recovery, GeomPrompt): add "
                    f"{' and '.join(missing)}"
                )


#: The flags ``--demo`` stands for.
_MODEL_FLAGS = (
    "segmenter",
    "segmenter_checkpoint",
    "prompt_checkpoint",
    "recovery_checkpoint",
    "router",
    "data",
)
