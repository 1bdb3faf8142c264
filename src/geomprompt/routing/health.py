"""Depth health, per frame: is this depth map usable, degraded (how, how badly) or missing?

For the depth-failure-aware routing of this package, built on the corruption suite of
"GeomPrompt" (authors' code kja7/geomprompt, MIT; docs/corruptions.md). Two steps:

1. :func:`prepare_depth` turns whatever the caller passed (``None``, NaN/inf floats, 16-bit
   millimetres, a map of another size than the image, an all-zero or constant map) into the
   8-bit depth the segmenter would see, plus the problems found on the way. Depth that carries
   no geometry at all is a ``missing`` verdict right there, with its reason; nothing raises.
2. An estimator reads the statistics of :func:`~geomprompt.routing.features.depth_features` and
   names the condition: ``clean``, ``missing`` or one of the seven corruptions, with a
   severity in [0, 1]. :class:`StatsHealth` applies fixed rules whose thresholds come from clean
   maps (the statistics alone); :class:`HeadHealth` is a small MLP trained on the corruption
   suite's free labels (:func:`geomprompt.routing.head.train_head`).

:func:`estimate_health` runs both steps and returns a :class:`DepthHealth`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from geomprompt.corruptions import CORRUPTIONS
from geomprompt.routing.features import FEATURE_NAMES, depth_features

__all__ = [
    "KINDS",
    "MISSING_BELOW",
    "VERDICTS",
    "DepthHealth",
    "HealthEstimator",
    "StatsHealth",
    "describe_depth",
    "estimate_health",
    "prepare_depth",
    "verdict_of",
]

#: What a health estimate names: the clean map, missing depth and the seven corruptions.
KINDS: tuple[str, ...] = ("clean", "missing", *CORRUPTIONS)
#: The three verdicts: depth to use as is, depth to repair, depth to replace.
VERDICTS: tuple[str, ...] = ("usable", "degraded", "missing")
#: A 16-bit depth whose largest value is below this reads as at most 63 of 0..255 (``d/256``).
_DIM_16BIT = 64 * 256
#: Aspect ratios that differ by more than this cannot be aligned by a resize.
_ASPECT_TOLERANCE = 0.03
#: Depth is ``missing`` only where less than this share of the pixels holds a valid (non-zero)
#: value; a map with more is judged on what it shows, holes and all (real sensors leave 5-20%).
MISSING_BELOW = 0.05


@dataclass
class DepthHealth:
    """The health of one frame's depth.

    Attributes:
        verdict: ``usable``, ``degraded`` or ``missing``.
        kind: ``clean``, ``missing`` or a corruption name (:data:`KINDS`).
        severity: 0 for clean, 1 for missing, the estimated corruption severity otherwise.
        reason: one line saying why (what the input check or the estimator found).
        probabilities: the estimator's probability of each kind (empty for input verdicts).
        estimator: ``stats``, ``head`` or ``input`` (decided by :func:`prepare_depth`).
        ms: time taken, milliseconds.
    """

    verdict: str
    kind: str
    severity: float
    reason: str
    probabilities: dict[str, float] = field(default_factory=dict)
    estimator: str = "input"
    ms: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (probabilities rounded)."""
        out = asdict(self)
        out["severity"] = round(float(self.severity), 4)
        out["ms"] = round(float(self.ms), 3)
        out["probabilities"] = {k: round(float(v), 4) for k, v in self.probabilities.items()}
        return out


def verdict_of(kind: str, severity: float, degraded_from: float = 0.0) -> str:
    """The verdict of a condition: clean -> ``usable``, missing -> ``missing``, a corruption ->
    ``degraded`` (``usable`` below ``degraded_from``)."""
    if kind == "clean":
        return "usable"
    if kind == "missing":
        return "missing"
    return "degraded" if severity >= degraded_from else "usable"


def _missing(reason: str) -> DepthHealth:
    return DepthHealth("missing", "missing", 1.0, reason)


def _aspect_differs(a: tuple[int, int], b: tuple[int, int]) -> bool:
    ra, rb = a[1] / max(1, a[0]), b[1] / max(1, b[0])
    return abs(ra - rb) / rb > _ASPECT_TOLERANCE


