"""What the app's tests share (no tests here): a tiny finished demo folder and a running app.

The demo folder holds what ``geomprompt demo`` leaves for the app, at the smallest size that
runs: 48x64 scenes (4 test frames, 4 classes), a DFormer-Tiny and ViT-Tiny GeomPrompt and
Recovery with random weights, the default router, ``results.json``.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from helpers import write_tiny_dataset

_BUILT: dict[str, Path] = {}
_SERVED: dict[str, str] = {}


def tiny_demo(root: Path) -> Path:
    """The tiny demo folder under ``root`` (built once per test session)."""
    if "demo" in _BUILT:
        return _BUILT["demo"]
    from geomprompt.models.io import save_pretrained
    from geomprompt.routing.router import Router
    from helpers import tiny_prompt

    demo = root / "demo"
    write_tiny_dataset(demo / "data", n_train=2, n_test=4, size=(48, 64), num_classes=4)
    runs = demo / "runs" / "dformer_tiny"
    meta = {"segmenter": "dformer_tiny", "class_names": ["a", "b", "c", "d"]}
    save_pretrained(tiny_prompt(), runs / "geomprompt", method="geomprompt", **meta)
    save_pretrained(
        tiny_prompt("geomprompt_recovery_vits16"), runs / "recovery", method="recovery", **meta
    )
    save_pretrained(lively_segmenter(), runs / "segmenter")
    Router.default().save(runs / "router")
    (demo / "results.json").write_text(json.dumps({"segmenters": {"dformer_tiny": {}}}))
    _BUILT["demo"] = demo
    return demo


def lively_segmenter(seed: int = 0):
    """A 4-class DFormer-Tiny with random weights whose classes vary with the image and the
    depth: at their initial values the layer scales (1e-6) shut every block and the classifier
    gives one class everywhere, so here the layer scales are opened (0.5) and the classifier is
    drawn anew, centred and scaled on the features of two random inputs."""
    import torch

    from geomprompt.models import create_model

    torch.manual_seed(seed)
    model = create_model("dformer_tiny", num_classes=4).eval()
    head = model.decode_head.conv_seg
    feats = {}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "layer_scale" in name:
                p.fill_(0.5)
        hook = head.register_forward_hook(lambda m, i, o: feats.__setitem__("x", i[0]))
        gen = torch.Generator().manual_seed(seed)
        model(torch.randn(2, 3, 64, 64, generator=gen), torch.randn(2, 3, 64, 64, generator=gen))
        hook.remove()
        f = feats["x"]  # (B,C,h,w), what the classifier reads
        mean, std = f.mean(dim=(0, 2, 3)), f.std(dim=(0, 2, 3)) + 1e-6
        head.weight.copy_(torch.randn(head.weight.shape, generator=gen) / std[None, :, None, None])
        head.bias.copy_(-(head.weight[:, :, 0, 0] @ mean))
    return model


def geomprompt_command() -> list[str]:
    """How a user starts the installed package: its ``geomprompt`` entry point next to this
    interpreter (``python -m geomprompt`` where there is none). The environment is passed as it
    is: what it imports is what is installed (or what the caller's own PYTHONPATH names)."""
    script = shutil.which("geomprompt", path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", "geomprompt"]


def start_app(demo: Path, *args: str, timeout: float = 120.0) -> tuple[subprocess.Popen, str]:
    """``geomprompt app --demo DEMO --port 0 ARGS`` in a subprocess; ``(process, url)`` once it
    serves (its output is read until the ``serving on`` line)."""
    env = {**os.environ, "GRADIO_ANALYTICS_ENABLED": "False", "OMP_NUM_THREADS": "1"}
    cmd = [*geomprompt_command(), "app", "--demo", str(demo), "--port", "0", *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    start, seen = time.time(), []
    while time.time() - start < timeout:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if "serving on " in line:  # the rest of its output is read (and dropped) from now on
            threading.Thread(target=proc.stdout.read, daemon=True).start()
            return proc, line.split("serving on ", 1)[1].split()[0]
    proc.kill()
    raise RuntimeError("the app did not start:\n" + "".join(seen))


def app_url(root: Path) -> str:
    """The URL of the tiny demo's app (6 stream frames in bursts of mean 3), started once per
    test session in a subprocess and stopped when the session ends."""
    if "url" not in _SERVED:
        proc, url = start_app(tiny_demo(root), "--stream-frames", "6", "--burst", "3")
        atexit.register(stop_app, proc)
        _SERVED["url"] = url
    return _SERVED["url"]


def stop_app(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
