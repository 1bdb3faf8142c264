"""Procedural RGB-D indoor scenes in the SUN RGB-D layout (the demo's and CI's dataset).

Rooms with a floor, walls, a ceiling and furniture built from boxes and cylinders, rendered
through a pinhole camera by analytic ray casting (depth), Lambertian shading with procedural
textures (RGB) and per-pixel class labels. The classes are chosen so that depth carries
information RGB alone does not (see :mod:`.materials`), while RGB keeps the geometric cues
(shading by surface orientation, perspective, occlusion, contact shadows, position in the image)
that a learned prompt can recover.

Usage::

    from geomprompt.data.synth import generate_dataset
    generate_dataset("synth", n_train=200, n_test=50, size=(96, 128), seed=0)

    # camera paths through rooms, with depth failures on the stream (see .sequences)
    from geomprompt.data.synth import SequenceOptions, generate_sequences
    generate_sequences("seqs", SequenceOptions(sequences=4, frames=60, size=(96, 128)))

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from geomprompt.data.synth.render import Frame, depth_to_uint8, render_random
from geomprompt.data.synth.scene import SYNTH_CLASSES
from geomprompt.data.synth.sequences import SequenceOptions, generate_sequences
from geomprompt.data.synth.writer import generate_dataset, image_rng, render_item

__all__ = [
    "SYNTH_CLASSES",
    "Frame",
    "SequenceOptions",
    "depth_to_uint8",
    "generate_dataset",
    "generate_sequences",
    "image_rng",
    "render_item",
    "render_random",
]
