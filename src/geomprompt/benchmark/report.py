"""What ``geomprompt bench`` reports beyond the timings: the ratios between rows, a summary of
what they mean to a user, and the Markdown tables."""

from __future__ import annotations

from typing import Any

from geomprompt.benchmark.compare import KEEP_MIN_AGREEMENT

__all__ = ["markdown_table", "ratios", "summary"]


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


def _ceiling(report: dict[str, Any]) -> tuple[str, dict[str, Any]] | None:
    """``(threads, ceiling)`` of the roofline at the thread count the rows were timed at (else
    the most threads), or None without a roofline."""
    roofs = (report.get("frame") or {}).get("roofline") or {}
    if not roofs:
        return None
    threads = str(report.get("threads"))
    threads = threads if threads in roofs else max(roofs, key=int)
    ceiling = roofs[threads].get("ceiling")
    return (threads, ceiling) if ceiling else None


def summary(report: dict[str, Any]) -> dict[str, Any]:
    """What the run's measurements mean to a user: the values (keys below, each present only
    when measured) and ``lines``, the same in words.

    * ``fastest_path``, ``fastest_speedup_vs_eager_fp32``: the fastest path that is faster than
      eager fp32 and agrees with it (:data:`~geomprompt.benchmark.compare.KEEP_MIN_AGREEMENT`),
      and how many times faster it is (eager fp32 itself, 1.0, when none is);
    * ``ceiling_max_speedup`` (``ceiling_threads``): the most any path that does GeomPrompt's
      multiply-adds can gain over eager fp32 on this CPU;
    * ``<row>_over_geomprompt``: how many times longer a depth estimator takes than GeomPrompt;
    * ``e2e_da2_vitb_over_geomprompt_<segmenter>``: the same for a whole frame with a segmenter;
    * ``health_check_share``: the routing's depth health check as a share of GeomPrompt's time.
    """
    out: dict[str, Any] = {}
    lines: list[str] = []
    fastest = report["models"].get("geomprompt_fastest")
    if fastest:
        out["fastest_path"] = fastest["path"]
        out["fastest_speedup_vs_eager_fp32"] = fastest["speedup_vs_eager_fp32"]
        agree = fastest.get("min_agreement")
        rule = f" (faster and agreeing on >= {agree:.0%} of the pixels)" if agree else ""
        lines.append(
            f"Fastest path that agrees with eager fp32{rule}: {fastest['path']}, "
            f"{fastest['speedup_vs_eager_fp32']:.2f} times eager fp32."
        )
    ceiling = _ceiling(report)
    if ceiling:
        threads, c = ceiling
        out["ceiling_max_speedup"], out["ceiling_threads"] = c["max_speedup"], int(threads)
        lines.append(
            f"This CPU's ceiling for any path that does GeomPrompt's multiply-adds: "
            f"{c['max_speedup']:.2f} times eager fp32 ({threads} thread(s)); only less work "
            "goes further."
        )
    r = report["ratios"]
    for key in ("da2_vitb", "da2_vitb_plain_attn", "da2_vits", "metric3d_vits"):
        if f"{key}_over_geomprompt" in r:
            out[f"{key}_over_geomprompt"] = r[f"{key}_over_geomprompt"]
            label = report["models"][key].get("label", key)
            lines.append(
                f"{label} takes {r[f'{key}_over_geomprompt']:.2f} times as long as GeomPrompt "
                f"({report['precision']})."
            )
    for key, s in ((report.get("frame") or {}).get("summary") or {}).items():
        if "da2_over_geomprompt" in s:
            out[f"e2e_da2_vitb_over_geomprompt_{key}"] = s["da2_over_geomprompt"]
            lines.append(
                f"A whole frame with {key} ({s['threads']} thread(s)): GeomPrompt "
                f"{s['geomprompt_ms']:.1f} ms, Depth Anything V2 ViT-B {s['da2_vitb_ms']:.1f} ms "
                f"({s['da2_over_geomprompt']:.2f} times as long)."
            )
    health = report.get("health_check")
    if health and health.get("ratio") is not None:
        out["health_check_share"] = health["ratio"]
        lines.append(
            f"The depth health check of routing adds {100 * health['ratio']:.2f}% of "
            "GeomPrompt's time per frame."
        )
    out["lines"] = lines
    return out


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
            f"{j['frames']} test frames ({j['frame_hw'][0]}x{j['frame_hw'][1]}): a path is kept "
            f"when it is faster than eager fp32 and its judged agreement is >= "
            f"{KEEP_MIN_AGREEMENT:.0%}."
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
    summary_lines = report.get("summary", {}).get("lines", [])
    if summary_lines:
        lines += ["", "What this means:", ""] + [f"* {line}" for line in summary_lines]
    return "\n".join(lines) + "\n"
