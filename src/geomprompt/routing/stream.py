"""The mixed-failure stream: one condition per frame, every route's confusion matrix per frame.

For the depth-failure-aware routing of this package, on the corruption suite of
"GeomPrompt" (authors' code kja7/geomprompt, MIT; docs/corruptions.md). Each frame of a split
gets a condition drawn with a fixed seed: clean with p = 0.3, depth missing entirely (all zero)
with p = 0.15, otherwise one of the seven corruptions, uniformly, at a severity uniform in
[0.1, 1.0]. With ``burst > 1`` the frames form a sequence whose conditions come in runs of
consecutive frames (geometric lengths of mean ``burst``), as failures do on a robot.

Frame ``index`` is corrupted with the evaluation generator of image ``index``
(:func:`geomprompt.corruptions.eval_rng`), so a frame with ``noise`` at 0.4 sees exactly the
map ``geomprompt eval --depth-source broken --corruption noise --severity 0.4`` feeds that image.
:func:`geomprompt.evaluation.routed.routes.run_routes` runs every route on every frame under an
evaluation protocol and keeps one confusion matrix per frame and route (a :class:`StreamFrames`),
from which any policy's stream mIoU (one confusion matrix over the whole stream) is a sum.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geomprompt.corruptions import CORRUPTIONS, EVAL_SEED, corrupt, eval_rng

__all__ = [
    "P_CLEAN",
    "P_MISSING",
    "SEVERITY_RANGE",
    "Condition",
    "StreamFrames",
    "apply_condition",
    "draw_conditions",
]

P_CLEAN = 0.3
P_MISSING = 0.15
SEVERITY_RANGE = (0.1, 1.0)
#: Mixed into the stream's seed so that its draws differ from the corruptions' own.
_STREAM_KEY = 20


@dataclass(frozen=True)
class Condition:
    """One frame's condition: ``clean``, ``missing`` or a corruption, and its severity."""

    kind: str
    severity: float = 0.0


def _draw(rng: np.random.Generator) -> Condition:
    u = rng.random()
    if u < P_CLEAN:
        return Condition("clean")
    if u < P_CLEAN + P_MISSING:
        return Condition("missing", 1.0)
    kind = CORRUPTIONS[int(rng.integers(0, len(CORRUPTIONS)))]
    return Condition(kind, round(float(rng.uniform(*SEVERITY_RANGE)), 4))


def draw_conditions(n: int, seed: int = 0, burst: float = 1.0) -> list[Condition]:
    """The conditions of ``n`` frames (evaluation seed ``12345 + seed``).

    Args:
        n: number of frames.
        seed: ``--seed`` (0: the evaluation's default).
        burst: mean run length of a condition (1: every frame drawn on its own).
    """
    if burst < 1:
        raise ValueError(f"--burst {burst}: expected a mean run length >= 1")
    rng = np.random.default_rng(np.random.SeedSequence([EVAL_SEED + int(seed), _STREAM_KEY]))
    out: list[Condition] = []
    while len(out) < n:
        condition = _draw(rng)
        length = 1 if burst <= 1 else int(rng.geometric(1.0 / burst))
        out += [condition] * length
    return out[:n]


def apply_condition(
    depth_u8: np.ndarray, condition: Condition, index: int, seed: int = 0
) -> np.ndarray:
    """``(H,W)`` uint8 -> the frame's depth under ``condition`` (``(H,W)`` uint8)."""
    if condition.kind == "clean":
        return depth_u8
    if condition.kind == "missing":
        return np.zeros_like(depth_u8)
    rng = eval_rng(index, EVAL_SEED + int(seed))
    return corrupt(depth_u8, condition.kind, condition.severity, rng)


@dataclass
class StreamFrames:
    """Every route on every frame of a stream.

    Attributes:
        conditions: the frames' :class:`Condition`.
        indices, names: the dataset image of each frame.
        depths: each frame's ``(H,W)`` uint8 depth at its native size, as a robot would read it.
        cms: ``(N,3,K,K)`` int64, the confusion matrix of each frame under each route
            (:data:`~geomprompt.routing.policy.ROUTES`), rows = truth.
        class_names: the ``K`` classes.
        seconds: time per route (summed over frames).
    """

    conditions: list[Condition]
    indices: list[int]
    names: list[str]
    depths: list[np.ndarray]
    cms: np.ndarray
    class_names: list[str]
    seconds: dict[str, float] = field(default_factory=dict)
