"""Scores of a stream: each policy's mIoU over one confusion matrix, the oracle, the routing and
health confusion matrices (shared by ``fit-router`` and ``stream-eval``)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from geomprompt.routing.health import KINDS, VERDICTS, DepthHealth, estimate_health
from geomprompt.routing.policy import (
    FIXED_POLICIES,
    NOISE_Z,
    ROUTES,
    FixedPolicy,
    RoutePolicy,
    RouteSmoother,
    miou_of,
)
from geomprompt.routing.stream import StreamFrames

__all__ = [
    "choose_policy",
    "fixed_mious",
    "frame_miou",
    "health_of_frames",
    "health_scores",
    "oracle_routes",
    "policy_routes",
    "routing_confusion",
    "stream_miou",
]

#: Frames whose corruption is at least this severe count as ``degraded`` in the 3-way score.
DEGRADED_FROM = 0.5


def stream_miou(cms: np.ndarray, routes: Sequence[int]) -> float:
    """mIoU (%) of one confusion matrix summed over the frames, frame ``i`` on route
    ``routes[i]``; ``cms`` is ``(N,3,K,K)``."""
    routes = np.asarray(routes, np.int64)
    return miou_of(cms[np.arange(len(routes)), routes].sum(0))


def fixed_mious(cms: np.ndarray) -> dict[str, float]:
    """``{"always-<route>": mIoU}``: every frame of ``cms`` ``(N,3,K,K)`` on one route."""
    n = len(cms)
    return {f"always-{r}": stream_miou(cms, [i] * n) for i, r in enumerate(ROUTES)}


def choose_policy(
    fitted: dict[str, float],
    fixed: dict[str, float],
    se: Callable[[str, str], float] | None = None,
    noise_z: float = NOISE_Z,
) -> str:
    """The candidate with the highest validation mIoU: ``fitted:<estimator>`` or a fixed
    policy (``always-<route>``), where its lead is more than its noise.

    Args:
        fitted: ``{estimator: mIoU}`` of each estimator's fitted policy on the stream.
        fixed: ``{"always-<route>": mIoU}`` (:func:`fixed_mious`) of the routes available.
        se: ``se(a, b)``: the standard error of the mIoU difference of candidates ``a`` and
            ``b`` (names as returned, e.g. ``"fitted:head"``, ``"always-sensor"``); ``None``:
            no noise (any lead counts).
        noise_z: the lead a candidate needs over the simpler one, in standard errors.

    A fixed policy other than always-sensor needs to beat always-sensor by more than
    ``noise_z`` standard errors, and a fitted policy the best fixed one: else the simpler one
    is kept. A fixed policy wins a tie with a fitted one (the same score without relying on
    the health estimate); among fitted policies the learned head wins a tie, among fixed ones
    the route using more of the sensor.
    """

    def leads(a: str, score_a: float, b: str, score_b: float) -> bool:
        need = noise_z * se(a, b) if se is not None else 0.0
        return score_a - score_b > max(need, 1e-9)

    best_fitted = max(fitted, key=lambda n: (fitted[n], n == "head"))
    best_fixed = max(fixed, key=lambda n: (fixed[n], -FIXED_POLICIES.index(n))) if fixed else None
    sensor = FIXED_POLICIES[0]
    if best_fixed not in (None, sensor) and sensor in fixed:
        if not leads(best_fixed, fixed[best_fixed], sensor, fixed[sensor]):
            best_fixed = sensor
    if best_fixed is not None:
        name = f"fitted:{best_fitted}"
        if not leads(name, fitted[best_fitted], best_fixed, fixed[best_fixed]):
            return best_fixed
    return f"fitted:{best_fitted}"


def frame_miou(cm: np.ndarray) -> float:
    """One frame's mIoU (%) over the classes present in its truth or prediction."""
    cm = np.asarray(cm, np.float64)
    diag = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - diag
    present = union > 0
    if not present.any():
        return 0.0
    return 100.0 * float((diag[present] / union[present]).mean())


