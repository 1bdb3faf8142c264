"""What the app serves: one :class:`~geomprompt.predict.Pipeline` per route and the frames.

From a demo folder (``--demo DIR``, written by ``geomprompt demo``: ``results.json`` is written
last, so its presence says the demo finished) or from checkpoints (the flags of ``predict``).
The four pipelines (routes ``sensor``, ``recovery``, ``geomprompt`` and ``auto``) share the
same modules and router; a lock makes their calls one at a time (the CPU's threads are better
spent on one frame than shared between several).
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from geomprompt.app.config import AppConfig

__all__ = ["ROUTE_PANELS", "AppModels", "DemoSources", "demo_sources", "load_models"]

#: The four segmentations shown, in the page's order: three fixed routes and the router's choice.
ROUTE_PANELS = ("sensor", "recovery", "geomprompt", "auto")


@dataclass(frozen=True)
class DemoSources:
    """The checkpoints, router and dataset of one segmenter of a finished demo folder."""

    segmenter: str
    segmenter_checkpoint: Path
    prompt_checkpoint: Path
    recovery_checkpoint: Path
    router: Path
    data: Path


def demo_sources(demo: str | Path, segmenter: str | None = None) -> DemoSources:
    """The sources of ``segmenter`` (``None``: the demo's first) in the demo folder ``demo``.

    Raises:
        FileNotFoundError / ValueError: one line saying what is missing and what to run.
    """
    root = Path(demo)
    results = root / "results.json"
    if not root.is_dir():
        raise FileNotFoundError(
            f"--demo {root} is not a folder; run `geomprompt demo --out {root}`"
        )
    if not results.is_file():
        started = any((root / m).exists() for m in ("jobs", "runs", "data/config.yaml"))
        if not started:  # not a demo folder at all: `demo --out` there would be refused
            raise ValueError(
                f"--demo {root} holds no demo (no results.json, runs/ or jobs/): pass the folder "
                "a `geomprompt demo --out FOLDER` run wrote, or run one into a new folder"
            )
        raise ValueError(
            f"--demo {root} is not a finished demo (no results.json): run `geomprompt demo "
            f"--out {root}` again to finish it (it resumes)"
        )
    try:
        names = list(json.loads(results.read_text())["segmenters"])
    except (json.JSONDecodeError, KeyError, TypeError):
        raise ValueError(f"--demo {results} is damaged: run `geomprompt demo` again") from None
    if not names:
        raise ValueError(f"--demo {results} lists no segmenters: run `geomprompt demo` again")
    name = segmenter or names[0]
    if name not in names:
        raise ValueError(f"--demo-segmenter {name}: the demo has {', '.join(names)}")
    runs = root / "runs" / name
    found = DemoSources(
        name,
        runs / "segmenter",
        runs / "geomprompt",
        runs / "recovery",
        runs / "router",
        root / "data",
    )
    for what in (found.segmenter_checkpoint, found.prompt_checkpoint, found.recovery_checkpoint,
                 found.router / "router.json", found.data / "test.txt"):  # fmt: skip
        if not what.exists():
            raise ValueError(
                f"--demo {root} is not a finished demo ({what} is missing): run `geomprompt "
                f"demo --out {root}` again to finish it"
            )
    return found


@dataclass
class AppModels:
    """The pipelines of the four routes, the dataset of the frames and what they came from.

    Attributes:
        pipes: route (:data:`ROUTE_PANELS`) -> its :class:`~geomprompt.predict.Pipeline`.
        dataset: the :class:`~geomprompt.data.RGBDDataset` whose frames are offered.
        seed: the evaluation seed (corruption draws of frame ``i``: ``eval_rng(i, 12345+seed)``).
        info: what the app serves (segmenter, checkpoints, router, data), for the page.
        lock: held during every pipeline call.
    """

    pipes: dict[str, Any]
    dataset: Any
    seed: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    lock: Any = field(default_factory=threading.Lock)

    @property
    def class_names(self) -> list[str]:
        return list(self.pipes["auto"].class_names)

    def frame_names(self) -> list[str]:
        """The dataset frames as the page lists them: ``"<index>: <name>"``."""
        return [f"{i}: {n}" for i, n in enumerate(self.dataset.names)]


def load_models(cfg: AppConfig) -> AppModels:
    """The pipelines and dataset ``cfg`` names (checked before anything loads)."""
    from geomprompt import checks
    from geomprompt.config import check_config
    from geomprompt.data import RGBDDataset
    from geomprompt.predict.pipeline import Pipeline

    check_config(cfg)
    sources = _sources(cfg)
    checks.checkpoints_in_use(SimpleNamespace(**sources), "app")
    dataset = RGBDDataset(sources["data"], cfg.split)
    auto = Pipeline.from_checkpoints(
        segmenter=sources["segmenter"],
        segmenter_checkpoint=sources["segmenter_checkpoint"],
        prompt_checkpoint=sources["prompt_checkpoint"],
        recovery_checkpoint=sources["recovery_checkpoint"],
        device=cfg.device,
        precision=cfg.precision,
        seed=cfg.seed,
        route="auto",
        router=sources["router"],
    )
    pipes = {"auto": auto}
    for route in ROUTE_PANELS[:3]:  # the same modules and router, one fixed route each
        pipes[route] = Pipeline(
            auto.segmenter, auto.prompt, auto.recovery, auto.class_names, auto.device,
            seed=auto.seed, precision=auto.precision, route=route, router=auto.router,
        )  # fmt: skip
    info = {**auto.info, "data": str(sources["data"]), "split": cfg.split}
    return AppModels(pipes, dataset, cfg.seed, info)


def _sources(cfg: AppConfig) -> dict[str, Any]:
    """The checkpoint flags' values and the dataset, from ``--demo`` or as given."""
    if cfg.demo is not None:
        found = demo_sources(cfg.demo, cfg.demo_segmenter)
        return {k: str(v) for k, v in found.__dict__.items()}
    keys = ("segmenter", "segmenter_checkpoint", "prompt_checkpoint", "recovery_checkpoint")
    return {**{k: getattr(cfg, k) for k in keys}, "router": cfg.router, "data": cfg.data}
