"""The page: the explorer and the stream player as Gradio blocks, wired to
:mod:`geomprompt.app.views`.

Its API (what ``gradio_client`` calls): ``/explore`` (source, frame, colour file, depth file,
corruption, severity -> the eight images, the verdict, the latency, the messages, the summary),
``/stream_frame`` (frame index -> the frame, the timeline, the running mIoU, the messages, the
summary), ``/stream_tick`` (what the play timer calls: frame index -> the next index and the same
outputs), ``/stream_play`` and ``/stream_pause``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.app.explorer import MISSING, Explorer
from geomprompt.app.models import ROUTE_PANELS
from geomprompt.app.player import StreamPlayer
from geomprompt.app.render import ROUTE_NAMES
from geomprompt.app.views import DEPTH_PANELS, SOURCES, View, explore_view, stream_view
from geomprompt.depth_formats import FORMATS as DEPTH_FORMATS

__all__ = ["TICK_SECONDS", "build_page", "theme"]

#: The stream player's pace while playing (one frame per tick).
TICK_SECONDS = 0.6


def theme() -> Any:
    """Gradio's default theme with the system's fonts (nothing fetched from the web)."""
    gr = _gradio()
    system = ["ui-sans-serif", "system-ui", "sans-serif"]
    return gr.themes.Default(font=system, font_mono=["ui-monospace", "monospace"])


def _gradio() -> Any:
    from geomprompt.extras import require

    return require("gradio", "geomprompt app")


def _image(gr: Any, label: str, key: str) -> Any:
    """A read-only image panel (PNG: exact pixels), ``#panel-<key>`` on the page."""
    return gr.Image(
        label=label, type="numpy", format="png", interactive=False, height=260,
        elem_id=f"panel-{key}",
    )  # fmt: skip


def _outputs(
    view: View, images: tuple[str, ...], texts: tuple[str, ...], keep: bool = False
) -> list[Any]:
    """The view as the listeners' outputs; an error also as a warning toast. ``keep``: the
    images the view has not computed yet stay as they are (until the next output)."""
    gr = _gradio()
    if view.status and "error" in view.summary:
        gr.Warning(view.summary["error"])
    shown = [view.images.get(k) for k in images]
    return [
        *(gr.skip() if keep and image is None else _png_file(image) for image in shown),
        *(view.text.get(k, "") for k in texts),
        view.status,
        view.summary,
    ]


_FOLDER: list[Path] = []  # this process's image folder, made on first use


def _png_file(image: np.ndarray | None) -> str | None:
    """``(H,W,3)`` uint8 RGB -> a PNG file named by its content in this process's folder,
    written whole under another name and renamed into place.

    Handing Gradio a file (it copies it into its cache the same way) rather than the array
    keeps two sessions that show the same image (the same frame and setting, the sensor's own
    depth) from serving it while the other rewrites it in place: a half-written file's request
    ends early and the browser or client gets a broken image."""
    if image is None:
        return None
    import atexit
    import hashlib
    import os
    import shutil
    import tempfile

    import cv2

    if not _FOLDER:
        _FOLDER.append(Path(tempfile.mkdtemp(prefix="geomprompt-app-")))
        atexit.register(shutil.rmtree, _FOLDER[0], ignore_errors=True)
    bgr = image[..., ::-1] if image.ndim == 3 and image.shape[2] == 3 else image
    ok, png = cv2.imencode(".png", np.ascontiguousarray(bgr))
    if not ok:
        raise ValueError(f"an image of shape {image.shape} could not be encoded as PNG")
    path = _FOLDER[0] / f"{hashlib.sha256(png.tobytes()).hexdigest()[:32]}.png"
    if not path.exists():
        fd, staging = tempfile.mkstemp(dir=_FOLDER[0], suffix=".part")
        with os.fdopen(fd, "wb") as f:
            f.write(png.tobytes())
        os.replace(staging, path)
    return str(path)


