"""``geomprompt demo --quick`` end to end: the integration test of the whole package.

It checks the direction of the paper's comparisons (not the time, not the full demo's margins).
"""

import json
import shlex

import pytest

from geomprompt.demo import DEPTH_SOURCES, run_demo


@pytest.mark.slow
def test_quick_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    results = run_demo(out, quick=True, seed=0)
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["segmenters"].keys() == results["segmenters"].keys()
    assert set(on_disk["segmenters"]) == {"dformer_tiny", "geminifusion_mit_b0"}
    report = (out / "report.md").read_text()
    assert "Table 1" in report and "geomprompt train" in report and "![" in report
    gains: list[float] = []
    for name, seg in on_disk["segmenters"].items():
        s = {k: v["miou"] for k, v in seg["depth_sources"].items()}
        assert set(s) == set(DEPTH_SOURCES)
        assert all(0.0 <= v <= 100.0 for v in s.values())
        assert s["gt"] > s["zeros"], (name, s)
        assert s["geomprompt"] > s["zeros"], (name, s)
        rows = seg["robustness"]
        assert {(r["corruption"], r["severity"]) for r in rows} == {
            (c, v) for c in ("quantize", "dropout", "noise") for v in (0.1, 0.5, 0.9)
        }
        gains.extend(r["recovery_miou"] - r["broken_miou"] for r in rows if r["severity"] == 0.9)
    # The quick run trains Recovery for two epochs: over both segmenters and the three
    # corruptions at severity 0.9 it must repair more than it breaks.
    assert sum(gains) / len(gains) > 0, gains
    assert on_disk["seconds"] > 0
    # every command the report prints to reproduce a number is one the CLI accepts
    from geomprompt.cli import build_parser

    parser = build_parser()
    assert len(on_disk["commands"]) >= 1 + 2 * (2 + len(DEPTH_SOURCES) + 1)
    for command in on_disk["commands"]:
        words = shlex.split(command)
        assert words[0] == "geomprompt", command
        parser.parse_args(words[1:])  # exits (fails the test) on an unknown flag


def test_jobs_run_after_what_they_need_and_the_sweep_is_split(monkeypatch):
    """The scheduler (sequential mode, same dependency rules as the pool) runs every job once."""
    import geomprompt.demo as demo

    order: list[tuple[str, str]] = []

    def fake_job(stage, name, *args):
        order.append((stage, name))
        return {"timings": {}, "commands": [], "results": []}

    monkeypatch.setattr(demo, "_job", fake_job)
    done = demo._run_jobs(("a", "b"), demo.QUICK, "data", "out", 0, 0, parallel=False)
    sweeps = [f"sweep:{c}" for c in demo.SWEEP_CORRUPTIONS]
    expected = {(s, n) for n in "ab" for s in ("segmenter", "prompt", "recovery", "eval", *sweeps)}
    assert set(done) == expected and len(order) == len(expected)
    for i, (stage, name) in enumerate(order):
        for need in demo._NEEDS[stage.split(":")[0]]:
            assert (need, name) in order[:i], (stage, name, order)


def test_recovery_trains_at_its_own_learning_rates():
    """GeomPrompt keeps the plan's rates; Recovery (a few epochs from the identity) gets its own."""
    from geomprompt.demo import FULL, QUICK, _configs

    for plan in (FULL, QUICK):
        _, cfg = _configs("dformer_tiny", plan, "data", "out", 0, 0)
        prompt, recovery = cfg["prompt"], cfg["recovery"]
        assert (prompt.lr_encoder, prompt.lr_decoder) == (plan.lr_encoder, plan.lr_decoder)
        assert (recovery.lr_encoder, recovery.lr_decoder) == (
            plan.recovery_lr_encoder,
            plan.recovery_lr_decoder,
        )
        assert recovery.lr_decoder > prompt.lr_decoder and recovery.method == "recovery"
