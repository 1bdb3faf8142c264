"""Depth corruptions: bit-exact parity, input checks, properties, the batched torch path, sampling."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from safetensors.numpy import load_file

from geomprompt.corruptions import (
    CORRUPTIONS,
    CorruptionSampler,
    CorruptionSpec,
    corrupt,
    corrupt_batch,
    eval_rng,
    list_corruptions,
    to_uint8_depth,
)
from geomprompt.corruptions.exact import band_count, blur_kernel, hole_count, quantize_bins

PARITY = Path(__file__).parent / "fixtures" / "parity"
META = json.loads((PARITY / "corruptions_48x64.json").read_text())
CASES = ast.literal_eval(META["cases"]) if isinstance(META["cases"], str) else META["cases"]
REF = load_file(PARITY / "corruptions_48x64.safetensors")
INPUT = REF["input"]


# --------------------------------------------------------------------------- exact path
def test_all_cases_present():
    assert len(CASES) == 49
    assert {c["corruption"] for c in CASES} == set(CORRUPTIONS)


@pytest.mark.parametrize("case", CASES, ids=[c["key"] for c in CASES])
def test_bit_exact_with_authors(case):
    # the authors' code clamps the severity (their cases at 1.3 and -0.2); corrupt() refuses a
    # value outside [0, 1], so the clamped one is given
    severity = min(max(case["severity"], 0.0), 1.0)
    out = corrupt(INPUT, case["corruption"], severity, np.random.default_rng(case["rng_seed"]))
    assert out.dtype == np.uint8 and out.shape == INPUT.shape
    np.testing.assert_array_equal(out, REF[case["key"]])
    assert (out != INPUT).mean() == pytest.approx(case["changed_fraction"], abs=1e-12)


def test_case_seeds_follow_the_eval_protocol():
    # The vectors were drawn with default_rng(12345 + i * 10007) for case i.
    for i, case in enumerate(CASES):
        assert case["rng_seed"] == 12345 + 10007 * i
        a, b = eval_rng(i).random(4), np.random.default_rng(case["rng_seed"]).random(4)
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(
        eval_rng(2, seed=0).random(3), np.random.default_rng(20014).random(3)
    )


def test_list_and_parameter_formulas():
    assert list_corruptions() == [
        "quantize", "hole", "dropout", "noise", "blur", "banding", "scale_shift"
    ]  # fmt: skip
    assert [quantize_bins(s) for s in (0, 0.5, 1)] == [64, 34, 4]
    assert [hole_count(s) for s in (0, 0.5, 1)] == [2, 11, 20]
    assert [blur_kernel(s) for s in (0, 0.1, 0.25, 0.5, 1)] == [1, 3, 3, 5, 9]
    assert [band_count(s) for s in (0, 0.5, 1)] == [4, 14, 24]


def test_severity_outside_0_1_is_refused_by_both_paths():
    # one rule with the flags (--severity 2 is refused): sabotage, corrupt() clamping again
    # (min/max instead of the refusal) passed 2 through to the strongest corruption
    for bad in (2.0, -0.1, 1.0001):
        with pytest.raises(ValueError, match=f"severity {bad:g} is outside \\[0, 1\\]"):
            corrupt(INPUT, "hole", bad, np.random.default_rng(5))
        with pytest.raises(ValueError, match=f"severity {bad:g} is outside \\[0, 1\\]"):
            corrupt_batch(torch.from_numpy(INPUT)[None, None], "hole", [bad])
    for edge in (0.0, 1.0):
        assert corrupt(INPUT, "hole", edge, np.random.default_rng(5)).shape == INPUT.shape


def test_input_errors_are_actionable():
    rng = np.random.default_rng(0)
    with pytest.raises(
        ValueError, match="quantize, hole, dropout, noise, blur, banding, scale_shift"
    ):
        corrupt(INPUT, "gaussian", 0.5, rng)
    with pytest.raises(ValueError, match="to_uint8_depth"):
        corrupt(INPUT.astype(np.uint16), "noise", 0.5, rng)
    with pytest.raises(ValueError, match="NaN"):
        corrupt(np.full((4, 4), np.nan, np.float32), "noise", 0.5, rng)
    with pytest.raises(ValueError, match=r"\(H,W\)"):
        corrupt(np.stack([INPUT] * 3, -1), "noise", 0.5, rng)
    with pytest.raises(ValueError, match="empty"):
        corrupt(np.zeros((0, 5), np.uint8), "noise", 0.5, rng)
    with pytest.raises(ValueError, match="NaN"):
        corrupt(INPUT, "noise", float("nan"), rng)
    with pytest.raises(ValueError, match="integer or a numpy.random.Generator"):
        corrupt(INPUT, "noise", 0.5, 3.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="integer or a numpy.random.Generator"):
        corrupt(INPUT, "noise", 0.5, True)  # type: ignore[arg-type]


def test_an_integer_seed_is_its_default_rng():
    seeded = corrupt(INPUT, "hole", 0.7, 11)
    np.testing.assert_array_equal(seeded, corrupt(INPUT, "hole", 0.7, np.random.default_rng(11)))
    assert not np.array_equal(seeded, corrupt(INPUT, "hole", 0.7, 12))


def test_to_uint8_depth():
    d16 = np.array([[0, 255, 256, 1000], [65535, 511, 512, 40000]], np.uint16)
    np.testing.assert_array_equal(to_uint8_depth(d16), [[0, 0, 1, 3], [255, 1, 2, 156]])
    assert to_uint8_depth(d16).dtype == np.uint8
    np.testing.assert_array_equal(to_uint8_depth(INPUT), INPUT)
    with pytest.raises(ValueError, match="NaN"):
        to_uint8_depth(np.array([np.nan, 1.0]))


# --------------------------------------------------------------------------- properties
@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    depth=arrays(np.uint8, st.tuples(st.integers(1, 20), st.integers(1, 20))),
    name=st.sampled_from(CORRUPTIONS),
    severity=st.floats(0.0, 1.0, allow_nan=False),
    seed=st.integers(0, 2**32 - 1),
)
def test_output_is_uint8_of_the_input_shape(depth, name, severity, seed):
    out = corrupt(depth, name, severity, np.random.default_rng(seed))
    assert out.dtype == np.uint8 and out.shape == depth.shape
    batched = corrupt_batch(torch.from_numpy(depth)[None, None], name, [severity])
    assert batched.dtype == torch.uint8 and batched.shape == (1, 1, *depth.shape)


def _smooth_depths(n: int = 3, h: int = 24, w: int = 32) -> list[np.ndarray]:
    g = np.random.default_rng(7)
    yy, xx = np.mgrid[0:h, 0:w]
    out = []
    for _ in range(n):
        a, b, c = g.uniform(-3, 3, 3)
        d = 128 + 60 * np.sin(a * yy / h + b * xx / w + c) + g.normal(0, 20, (h, w))
        out.append(np.clip(d, 0, 255).astype(np.uint8))
    return out


DEPTHS = _smooth_depths()
SEEDS = range(48)


def _damages(name: str, s: float) -> np.ndarray:
    """Mean |corrupted - clean| per (image, seed), the same rng seeds for every severity."""
    return np.array(
        [
            np.abs(corrupt(d, name, s, np.random.default_rng(k)).astype(np.float64) - d).mean()
            for d in DEPTHS
            for k in SEEDS
        ]
    )


# Quantisation grids with n and n+1 levels are not nested, so for a fixed image the error is not
# exactly monotone in the level count (about 0.14 level at worst on these images): a tolerance of
# 0.25 level. The random corruptions are compared up to 4 standard errors of the paired mean.
@pytest.mark.parametrize("name", CORRUPTIONS)
@settings(max_examples=6, deadline=None, derandomize=True)
@given(s1=st.floats(0.0, 1.0), s2=st.floats(0.0, 1.0))
def test_mean_damage_is_non_decreasing_in_severity(name, s1, s2):
    lo, hi = sorted((s1, s2))
    diff = _damages(name, hi) - _damages(name, lo)
    tolerance = 0.25 if name == "quantize" else 4 * diff.std(ddof=1) / np.sqrt(diff.size)
    assert diff.mean() >= -tolerance


@pytest.mark.parametrize("name", CORRUPTIONS)
def test_damage_grows_substantially_from_mild_to_severe(name):
    mild, mid, severe = (_damages(name, s).mean() for s in (0.0, 0.5, 1.0))
    assert mild < mid < severe and severe > 10.0


# --------------------------------------------------------------------------- batched path
@pytest.mark.parametrize("name", ["quantize", "blur"])
def test_batched_deterministic_equals_exact(name):
    severities = [0.0, 0.1, 0.25, 0.3, 0.5, 0.7, 0.9, 1.0]
    x = torch.from_numpy(INPUT)[None, None].repeat(len(severities), 1, 1, 1)
    out = corrupt_batch(x, name, severities)
    for i, s in enumerate(severities):
        np.testing.assert_array_equal(
            out[i, 0].numpy(), corrupt(INPUT, name, s, np.random.default_rng(0))
        )
    # float input gives the same whole levels, as float
    out_f = corrupt_batch(x.float(), name, severities)
    assert out_f.dtype == torch.float32
    torch.testing.assert_close(out_f, out.float(), rtol=0, atol=0)


def test_batched_mixed_names_and_clean_images():
    names = [None, "quantize", "blur", None, "quantize"]
    sev = torch.tensor([0.9, 0.5, 1.0, 0.2, 1.0])
    x = torch.from_numpy(INPUT)[None, None].repeat(5, 1, 1, 1)
    out = corrupt_batch(x, names, sev)
    assert torch.equal(out[0], x[0]) and torch.equal(out[3], x[3])
    for i in (1, 2, 4):
        ref = corrupt(INPUT, names[i], float(sev[i]), np.random.default_rng(0))
        np.testing.assert_array_equal(out[i, 0].numpy(), ref)


def test_batched_blur_on_large_maps_is_the_exact_box_mean():
    # The original's float32 integral image drifts on large maps; the batched path does not.
    rng = np.random.default_rng(1)
    big = rng.integers(0, 256, (300, 400)).astype(np.uint8)
    out = corrupt_batch(torch.from_numpy(big)[None, None], "blur", [0.5])[0, 0].numpy()
    pad = np.pad(big.astype(np.float64), 2, mode="edge")
    box = sum(pad[i : i + 300, j : j + 400] for i in range(5) for j in range(5))
    np.testing.assert_array_equal(
        out, np.floor(box.astype(np.float32) / np.float32(25)).astype(np.uint8)
    )
    exact = corrupt(big, "blur", 0.5, rng).astype(int)
    assert np.abs(exact - out.astype(int)).max() <= 2


def _exact_many(name: str, s: float, n: int, depth: np.ndarray = INPUT) -> np.ndarray:
    return np.stack([corrupt(depth, name, s, np.random.default_rng(1000 + k)) for k in range(n)])


def _batched_many(
    name: str, s: float, n: int, depth: np.ndarray = INPUT, seed: int = 0
) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    x = torch.from_numpy(depth)[None, None].repeat(n, 1, 1, 1)
    return corrupt_batch(x, name, s, g)[:, 0].numpy()


def _mean_damage(out: np.ndarray, depth: np.ndarray = INPUT) -> np.ndarray:
    return np.abs(out.astype(np.float64) - depth).mean(axis=(1, 2))


@pytest.mark.parametrize("s", [0.2, 0.8])
def test_batched_dropout_zero_fraction(s):
    depth = np.maximum(INPUT, 1)  # no zeros before corruption
    p = 0.01 + 0.39 * s
    frac_b = (_batched_many("dropout", s, 64, depth) == 0).mean()
    frac_e = (_exact_many("dropout", s, 64, depth) == 0).mean()
    assert abs(frac_b - p) < 0.01 and abs(frac_e - p) < 0.01


@pytest.mark.parametrize("s", [0.1, 0.5])
def test_batched_noise_std(s):
    flat = np.full((48, 64), 128, np.uint8)  # no clipping at these sigmas
    sigma = 2 + 34 * s
    diff_b = _batched_many("noise", s, 64, flat).astype(np.float64) - 128
    diff_e = _exact_many("noise", s, 64, flat).astype(np.float64) - 128
    for diff in (diff_b, diff_e):
        assert diff.std() == pytest.approx(np.sqrt(sigma**2 + 1 / 12), rel=0.03)
        # truncation to whole levels shifts the mean by -0.5 (4 standard errors of slack)
        assert diff.mean() == pytest.approx(-0.5, abs=0.05 + 4 * sigma / np.sqrt(diff.size))


def test_batched_hole_at_zero_severity_is_two_4x4_rectangles():
    depth = np.maximum(INPUT, 1)
    zeros = (_batched_many("hole", 0.0, 50, depth) == 0).sum(axis=(1, 2))
    assert zeros.min() >= 16 and zeros.max() <= 32
    assert (zeros == 32).mean() > 0.5  # two separate 4x4 holes usually do not overlap


@pytest.mark.parametrize(
    "name, s, n, rel",
    [
        ("hole", 0.5, 400, 0.08),
        ("hole", 1.0, 400, 0.08),
        ("banding", 0.5, 400, 0.08),
        ("banding", 1.0, 400, 0.08),
        ("scale_shift", 0.5, 1500, 0.08),
        ("scale_shift", 1.0, 1500, 0.08),
    ],
)
def test_batched_random_damage_matches_exact_in_distribution(name, s, n, rel):
    b = _mean_damage(_batched_many(name, s, n)).mean()
    e = _mean_damage(_exact_many(name, s, n)).mean()
    assert b == pytest.approx(e, rel=rel)


@pytest.mark.parametrize("s", [0.3, 0.7, 1.0])
def test_batched_banding_structure(s):
    flat = np.full((48, 64), 128, np.uint8)
    out = _batched_many("banding", s, 16, flat).astype(int)
    n = band_count(s)
    band_h = 48 // n
    for img in out:
        assert (img == img[:, :1]).all()  # each row is one affine map of a constant row
        rows = img[:, 0]
        band = np.minimum(np.arange(48) // band_h, n - 1)
        for k in range(n):
            assert len(set(rows[band == k])) == 1
        assert abs(rows.astype(int) - 128).max() <= 25 * s + 128 * 0.2 * s + 1


def test_batched_scale_shift_is_affine_within_bounds():
    s = 0.6
    ramp = np.tile(np.linspace(60, 190, 64), (48, 1)).astype(np.uint8)
    out = _batched_many("scale_shift", s, 32, ramp).astype(np.float64)
    for img in out:
        ok = (img > 0) & (img < 255)
        a, b = np.polyfit(ramp[ok].astype(np.float64), img[ok] + 0.5, 1)
        assert 1 - 0.35 * s - 0.02 <= a <= 1 + 0.35 * s + 0.02
        assert abs(b) <= 50 * s + 3


def test_batched_generator_reproducibility_and_errors():
    x = torch.from_numpy(INPUT)[None, None].repeat(3, 1, 1, 1)
    a = corrupt_batch(x, "noise", 0.5, torch.Generator().manual_seed(1))
    b = corrupt_batch(x, "noise", 0.5, torch.Generator().manual_seed(1))
    c = corrupt_batch(x, "noise", 0.5, torch.Generator().manual_seed(2))
    assert torch.equal(a, b) and not torch.equal(a, c)
    with pytest.raises(ValueError, match=r"\(B,1,H,W\)"):
        corrupt_batch(x[:, 0], "noise", 0.5)
    with pytest.raises(ValueError, match="NaN"):
        corrupt_batch(torch.full((1, 1, 4, 4), float("nan")), "noise", 0.5)
    with pytest.raises(ValueError, match="valid choices"):
        corrupt_batch(x, "smudge", 0.5)
    with pytest.raises(ValueError, match="3 corruption names"):
        corrupt_batch(x[:2], ["noise"] * 3, 0.5)
    with pytest.raises(ValueError, match="severities"):
        corrupt_batch(x, "noise", [0.1, 0.2])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_batched_on_gpu_matches_cpu():
    x = torch.from_numpy(INPUT)[None, None].repeat(4, 1, 1, 1)
    sev = [0.1, 0.4, 0.7, 1.0]
    for name in ("quantize", "blur"):
        cpu = corrupt_batch(x, name, sev).int()
        gpu = corrupt_batch(x.cuda(), name, sev).cpu().int()
        assert (cpu - gpu).abs().max() <= 1
    g = torch.Generator(device="cuda").manual_seed(0)
    for name in CORRUPTIONS:
        out = corrupt_batch(x.cuda(), name, sev, g)
        assert out.device.type == "cuda" and out.dtype == torch.uint8


# --------------------------------------------------------------------------- sampling
def _reference_draws(seed: int, n: int) -> list[tuple[str | None, float]]:
    """The authors' per-batch order (kja7/geomprompt), written out from docs/corruptions.md."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        if rng.random() < 0.2:
            out.append((None, 0.0))
            continue
        name = CORRUPTIONS[int(rng.integers(0, 7))]
        s = float(rng.uniform(0.1, 0.9))
        out.append((name, s))
        corrupt(INPUT, name, s, rng)  # the corruption's own draws come next
    return out