def oracle_routes(cms: np.ndarray) -> np.ndarray:
    """Each frame's best route in hindsight: the highest frame mIoU, ties to the higher pixel
    accuracy, then to the route using more of the sensor: ``(N,3,K,K) -> (N,)``."""
    out = np.zeros(len(cms), np.int64)
    for i, frame in enumerate(cms):
        score = [frame_miou(cm) + 1e-3 * 100.0 * np.trace(cm) / max(1, cm.sum()) for cm in frame]
        out[i] = int(np.argmax(score))
    return out


def health_of_frames(frames: StreamFrames, estimator: Any) -> list[DepthHealth]:
    """The health estimate of every frame's depth by ``estimator``."""
    return [estimate_health(d, estimator)[0] for d in frames.depths]


def policy_routes(
    health: Sequence[DepthHealth],
    policy: RoutePolicy | FixedPolicy,
    smoother: RouteSmoother | None = None,
) -> np.ndarray:
    """Route index per frame under ``policy`` (through ``smoother``'s hysteresis when given,
    the frames in stream order)."""
    out = np.zeros(len(health), np.int64)
    if smoother is not None:
        smoother.reset()
    for i, h in enumerate(health):
        route, _ = policy.route(h.kind, h.severity)
        if smoother is not None:
            decisive = h.estimator == "input" and h.verdict == "missing"
            route = smoother.update(route, decisive)
        out[i] = ROUTES.index(route)
    return out


def routing_confusion(oracle: np.ndarray, chosen: np.ndarray) -> list[list[int]]:
    """``(3,3)`` counts: rows = the oracle's route, columns = the chosen one."""
    cm = np.zeros((len(ROUTES), len(ROUTES)), np.int64)
    np.add.at(cm, (oracle, chosen), 1)
    return cm.tolist()


def _true_verdict(kind: str, severity: float) -> str | None:
    if kind == "clean":
        return "usable"
    if kind == "missing":
        return "missing"
    return "degraded" if severity >= DEGRADED_FROM else None


def health_scores(frames: StreamFrames, health: Sequence[DepthHealth]) -> dict[str, Any]:
    """How well ``health`` names the frames' true conditions.

    Returns:
        ``accuracy_3way`` (percent; missing, clean and degraded with severity >= 0.5, any
        corruption kind counting as degraded), its ``confusion_3way`` (rows = truth, order
        :data:`VERDICTS`), ``confusion_kinds`` over :data:`KINDS` (all frames), the kind
        accuracy and the severity's mean absolute error on frames whose kind is right.
    """
    three = np.zeros((3, 3), np.int64)
    kinds = np.zeros((len(KINDS), len(KINDS)), np.int64)
    errors = []
    for cond, h in zip(frames.conditions, health):
        kinds[KINDS.index(cond.kind), KINDS.index(h.kind)] += 1
        truth = _true_verdict(cond.kind, cond.severity)
        if truth is not None:
            guess = (
                "usable"
                if h.kind == "clean"
                else "missing"
                if h.kind == "missing"
                else ("degraded")
            )
            three[VERDICTS.index(truth), VERDICTS.index(guess)] += 1
        if cond.kind == h.kind and cond.kind in KINDS[2:]:
            errors.append(abs(h.severity - cond.severity))
    n3 = int(three.sum())
    return {
        "accuracy_3way": round(100.0 * float(np.trace(three)) / max(1, n3), 2),
        "frames_3way": n3,
        "confusion_3way": three.tolist(),
        "verdicts": list(VERDICTS),
        "kind_accuracy": round(100.0 * float(np.trace(kinds)) / max(1, int(kinds.sum())), 2),
        "confusion_kinds": kinds.tolist(),
        "kinds": list(KINDS),
        "severity_mae": round(float(np.mean(errors)), 4) if errors else None,
        "health_ms_mean": round(float(np.mean([h.ms for h in health])), 3) if health else None,
    }