def build_page(explorer: Explorer, player: StreamPlayer, title: str = "geomprompt") -> Any:
    """The ``gr.Blocks`` of the app (not launched)."""
    from geomprompt.corruptions import list_corruptions

    gr = _gradio()
    models = explorer.models
    frames = models.frame_names()
    with gr.Blocks(title=title, analytics_enabled=False) as page:
        gr.Markdown(_header(models.info))
        with gr.Tab("Frame explorer"):
            with gr.Row():
                source = gr.Radio(list(SOURCES), value=SOURCES[0], label="frame")
                choice = gr.Dropdown(
                    frames, value=frames[0], label="test frame", allow_custom_value=True,
                    elem_id="frame-choice",
                )  # fmt: skip
                colour = gr.File(label="upload colour (PNG/JPEG)", type="filepath")
                depth = gr.File(label="upload depth (grey PNG, 8-bit or 16-bit mm, optional)",
                                type="filepath")  # fmt: skip
                depth_format = gr.Dropdown(["auto", *DEPTH_FORMATS], value="auto",
                                           label="depth format", elem_id="depth-format")  # fmt: skip
            with gr.Row():
                corruption = gr.Dropdown(
                    [MISSING, *list_corruptions()], value="hole", label="corruption",
                    elem_id="corruption",
                )  # fmt: skip
                severity = gr.Slider(
                    0.0, 1.0, value=0.0, step=0.05, label="severity", elem_id="severity"
                )
            status = gr.Markdown(elem_id="explorer-status")
            with gr.Row():
                depth_images = [_image(gr, n, f"depth{i}") for i, n in enumerate(DEPTH_PANELS)]
            with gr.Row():
                seg_images = [
                    _image(gr, f"segmentation: {ROUTE_NAMES[r]}", r) for r in ROUTE_PANELS
                ]
            with gr.Row():
                verdict = gr.Markdown(elem_id="explorer-verdict")
                latency = gr.Markdown(elem_id="explorer-latency")
            summary = gr.JSON(label="summary", visible=False)

        def explore(*args: Any) -> Iterator[list[Any]]:
            """The router's choice first when the setting is new, then every route."""
            panels = ((*DEPTH_PANELS, *ROUTE_PANELS), ("verdict", "latency"))
            view = explore_view(explorer, *args, first=True)
            complete = "error" in view.summary or view.summary["complete"]
            yield _outputs(view, *panels, keep=not complete)
            if not complete:
                yield _outputs(explore_view(explorer, *args), *panels)

        gr.on(
            [
                page.load,
                source.change,
                choice.change,
                colour.change,
                depth.change,
                depth_format.change,
                corruption.change,
                severity.change,
            ],  # fmt: skip
            explore,
            [source, choice, colour, depth, corruption, severity, depth_format],
            [*depth_images, *seg_images, verdict, latency, status, summary],
            api_name="explore",
            trigger_mode="always_last",  # a change while one computes: run the latest after it
        )
        _stream_tab(gr, page, player)
    return page


def _stream_tab(gr: Any, page: Any, player: StreamPlayer) -> None:
    """The stream player: the frame, its timeline, the running mIoU; play / pause / slider."""
    with gr.Tab("Stream player"):
        with gr.Row():
            play = gr.Button("Play", variant="primary", elem_id="stream-play")
            pause = gr.Button("Pause", elem_id="stream-pause")
            index = gr.Slider(
                0, len(player) - 1, value=0, step=1, label="stream frame", elem_id="stream-index"
            )
        video = gr.Image(label="colour | corrupted depth | auto", type="numpy", format="png",
                         interactive=False, elem_id="stream-frame")  # fmt: skip
        timeline = gr.Image(label="route of every frame", type="numpy", format="png",
                            interactive=False, height=90, elem_id="stream-timeline")  # fmt: skip
        miou = gr.Markdown(elem_id="stream-miou")
        status = gr.Markdown()
        summary = gr.JSON(label="stream summary", visible=False)
        timer = gr.Timer(TICK_SECONDS, active=False)
        outputs = [video, timeline, miou, status, summary]

        def show(i: Any) -> list[Any]:
            return _outputs(stream_view(player, i), ("frame", "timeline"), ("miou",))

        def tick(i: Any) -> list[Any]:
            nxt = min(int(i or 0) + 1, len(player) - 1)
            done = nxt >= len(player) - 1
            return [nxt, *show(nxt), gr.Timer(active=not done)]

        gr.on(
            [page.load, index.input], show, [index], outputs, api_name="stream_frame",
            trigger_mode="always_last",
        )  # fmt: skip
        play.click(lambda: gr.Timer(active=True), None, [timer], api_name="stream_play")
        pause.click(lambda: gr.Timer(active=False), None, [timer], api_name="stream_pause")
        timer.tick(tick, [index], [index, *outputs, timer], api_name="stream_tick")


def _header(info: dict[str, Any]) -> str:
    return (
        "## GeomPrompt: break the depth, watch each route repair it\n"
        f"Segmenter **{info.get('segmenter')}** ({info.get('segmenter_checkpoint')}), "
        f"router {info.get('router')}, frames of {info.get('data')} ({info.get('split')})."
    )