def test_sampler_follows_the_authors_draw_order():
    sampler = CorruptionSampler()
    rng = np.random.default_rng(99)
    got = []
    for _ in range(40):
        out, spec = sampler(INPUT, rng)
        got.append((spec.name, spec.severity))
        if spec.is_clean:
            np.testing.assert_array_equal(out, INPUT)
    assert got == _reference_draws(99, 40)


def test_sampler_output_equals_corrupt_with_the_continuing_rng():
    sampler = CorruptionSampler()
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    for _ in range(20):
        out, spec = sampler(INPUT, rng_a)
        ref_spec = sampler.sample(rng_b)
        assert spec == ref_spec
        ref = INPUT if spec.is_clean else corrupt(INPUT, spec.name, spec.severity, rng_b)
        np.testing.assert_array_equal(out, ref)


def test_sampler_statistics_numpy_and_torch():
    sampler = CorruptionSampler()
    rng = np.random.default_rng(0)
    specs = [sampler.sample(rng) for _ in range(7000)]
    names, sev = sampler.sample_batch(7000, torch.Generator().manual_seed(0))
    for drawn, severities in (
        ([sp.name for sp in specs], np.array([sp.severity for sp in specs])),
        (names, sev.numpy()),
    ):
        clean = np.array([n is None for n in drawn])
        assert abs(clean.mean() - 0.2) < 0.02
        for name in CORRUPTIONS:
            assert abs(np.mean([n == name for n in drawn]) - 0.8 / 7) < 0.015
        s = severities[~clean]
        assert s.min() >= 0.1 and s.max() <= 0.9 and abs(s.mean() - 0.5) < 0.015
        assert (severities[clean] == 0).all()


def test_sampler_batched_apply_and_validation():
    sampler = CorruptionSampler(p_clean=0.0, severity_range=(0.5, 0.5), names=["quantize"])
    x = torch.from_numpy(INPUT)[None, None].repeat(3, 1, 1, 1)
    out, names, sev = sampler.corrupt_batch(x, torch.Generator().manual_seed(0))
    assert names == ["quantize"] * 3 and torch.all(sev == 0.5)
    ref = corrupt(INPUT, "quantize", 0.5, np.random.default_rng(0))
    assert all(np.array_equal(o[0].numpy(), ref) for o in out)
    assert sampler.sample(np.random.default_rng(0)) == CorruptionSpec("quantize", 0.5)
    with pytest.raises(ValueError, match="p_clean"):
        CorruptionSampler(p_clean=1.5)
    with pytest.raises(ValueError, match="severity_range"):
        CorruptionSampler(severity_range=(0.9, 0.1))
    with pytest.raises(ValueError, match="valid choices"):
        CorruptionSampler(names=["fog"])
