"""The router's decisions follow the evidence it prints: the route is the one whose expected mIoU
is highest (the sensor keeps ties and leads below the stated margin), the reason carries those
numbers, threshold intervals include their edges, and a fit keeps the simpler policy where a
validation lead is within its own bootstrap noise.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geomprompt.routing.health import KINDS
from geomprompt.routing.policy import (
    MIN_MARGIN,
    ROUTES,
    FixedPolicy,
    RoutePolicy,
    bootstrap_se,
    fit_policy,
)
from geomprompt.routing.scoring import choose_policy, fixed_mious, stream_miou

_CELL = st.one_of(st.none(), st.floats(0.0, 100.0, allow_nan=False).map(lambda v: round(v, 2)))


def _policy(draw_cells: list, noise: float) -> RoutePolicy:
    """A policy whose table holds ``draw_cells`` ``(3 routes x 4 bins)`` for every kind."""
    table = {k: {r: list(draw_cells[i]) for i, r in enumerate(ROUTES)} for k in KINDS}
    se = {k: {r: [noise] * 4 for r in ROUTES} for k in KINDS}
    return RoutePolicy({k: (0.3, 0.7) for k in KINDS}, table, se)


@settings(max_examples=40, deadline=None)
@given(
    cells=st.lists(st.lists(_CELL, min_size=4, max_size=4), min_size=3, max_size=3),
    kind=st.sampled_from(KINDS),
    severity=st.floats(0.0, 1.0),
    noise=st.floats(0.0, 3.0),
    available=st.sampled_from([ROUTES, ("sensor", "recovery"), ("sensor", "geomprompt"),
                               ("recovery", "geomprompt")]),
)  # fmt: skip
def test_the_route_never_contradicts_the_expected_miou_it_prints(
    cells, kind, severity, noise, available
):
    # sabotage: `max(opts, ...)` as `min(opts, ...)` in RoutePolicy.choose picked the worst
    # route; dropping the margin check sent frames off the sensor on a 0.01 lead
    policy = _policy(cells, noise)
    choice = policy.choose(kind, severity, available)
    expected = choice.expected
    assert choice.route in available
    if kind == "missing":  # no depth to send: the sensor route is not an option
        assert choice.route != "sensor"
        available = tuple(r for r in available if r != "sensor")
    known = {r: expected[r] for r in available if expected[r] is not None}
    if len(known) == len(available):
        best = max(known.values())
        if choice.route == "sensor":
            # the sensor is the best, or the best leads it by less than the stated margin
            lead = best - known["sensor"]
            assert (
                lead <= 1e-9
                or lead < policy.margin(kind, "recovery", severity) + 1e-9
                or (lead < policy.margin(kind, "geomprompt", severity) + 1e-9)
            )
            assert policy.margin(kind, "recovery", severity) >= MIN_MARGIN
        else:
            assert known[choice.route] == best
            if "sensor" in known:
                assert known[choice.route] - known["sensor"] >= policy.margin(
                    kind, choice.route, severity
                )
        # the reason names the route and every number shown beside it
        assert choice.reason.startswith(choice.route)
        for r, v in known.items():
            assert f"{r} {v:.2f}" in choice.reason
    else:
        assert "no validation frame like this one" in choice.reason
    assert "an unfitted policy" in RoutePolicy({}).choose(kind, severity, available).reason


def test_a_lead_below_the_margin_stays_on_the_sensor_and_says_so():
    # sabotage: `if gain < need` as `if gain < 0` sent the frame to Recovery on a 0.3 lead
    table = {"noise": {"sensor": [40.0] * 4, "recovery": [40.3] * 4, "geomprompt": [10.0] * 4}}
    c = RoutePolicy({"noise": (0.0, 1.01)}, table).choose("noise", 0.6)
    assert c.route == "sensor"
    assert "recovery is ahead by only 0.30" in c.reason and "at least 0.50" in c.reason
    table["noise"]["recovery"] = [42.0] * 4
    c = RoutePolicy({"noise": (1.01, 1.01)}, table).choose("noise", 0.6)
    assert c.route == "recovery" and "+2.00 over the sensor" in c.reason


def test_the_interval_edges_belong_to_the_lower_route():
    # sabotage: `s <= t_rec` as `s < t_rec` in _by_thresholds sent clean depth (severity 0.0,
    # interval [0.0, 0.05]) to Recovery
    policy = RoutePolicy({"clean": (0.0, 0.05), "noise": (0.3, 0.6)})
    assert policy.route("clean", 0.0)[0] == "sensor"
    assert policy.route("noise", 0.3)[0] == "sensor"
    assert policy.route("noise", 0.30001)[0] == "recovery"
    assert policy.route("noise", 0.6)[0] == "recovery"
    assert policy.route("noise", 0.61)[0] == "geomprompt"
    # the grid can still say "never the sensor": a first threshold below 0
    assert RoutePolicy({"clean": (-0.01, 1.01)}).route("clean", 0.0)[0] == "recovery"


def _cms(n: int, lead: float, rng: np.random.Generator) -> np.ndarray:
    """``(n,3,2,2)`` frames whose Recovery is better than the sensor by ``lead`` on average
    (frame-to-frame spread 0.3), GeomPrompt far worse."""
    out = np.zeros((n, 3, 2, 2), np.int64)
    for i in range(n):
        for r, q in enumerate((0.6, 0.6 + lead + rng.normal(0, 0.3), 0.1)):
            right = int(np.clip(q, 0.05, 0.95) * 100)
            out[i, r] = [[right, 100 - right], [100 - right, right]]
    return out


def _choose(cms: np.ndarray, fitted_routes: np.ndarray) -> str:
    """``choose_policy`` of the fixed policies and one fitted policy (``fitted_routes``) of
    ``cms``, with bootstrap noise."""
    n = len(cms)
    routes = {f"always-{r}": np.full(n, i) for i, r in enumerate(ROUTES)}
    routes["fitted:stats"] = fitted_routes
    fitted = {"stats": stream_miou(cms, fitted_routes)}
    return choose_policy(
        fitted, fixed_mious(cms), lambda a, b: bootstrap_se(cms, routes[a], routes[b])
    )


def test_a_validation_lead_within_its_noise_keeps_the_simpler_policy():
    # sabotage: `leads` ignoring `need` (any lead counts) chose always-recovery on noise
    rng = np.random.default_rng(0)
    cms = _cms(12, 0.02, rng)  # 12 images, Recovery ahead by chance
    fixed = fixed_mious(cms)
    assert fixed["always-recovery"] > fixed["always-sensor"]
    assert _choose(cms, np.zeros(12, np.int64)) == "always-sensor"
    assert choose_policy({"stats": 0.0}, fixed) == "always-recovery"  # without noise
    # a lead well beyond its noise is taken
    cms = _cms(40, 0.25, rng)
    assert _choose(cms, np.zeros(40, np.int64)) == "always-recovery"


def test_the_bootstrap_resamples_images_not_frames():
    # sabotage: ignoring `groups` (each frame its own image) made two passes over the same
    # images look twice as certain
    rng = np.random.default_rng(1)
    cms = _cms(10, 0.1, rng)
    twice = np.concatenate([cms, cms])
    a, b = np.ones(20, np.int64), np.zeros(20, np.int64)
    by_image = bootstrap_se(twice, a, b, np.tile(np.arange(10), 2))
    by_frame = bootstrap_se(twice, a, b)
    assert by_image == pytest.approx(bootstrap_se(cms, a[:10], b[:10]), rel=0.35)
    assert by_frame < 0.85 * by_image


def test_fitted_cells_within_their_noise_go_to_the_sensor():
    # sabotage: expected_table writing noise 0 everywhere let a 3-frame cell with a chance
    # lead send its frames to Recovery
    rng = np.random.default_rng(2)
    cms = _cms(6, 0.0, rng)
    kinds = np.full(6, KINDS.index("noise"))
    sev = np.full(6, 0.6)
    policy = fit_policy(kinds, sev, cms)
    exp = policy.expected["noise"]
    assert exp["recovery"][2] != exp["sensor"][2]
    c = policy.choose("noise", 0.6)
    assert policy.noise["noise"]["recovery"][2] > 0
    if exp["recovery"][2] > exp["sensor"][2]:
        assert c.route == "sensor" and "ahead by only" in c.reason
    else:
        assert c.route == "sensor"


def test_a_fixed_router_shows_the_stream_scores_that_chose_it():
    # sabotage: FixedPolicy.choose returning the fitted expected mIoU printed numbers that
    # favour another route beside the fixed one
    fitted = RoutePolicy({"clean": (1.01, 1.01)}, {"clean": {"sensor": [50.0, None, None, None],
                         "recovery": [10.0, None, None, None], "geomprompt": [5.0, None, None,
                         None]}})  # fmt: skip
    stream = {"always-sensor": 30.0, "always-recovery": 33.0, "always-geomprompt": 20.0,
              "auto-fitted": 31.0}  # fmt: skip
    c = FixedPolicy("recovery", fitted, stream).choose("clean", 0.0)
    assert c.route == "recovery"
    assert max(c.expected, key=lambda r: c.expected[r] or -1) == "recovery"
    assert re.search(r"recovery 33\.00.*fitted policy 31\.00", c.reason)
