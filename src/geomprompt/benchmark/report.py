"""What ``geomprompt bench`` reports beyond the timings: the ratios between rows, the issue's
must-show checks evaluated on the run, and the Markdown tables."""

from __future__ import annotations

from typing import Any

__all__ = ["checks", "markdown_table", "ratios"]


def ratios(models: dict[str, dict[str, Any]]) -> dict[str, float]:
    """``<key>_over_geomprompt``: how many times slower each model is than GeomPrompt (medians;
    ``..._min``: the same from the fastest run of each, less sensitive to a loaded machine);
    ``eager_fp32_over_fastest``: the fastest path's speedup."""
    out: dict[str, float] = {}
    for stat, suffix in (("median", ""), ("min", "_min")):
        gp = models.get("geomprompt", {}).get("latency_ms", {}).get(stat)
        if not gp:
            continue
        for key, info in models.items():
            value = info.get("latency_ms", {}).get(stat)
            if key not in ("geomprompt", "geomprompt_fastest") and value:
                out[f"{key}_over_geomprompt{suffix}"] = value / gp
    fastest = models.get("geomprompt_fastest")
    if fastest:
        out["eager_fp32_over_fastest"] = fastest["speedup_vs_eager_fp32"]
    return out


def checks(report: dict[str, Any]) -> dict[str, Any]:
    """The issue's must-show conditions, evaluated on this run."""
    r, models = report["ratios"], report["models"]
    checks: dict[str, Any] = {}
    if "da2_vitb_over_geomprompt" in r and report["precision"] == "fp32":
        checks["geomprompt_8x_faster_than_da2_vitb"] = r["da2_vitb_over_geomprompt"] >= 8.0
    if "da2_vitb_plain_attn_over_geomprompt" in r and report["precision"] == "fp32":
        checks["geomprompt_8x_faster_than_da2_vitb_plain_attn"] = (
            r["da2_vitb_plain_attn_over_geomprompt"] >= 8.0
        )
    fastest = models.get("geomprompt_fastest")
    if fastest:
        checks["fastest_2_5x_faster_than_eager_fp32"] = fastest["speedup_vs_eager_fp32"] >= 2.5
        checks["fastest_5x_faster_than_eager_fp32"] = fastest["speedup_vs_eager_fp32"] >= 5.0
        checks["fastest_seg_agreement_99"] = (fastest.get("seg_agreement") or 0.0) >= 0.99
        judged = fastest.get("judge")
        if judged and "agreement" in judged:
            checks["fastest_judged_agreement_99"] = judged["agreement"] >= 0.99
            checks["fastest_demo_miou_change_at_most_0_5"] = abs(judged["miou_change"]) <= 0.5
        ceiling = _ceiling(report)
        if ceiling:  # NO: no path doing GeomPrompt's multiply-adds can reach 5x on this CPU
            checks["cpu_ceiling_allows_5x"] = ceiling["max_speedup"] >= 5.0
    health = report.get("health_check")
    if health and health.get("ratio") is not None:
        checks["health_check_at_most_5pct_of_geomprompt"] = health["ratio"] <= 0.05
    if "e2e_da2_vitb_over_geomprompt_dformer_base" in r:
        checks["e2e_geomprompt_dformer_base_faster_than_da2_vitb"] = (
            r["e2e_da2_vitb_over_geomprompt_dformer_base"] > 1.0
        )
    return checks


def _ceiling(report: dict[str, Any]) -> dict[str, Any] | None:
    """The roofline ceiling at the thread count the models were timed at (else the most)."""
    roofs = (report.get("frame") or {}).get("roofline") or {}
    if not roofs:
        return None
    roof = roofs.get(str(report.get("threads"))) or roofs[max(roofs, key=int)]
    return roof.get("ceiling")


