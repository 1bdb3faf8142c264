"""Four clients on the web app at once for a minute: requests answered, errors, latency, memory.

Starts ``geomprompt app --demo DIR --port 0`` in a subprocess, then ``--clients`` threads, each
with its own ``gradio_client.Client``, call the app's API for ``--seconds``: the explorer
(``/explore``) on a random test frame, corruption and severity (a step of the slider), and the
stream player (``/stream_frame``) on a random frame of the stream. Reports every request
answered or failed, the latency percentiles and the server's resident memory (RSS) at the
start, after the first request of each client and at the end.

    nice python benchmarks/app_load.py --demo demo_out --clients 4 --seconds 60
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import threading
import time
from pathlib import Path


def rss_mib(pid: int) -> float:
    """The resident memory of process ``pid`` (and its children), MiB (Linux)."""
    total = 0
    for p in [pid, *_children(pid)]:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return round(total / 1024, 1)


def _children(pid: int) -> list[int]:
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    return [int(k) for k in kids]


def start(demo: str, stream_frames: int) -> tuple[subprocess.Popen, str]:
    """The app in a subprocess, and its URL once it serves."""
    cmd = [sys.executable, "-m", "geomprompt", "app", "--demo", demo, "--port", "0",
           "--stream-frames", str(stream_frames)]  # fmt: skip
    env = {**os.environ, "GRADIO_ANALYTICS_ENABLED": "False"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)  # fmt: skip
    for line in proc.stdout:
        if "serving on " in line:
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, line.split("serving on ", 1)[1].split()[0]
    raise SystemExit(f"the app did not start (exit {proc.wait()})")


def client_loop(url: str, seconds: float, seed: int, frames: list[str], stream: int,
                out: dict) -> None:  # fmt: skip
    """One client: random requests until ``seconds`` have passed; latencies and errors in
    ``out``."""
    from gradio_client import Client

    from geomprompt.corruptions import list_corruptions

    rng = random.Random(seed)
    client = Client(url, verbose=False)
    corruptions = ["missing", *list_corruptions()]
    end = time.time() + seconds
    while time.time() < end:
        t0 = time.perf_counter()
        try:
            if rng.random() < 0.75:
                severity = round(rng.randrange(0, 21) * 0.05, 2)
                args = ("test frame", rng.choice(frames), None, None, rng.choice(corruptions))
                result = client.predict(*args, severity, api_name="/explore")[-1]
            else:
                result = client.predict(rng.randrange(stream), api_name="/stream_frame")[-1]
            if "error" in result:
                raise RuntimeError(result["error"])
            out["latency"].append((time.perf_counter() - t0) * 1e3)
        except Exception as err:  # noqa: BLE001 - every failure is counted and reported
            out["errors"].append(repr(err)[:300])
        out.setdefault("first_done", time.time())


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    return round(ordered[min(len(ordered) - 1, int(q * len(ordered)))], 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demo", required=True, help="a finished `geomprompt demo` folder")
    p.add_argument("--clients", type=int, default=4, help="clients at once (default: 4)")
    p.add_argument("--seconds", type=float, default=60.0, help="how long (default: 60)")
    p.add_argument("--stream-frames", type=int, default=24, help="stream length (default: 24)")
    p.add_argument("--out", help="also write the result as JSON here")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    from geomprompt.app.models import demo_sources
    from geomprompt.data import RGBDDataset

    found = demo_sources(args.demo)
    names = RGBDDataset(found.data, "test").names
    frames = [f"{i}: {n}" for i, n in enumerate(names)]
    proc, url = start(args.demo, args.stream_frames)
    try:
        rss = {"start": rss_mib(proc.pid)}
        outs = [{"latency": [], "errors": []} for _ in range(args.clients)]
        threads = [
            threading.Thread(target=client_loop,
                             args=(url, args.seconds, k, frames, args.stream_frames, outs[k]))
            for k in range(args.clients)
        ]  # fmt: skip
        t0 = time.time()
        for t in threads:
            t.start()
        while any("first_done" not in o for o in outs) and time.time() - t0 < args.seconds:
            time.sleep(0.5)
        rss["after first requests"] = rss_mib(proc.pid)
        peak = rss["after first requests"]
        while any(t.is_alive() for t in threads):
            time.sleep(1.0)
            peak = max(peak, rss_mib(proc.pid))
        rss["end"], rss["peak"] = rss_mib(proc.pid), peak
        wall = time.time() - t0
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    latency = [x for o in outs for x in o["latency"]]
    errors = [e for o in outs for e in o["errors"]]
    result = {
        "clients": args.clients,
        "seconds": round(wall, 1),
        "requests_answered": len(latency),
        "errors": len(errors),
        "error_examples": errors[:3],
        "latency_ms": {
            "p50": _percentile(latency, 0.5),
            "p95": _percentile(latency, 0.95),
            "max": round(max(latency), 1) if latency else None,
        },  # fmt: skip
        "server_rss_mib": rss,
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
