"""Health verdicts on sensor-like depth: written as what was seen (valid share, hole pattern,
range), ``missing`` only below the documented valid share, and a far window in a perfect render
not read as a scale / shift failure.
"""

from __future__ import annotations

import numpy as np
import pytest

from geomprompt.data.synth.writer import render_item
from geomprompt.depth_encoding import minmax8
from geomprompt.routing.health import (
    KINDS,
    MISSING_BELOW,
    StatsHealth,
    describe_depth,
    estimate_health,
)


class _SaysMissing:
    """An estimator sure that every map is missing (as a head out of its training range is)."""

    name = "head"

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, float]:
        p = np.full(len(KINDS), 0.01, np.float32)
        p[KINDS.index("missing")] = 0.9
        p[KINDS.index("hole")] = 0.05
        return p / p.sum(), 0.7


@pytest.fixture(scope="module")
def clean() -> np.ndarray:
    return render_item(0, "test", 0, (96, 128)).depth


def test_a_frame_with_80_percent_valid_depth_is_never_missing(clean):
    # sabotage: dropping the `if kind == "missing"` overrule in estimate_health let the head's
    # "missing" through with 80% valid depth
    u8 = minmax8(clean)
    rng = np.random.default_rng(0)
    u8[rng.random(u8.shape) < 0.2] = 0  # 20% holes
    for estimator in (_SaysMissing(), StatsHealth()):
        health, _ = estimate_health(u8, estimator)
        assert health.verdict != "missing" and health.kind != "missing"
        assert "valid 80%" in health.reason and "holes 20%" in health.reason
    health, _ = estimate_health(u8, _SaysMissing())
    assert health.kind == "hole" and "said missing" in health.reason
    # below the documented share it is missing, and the reason gives the share
    sparse = np.zeros_like(u8)
    keep = rng.random(u8.shape) < MISSING_BELOW / 2
    sparse[keep] = minmax8(clean)[keep]
    health, _ = estimate_health(sparse)
    assert health.verdict == "missing" and "% of the depth is valid" in health.reason


def test_the_reason_says_what_was_seen(clean):
    # sabotage: `if isolated > max(blocky, 0.5)` as `if True` in describe_depth named a block
    # of holes "scattered pixels"
    u8 = minmax8(clean)
    u8[20:50, 30:70] = 0
    text = describe_depth(u8)
    assert text.startswith("valid 90% (holes 10%: blocks)")
    assert f"values {int(u8[u8 > 0].min())}..255 of 255" in text
    scattered = minmax8(clean)
    scattered[np.random.default_rng(1).random(u8.shape) < 0.1] = 0
    assert "scattered pixels" in describe_depth(scattered)


@pytest.mark.parametrize("window", ["small", "flat"])
def test_a_perfect_render_with_a_far_window_is_not_scale_shift(clean, window):
    # sabotage: `detached = False` in StatsHealth._rule read the small window as scale_shift at
    # severity 1.0 (the room below 50% of the range) and the flat one as clipping
    d = clean.copy()
    if window == "small":  # 80 pixels (0.7%) at 8-9.5 m: the room keeps the low half
        d[10:18, 40:50] = np.linspace(8.0, 9.5, 10)[None, :]
    else:  # 400 pixels at 9 m: 3% of the map at 255
        d[10:30, 40:60] = 9.0
    health, _ = estimate_health(minmax8(d), StatsHealth())
    assert health.kind == "clean", health.reason
    assert "far region detached" in health.reason
    # a scaled map of the same room is still read as scale / shift
    scaled = (minmax8(clean).astype(np.float32) * 0.6 + 10).astype(np.uint8)
    assert estimate_health(scaled, StatsHealth())[0].kind == "scale_shift"