def prepare_depth(
    depth: Any, hw: tuple[int, int] | None = None
) -> tuple[np.ndarray | None, list[str], DepthHealth | None]:
    """The 8-bit depth a raw input stands for, the problems handled, and a verdict when the
    input alone decides it.

    Args:
        depth: ``None``, or a depth as stored: ``(H,W)`` uint8, 16-bit, float on the 8-bit
            scale (NaN/inf allowed), or grey ``(H,W,C)``; decoded as the dataset decodes it
            (:func:`geomprompt.data.dataset.decode_depth`) after non-finite values become 0.
        hw: the image's ``(H, W)``: a map of another size with the same aspect ratio is resized
            (nearest) and noted; another aspect ratio is ``missing``.

    Returns:
        ``(depth_u8 (H,W) or None, notes, verdict or None)``: ``verdict`` is set (``missing``)
        when the input carries no usable geometry; ``notes`` lists what was repaired.
    """
    from geomprompt.data.dataset import DatasetError, decode_depth

    notes: list[str] = []
    if depth is None:
        return None, notes, _missing("no depth was given")
    try:
        d = np.asarray(depth)
    except Exception as err:  # an object numpy cannot read as an array
        return None, notes, _missing(f"depth is not an array ({type(depth).__name__}: {err})")
    if d.size == 0 or d.ndim not in (2, 3):
        return None, notes, _missing(f"depth of shape {d.shape} is not an (H,W) map")
    if np.issubdtype(d.dtype, np.floating):
        bad = ~np.isfinite(d)
        share = float(bad.mean())
        if share > 0.5:
            return None, notes, _missing(f"{100 * share:.0f}% of the depth is NaN or infinite")
        if share > 0:
            d = np.where(bad, 0.0, d)
            notes.append(f"{100 * share:.1f}% NaN/inf depth values set to 0 (missing)")
    wide = np.issubdtype(d.dtype, np.integer) and d.dtype.itemsize > 1
    try:
        with warnings.catch_warnings():  # a 16-bit range note becomes this frame's reason
            warnings.simplefilter("ignore")
            u8 = decode_depth(d, "depth")
    except DatasetError as err:
        return None, notes, _missing(str(err))
    if wide:
        hi = int(d.max())
        if hi < _DIM_16BIT:
            notes.append(
                f"16-bit depth with values {int(d.min())}..{hi} (millimetres?) reads as "
                f"0..{hi // 256} of the 0..255 depth the segmenter expects"
            )
    if hw is not None and u8.shape != tuple(hw):
        shape = f"{u8.shape[0]}x{u8.shape[1]}"
        if _aspect_differs(u8.shape, tuple(hw)):
            return (
                None,
                notes,
                _missing(
                    f"depth {shape} has another aspect ratio than the image {hw[0]}x{hw[1]} (HxW): "
                    "it cannot be aligned"
                ),
            )
        import cv2

        u8 = cv2.resize(u8, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
        notes.append(f"depth {shape} resized to the image {hw[0]}x{hw[1]} (nearest)")
    nonzero = u8[u8 > 0]
    if nonzero.size == 0:
        return u8, notes, _missing("; ".join([*notes, "the depth is all zero"]))
    lo, hi = np.percentile(nonzero, [1, 99]) if nonzero.size > 1 else (nonzero[0], nonzero[0])
    if nonzero.size < MISSING_BELOW * u8.size or hi - lo < 3:
        what = (
            f"only {100 * nonzero.size / u8.size:.1f}% of the depth is valid (non-zero; "
            f"under {100 * MISSING_BELOW:.0f}% counts as missing)"
            if nonzero.size < MISSING_BELOW * u8.size
            else f"the depth is flat (values {int(lo)}..{int(hi)}): no geometry"
        )
        return u8, notes, _missing("; ".join([*notes, what]))
    return u8, notes, None


class HealthEstimator(Protocol):
    """What :func:`estimate_health` needs: a name and features -> kind probabilities +
    severity."""

    name: str

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, float]:
        """``(F,)`` features -> ``(probabilities over KINDS (len(KINDS),), severity)``."""
        ...


def _f(features: np.ndarray, name: str) -> float:
    return float(features[FEATURE_NAMES.index(name)])


