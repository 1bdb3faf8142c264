"""Writing the segmentation of a recording as a Rerun ``.rrd`` (the ``[rerun]`` extra);
``rerun FILE.rrd`` opens it.

Entities, on the timelines ``stamp`` (the colour frames' stamps) and ``frame`` (their index):

* ``camera/rgb``: the colour image; ``camera/depth``: the sensor depth in metres
  (``DepthImage``, ``meter=1``; absent on frames without paired depth);
* ``camera/prompt``: the depth the segmenter was fed (GeomPrompt's prompt, the repaired or the
  sensor depth), 0..255;
* ``camera/segmentation``: the labels (``SegmentationImage``), named and coloured by the
  static ``AnnotationContext`` logged at ``camera``;
* ``route/health_score`` and ``route/depth_paired`` (scalars), ``route/route`` (text: route,
  verdict and kind); ``camera/pinhole`` from the CameraInfo when there is one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["RerunWriter"]


class RerunWriter:
    """``RerunWriter(path, class_names, colours, camera=None)``: ``colours`` ``(K, 3)`` uint8,
    one per class; :meth:`write` per frame, :meth:`close`."""

    def __init__(
        self, path: str | Path, class_names: list[str], colours: Any,
        camera: dict[str, Any] | None = None,
    ) -> None:  # fmt: skip
        from geomprompt.extras import require

        rr = require("rerun", "writing --rerun recordings")
        self.rr = rr
        self.path = Path(path)
        self.rec = rr.RecordingStream("geomprompt", recording_id=self.path.stem)
        self.rec.save(str(self.path))
        labels = [
            (i, name, tuple(int(c) for c in colours[i])) for i, name in enumerate(class_names)
        ]
        self.rec.log("camera", rr.AnnotationContext(labels), static=True)
        if camera is not None:
            self.rec.log(
                "camera",
                rr.Pinhole(focal_length=[camera["fx"], camera["fy"]],
                           principal_point=[camera["cx"], camera["cy"]],
                           width=camera["width"], height=camera["height"]),
                static=True,
            )  # fmt: skip
        self.frames = 0

    def write(self, frame: Any, result: Any, record: dict[str, Any]) -> None:
        """One frame: its :class:`~geomprompt.recordings.RecordedFrame`, the
        :class:`~geomprompt.predict.PipelineResult` and its route record."""
        rr, rec = self.rr, self.rec
        rec.set_time("stamp", timestamp=np.datetime64(int(frame.stamp_ns), "ns"))
        rec.set_time("frame", sequence=int(frame.index))
        rec.log("camera/rgb", rr.Image(frame.rgb))
        if frame.depth_m is not None:
            rec.log("camera/depth", rr.DepthImage(np.nan_to_num(frame.depth_m, nan=0.0), meter=1.0))
        rec.log("camera/prompt", rr.Image(result.prompt))
        rec.log("camera/segmentation", rr.SegmentationImage(result.labels.astype(np.uint8)))
        score = record["health"]["score"]
        rec.log("route/health_score", rr.Scalars([float("nan") if score is None else score]))
        rec.log("route/depth_paired", rr.Scalars([float(record["depth_paired"])]))
        h = record["health"]
        rec.log("route/route", rr.TextLog(f"{record['route']} ({h['verdict']}, {h['kind']})"))
        self.frames += 1

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()