def _fmt(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def markdown_table(report: dict[str, Any]) -> str:
    """The paper-style table (and the fast-path table) as Markdown."""
    lines = [
        f"Device: {report['device']}; frame {report['frame_hw'][0]}x{report['frame_hw'][1]}; "
        f"{report['precision']}; batch 1; {report['runs']} runs after {report['warmup']} warm-up.",
        "",
        "| model | input | params (M) | GMACs (fvcore, no attn) | GMACs (with attn) | "
        "torch GFLOPs | latency median (ms) | p90 (ms) | peak mem (MB) | x GeomPrompt |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    gp = report["models"].get("geomprompt", {}).get("latency_ms", {}).get("median")
    for key, m in report["models"].items():
        lat = m.get("latency_ms", {})
        ratio = lat["median"] / gp if gp and lat.get("median") else None
        lines.append(
            f"| {m.get('label', key)} | {m['input_hw'][0]}x{m['input_hw'][1]} | "
            f"{_fmt(m.get('params_m'), '.2f')} | {_fmt(m.get('macs_g'))} | "
            f"{_fmt(m.get('macs_with_attention_g'))} | {_fmt(m.get('torch_flops_g'))} | "
            f"{_fmt(lat.get('median'))} | {_fmt(lat.get('p90'))} | "
            f"{_fmt(m.get('peak_mem_mb'), '.0f')} | {_fmt(ratio, '.2f')} |"
        )
    if report["fast_paths"]:
        lines += [
            "",
            "| prompt path | median (ms) | p90 (ms) | speedup vs eager fp32 | max abs prompt diff | "
            "seg agreement | max abs logit diff | judged agreement | demo mIoU change | kept |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, p in report["fast_paths"].items():
            lat = p.get("latency_ms", {})
            agree = p.get("seg_agreement_random", p.get("seg_agreement"))
            judged = p.get("judge", {})
            j_agree = judged.get("agreement")
            lines.append(
                f"| {name} | {_fmt(lat.get('median'))} | {_fmt(lat.get('p90'))} | "
                f"{_fmt(p.get('speedup_vs_eager_fp32'), '.2f')} | "
                f"{_fmt(p.get('max_abs_prompt_diff'), '.2e')} | "
                f"{_fmt(None if agree is None else 100 * agree, '.2f')}% | "
                f"{_fmt(p.get('max_abs_logit_diff'), '.2e')} | "
                f"{_fmt(None if j_agree is None else 100 * j_agree, '.2f')}% | "
                f"{_fmt(judged.get('miou_change'), '+.2f')} | "
                f"{'yes' if p.get('kept') else ('error: ' + p['error'] if 'error' in p else 'no')} |"
            )
    first = next((p for p in report["fast_paths"].values() if "by_segmenter" in p), None)
    for seg, v in (first or {}).get("by_segmenter", {}).items():
        weights = report["models"].get(seg, {}).get("weights", "random")
        lines.append(
            f"\nAgreement through {seg} ({weights} weights): control, the fp32 prompt + "
            f"N(0, 0.05) noise, agrees on {100 * v['control_noise_agreement']:.2f}% "
            "(100% means this segmenter ignores prompt errors and cannot judge a path)."
        )
    if report.get("judge"):
        j = report["judge"]
        lines.append(
            f"\nJudged through the trained {j['segmenter']} of {j['folder']} on its "
            f"{j['frames']} test frames ({j['frame_hw'][0]}x{j['frame_hw'][1]}): the fastest "
            "path is the fastest kept path with >= 99% judged agreement."
        )
    if report.get("frame"):
        from geomprompt.benchmark.frame import frame_markdown

        lines += frame_markdown(report["frame"])
    health = report.get("health_check")
    if health and health.get("ratio") is not None:
        lines.append(
            f"\nDepth health check (routing, per frame): {health['health_check_ms']:.1f} ms, "
            f"{100 * health['ratio']:.2f}% of GeomPrompt's {health['geomprompt_ms']:.1f} ms "
            f"({health['size'][0]}x{health['size'][1]})."
        )
    for key, why in report.get("skipped", {}).items():
        lines.append(f"\n{key} skipped: {why}")
    return "\n".join(lines) + "\n"