#: Rule thresholds of :class:`StatsHealth`: :meth:`StatsHealth.calibrate` on 100 clean 96x128
#: maps of ``geomprompt synth --seed 1`` rendered without the sensor's holes (``fit-router``
#: calibrates them on the caller's own maps, holes and all).
DEFAULT_THRESHOLDS: dict[str, float] = {
    "noise_log": 0.14,
    "level_gap_log": 1.0,
    "zero_fraction_log": -2.07,
    "row_step_max": 1.13,
    "sharpness_low": 0.02,
    "full_fraction_log": -2.75,
    "p01_high": 0.23,
    "p99_low": 0.89,
    "p99_high": 0.997,
    "top_gap": 0.1,
}


@dataclass
class StatsHealth:
    """Fixed rules on the statistics, in order: missing, noise, quantize, dropout / hole,
    banding, blur, scale / shift, else clean. Severities invert the corruptions' parameter
    formulas where a statistic measures the parameter (noise sigma, quantisation levels, zero
    fraction) and scale linearly otherwise."""

    thresholds: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_THRESHOLDS))
    name: str = "stats"

    @classmethod
    def calibrate(cls, clean: np.ndarray, margin: float = 0.02) -> StatsHealth:
        """Thresholds from the features ``(N,F)`` of clean maps: each rule fires outside the
        central ``1 - 2*margin`` of the clean values."""
        q = lambda name, p: float(np.quantile(clean[:, FEATURE_NAMES.index(name)], p))  # noqa: E731
        sharp = np.minimum(
            clean[:, FEATURE_NAMES.index("sharpness_x")],
            clean[:, FEATURE_NAMES.index("sharpness_y")],
        )
        t = {
            "noise_log": q("noise_log", 1 - margin) + 0.1,
            "level_gap_log": max(1.0, q("level_gap_log", 1 - margin) + 0.2),
            "zero_fraction_log": q("zero_fraction_log", 1 - margin) + 0.1,
            "row_step_max": q("row_step_max", 1 - margin) + 0.05,
            "sharpness_low": float(np.quantile(sharp, margin)) - 0.05,
            "full_fraction_log": q("full_fraction_log", 1 - margin) + 0.1,
            "p01_high": q("p01", 1 - margin) + 0.005,
            "p99_low": q("p99", margin) - 0.005,
            "p99_high": q("p99", 1 - margin) + 0.005,
            "top_gap": DEFAULT_THRESHOLDS["top_gap"],
        }
        return cls(t)

    def _rule(self, x: np.ndarray) -> tuple[str, float]:
        t = self.thresholds
        zero_log = _f(x, "zero_fraction_log")
        zeros = 10**zero_log
        if zeros > 0.95:
            return "missing", 1.0
        noise = _f(x, "noise_log")
        if noise > t["noise_log"]:
            sigma = (10**noise - 0.1) / 1.65
            return "noise", (sigma - 2.0) / 34.0
        if _f(x, "level_gap_log") > t["level_gap_log"]:
            levels = _f(x, "levels") * 256
            return "quantize", (64.0 - levels) / 60.0
        if zero_log > t["zero_fraction_log"] and _f(x, "zero_border_jump") > 0.08:
            if _f(x, "zero_isolated") > _f(x, "zero_blocky"):
                return "dropout", (zeros - 0.01) / 0.39
            return "hole", zeros / 0.35
        if _f(x, "row_step_max") > t["row_step_max"]:
            return "banding", (_f(x, "row_step_max") - t["row_step_max"]) / 0.6
        sharp = min(_f(x, "sharpness_x"), _f(x, "sharpness_y"))
        if sharp < t["sharpness_low"]:
            return "blur", (t["sharpness_low"] - sharp) / max(t["sharpness_low"], 1e-3)
        p01, p99 = _f(x, "p01"), _f(x, "p99")
        # a far region detached from the rest (a window, a doorway) holds the top of the
        # min-max range: the rest sits low and the far values may pile up at 255, unscaled
        detached = _f(x, "top_gap") > t.get("top_gap", DEFAULT_THRESHOLDS["top_gap"])
        top = (0.0, 0.0) if detached else (t["p99_low"] - p99, p99 - t["p99_high"])
        off = max(p01 - t["p01_high"], *top, 0.0)
        full = _f(x, "full_fraction_log") > t["full_fraction_log"] and not detached
        clipped = full or zero_log > t["zero_fraction_log"]
        if off > 0 or clipped:
            return "scale_shift", 0.2 + 4.0 * off
        return "clean", 0.0

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, float]:
        kind, severity = self._rule(np.asarray(features, np.float32))
        probs = np.zeros(len(KINDS), np.float32)
        probs[KINDS.index(kind)] = 1.0
        if kind == "clean":
            severity = 0.0
        return probs, float(np.clip(severity, 0.05 if kind != "clean" else 0.0, 1.0))

    def to_dict(self) -> dict[str, Any]:
        return {"type": "stats", "thresholds": dict(self.thresholds)}


def describe_depth(depth_u8: np.ndarray, features: np.ndarray | None = None) -> str:
    """What a depth map shows, in words: its valid share, the pattern of its holes and its
    range, e.g. ``valid 82% (holes 18%: blocks and edges), values 3..255 of 255``.

    Args:
        depth_u8: ``(H,W)`` uint8 depth (0 = hole).
        features: its :func:`~geomprompt.routing.features.depth_features` (computed if not
            given).
    """
    x = depth_features(depth_u8) if features is None else features
    holes = float((depth_u8 == 0).mean())
    valid = f"valid {100 * (1 - holes):.0f}%"
    if holes > 0:
        isolated, blocky = _f(x, "zero_isolated"), _f(x, "zero_blocky")
        pattern = (
            "scattered pixels"
            if isolated > max(blocky, 0.5)
            else "blocks"
            if blocky >= 0.5
            else "thin runs and edges"
        )
        valid += f" (holes {100 * holes:.0f}%: {pattern})"
    nz = depth_u8[depth_u8 > 0]
    lo, hi = (int(nz.min()), int(nz.max())) if nz.size else (0, 0)
    text = f"{valid}, values {lo}..{hi} of 255"
    if _f(x, "top_gap") > DEFAULT_THRESHOLDS["top_gap"]:
        text += f", a far region detached from the rest (gap {_f(x, 'top_gap') * 255:.0f} levels)"
    return text


def estimate_health(
    depth: Any,
    estimator: HealthEstimator | None = None,
    hw: tuple[int, int] | None = None,
    degraded_from: float = 0.0,
) -> tuple[DepthHealth, np.ndarray | None]:
    """The health of one frame's depth, and the 8-bit depth it stands for.

    Args:
        depth: the raw depth (see :func:`prepare_depth`), or ``None``.
        estimator: :class:`StatsHealth` (default) or a :class:`~geomprompt.routing.head.HeadHealth`.
        hw: the image's ``(H, W)``.
        degraded_from: severities below this count as ``usable``.

    Returns:
        ``(health, depth_u8 (H,W) or None)``.
    """
    start = time.perf_counter()
    estimator = estimator or StatsHealth()
    u8, notes, verdict = prepare_depth(depth, hw)
    if verdict is not None:
        verdict.ms = (time.perf_counter() - start) * 1e3
        return verdict, u8
    assert u8 is not None
    features = depth_features(u8)
    probs, severity = estimator.predict(features)
    kind = KINDS[int(np.argmax(probs))]
    seen = describe_depth(u8, features)
    overruled = ""
    if kind == "missing":  # prepare_depth found at least MISSING_BELOW valid: not missing
        others = np.array(probs, np.float64)
        others[KINDS.index("missing")] = -1.0
        kind = KINDS[int(np.argmax(others))]
        overruled = f" (the {estimator.name} estimate said missing; valid depth is above "
        overruled += f"{100 * MISSING_BELOW:.0f}%)"
        if kind != "clean" and not probs[KINDS.index(kind)] > 0:
            kind = "clean"
    if kind == "clean":
        severity = 0.0
    verdict_name = verdict_of(kind, severity, degraded_from)
    looks = "looks clean" if kind == "clean" else f"looks like {kind} at severity ~{severity:.2f}"
    reason = f"{seen}; {looks}{overruled}"
    if notes:
        reason = "; ".join([*notes, reason])
        if verdict_name == "usable":
            verdict_name = "degraded"
    health = DepthHealth(
        verdict_name,
        kind,
        float(severity),
        reason,
        {k: float(p) for k, p in zip(KINDS, probs)},
        estimator.name,
        (time.perf_counter() - start) * 1e3,
    )
    return health, u8
