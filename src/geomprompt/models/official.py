"""Official DFormer / DFormerv2 / GeminiFusion checkpoints: where they come from, one strict loader.

The loader reads ``.pth`` / ``.pth.tar`` with ``weights_only=True``, unwraps ``model`` /
``state_dict`` / ``segmenter``, strips ``module.``, drops exactly the documented unused keys
(DFormer v1 ``backbone.norm0..3.*``; GeminiFusion ``score_predictor.*``; none for DFormerv2) and
loads strictly. Any other mismatch raises one :class:`~geomprompt.models.io.CheckpointError`
listing missing, unexpected and mis-shaped keys, and naming the variant and class count the file
looks like (searched in the model's family first, then in the other segmenter families).
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from geomprompt.models.io import (
    CheckpointError,
    StateDictDiff,
    from_pretrained,
    is_geomprompt_checkpoint,
)
from geomprompt.models.registry import create_model, list_models, model_family

#: Keys the official files carry that the official models never use (VCIP-RGBD/DFormer v1 and
#: JiaDingCN/GeminiFusion files; see docs/segmenters.md). DFormerv2 files: none (``None``). The
#: keys of this table are the segmenter families.
_DROP: dict[str, re.Pattern[str] | None] = {
    "dformer": re.compile(r"^backbone\.norm[0-3]\.(weight|bias)$"),
    "dformerv2": None,
    "geminifusion": re.compile(r"^score_predictor\."),
}
_WRAPPERS = ("model", "state_dict", "segmenter")


@dataclass(frozen=True)
class OfficialCheckpoint:
    """A released segmenter checkpoint (manual download only; nothing is fetched)."""

    model: str
    dataset: str
    num_classes: int
    filename: str
    source: str
    licence: str
    reported_miou: float
    protocol: str
    input_convention: str
    note: str = ""


_DFORMER_SRC = (
    "DFormer README (github.com/VCIP-RGBD/DFormer): Google Drive / OneDrive / Baidu links"
)
_GF_SRC = "GeminiFusion GitHub release SUN_v2 (github.com/JiaDingCN/GeminiFusion/releases)"
_DF_CONV = "BGR order, x/255 ImageNet-normalised by position; depth (d/255-0.48)/0.28 on 3 channels"
_GF_CONV = "RGB order, ImageNet-normalised; depth d/255 on 3 channels"
_V2_SRC = (
    "DFormer README (github.com/VCIP-RGBD/DFormer), DFormerv2 column: HuggingFace "
    "bbynku/DFormerv2 (DFormerv2/{folder}/) / BaiduNetdisk"
)
_V2_LICENCE = "MIT (repository LICENSE; the README adds: non-commercial use only)"
_V2_CONV = (
    "{order} order, x/255 ImageNet-normalised by position; depth (d/255-0.48)/0.28 on 3 "
    "channels, channel 0 read as the geometry prior"
)
_V2_NOTE = (
    "File name as the DFormer eval scripts and third-party code spell it "
    "(checkpoints/trained/{filename}; not checked against a listing of the HuggingFace repo). "
    "mIoU: the DFormerv2 paper's table (an image in the README), as cited by third-party "
    "evaluation scripts; not confirmed from the paper's text here."
)

OFFICIAL_CHECKPOINTS: dict[str, OfficialCheckpoint] = {
    f"{m}.{ds}": OfficialCheckpoint(
        m, ds, k, f"{prefix}_DFormer_{size}.pth", _DFORMER_SRC, "MIT", miou, "dformer", _DF_CONV
    )
    for ds, prefix, k, mious in (
        ("sunrgbd", "SUNRGBD", 37, (48.8, 50.0, 51.2, 52.5)),
        ("nyuv2", "NYUv2", 40, (51.8, 53.6, 55.6, 57.2)),
    )
    for (m, size), miou in zip(
        (
            ("dformer_tiny", "Tiny"),
            ("dformer_small", "Small"),
            ("dformer_base", "Base"),
            ("dformer_large", "Large"),
        ),
        mious,
    )
}
OFFICIAL_CHECKPOINTS.update(
    {
        "geminifusion_mit_b3.sunrgbd": OfficialCheckpoint(
            "geminifusion_mit_b3",
            "sunrgbd",
            37,
            "mit-b3.pth.tar",
            _GF_SRC,
            "MIT",
            52.7,
            "geminifusion",
            _GF_CONV,
        ),
        "geminifusion_mit_b5.sunrgbd": OfficialCheckpoint(
            "geminifusion_mit_b5",
            "sunrgbd",
            37,
            "mit_b5.pth.tar",
            _GF_SRC,
            "MIT",
            53.3,
            "geminifusion",
            _GF_CONV,
        ),
    }
)


for _ds, _folder, _suffix, _order, _mious, _extra in (
    ("sunrgbd", "SUNRGBD", "SUNRGBD", "RGB", (51.5, 52.8, 53.3), ""),
    (
        "nyuv2",
        "NYU",
        "NYU",
        "BGR",
        (56.0, 57.7, 58.4),
        " Official NYUDepthv2 configs evaluate at scale 1 with flip (--scales 1); S and B use "
        "decoder_embed_dim 512 (the builders pick it from num_classes=40).",
    ),
):
    for (_size, _name), _miou in zip(
        (("small", "Small"), ("base", "Base"), ("large", "Large")), _mious, strict=True
    ):
        _file = f"DFormerv2_{_name}_{_suffix}.pth"
        OFFICIAL_CHECKPOINTS[f"dformerv2_{_size}.{_ds}"] = OfficialCheckpoint(
            f"dformerv2_{_size}",
            _ds,
            37 if _ds == "sunrgbd" else 40,
            _file,
            _V2_SRC.format(folder=_folder),
            _V2_LICENCE,
            _miou,
            "dformer",
            _V2_CONV.format(order=_order),
            _V2_NOTE.format(filename=_file) + _extra,
        )


def official_filename(model: str, dataset: str = "sunrgbd") -> str | None:
    """The released file of ``model`` trained on ``dataset`` (e.g. ``dformer_base`` ->
    ``SUNRGBD_DFormer_Base.pth``), or ``None`` when none is released.

    :data:`OFFICIAL_CHECKPOINTS` is the one table of official file names: messages and listings
    that name a file read it through this function.
    """
    record = OFFICIAL_CHECKPOINTS.get(f"{model}.{dataset}")
    return None if record is None else record.filename


def official_filenames(family: str, dataset: str = "sunrgbd") -> dict[str, str]:
    """Model name -> released file for the ``family`` (``dformer`` / ``geminifusion``) models
    trained on ``dataset``."""
    return {
        c.model: c.filename
        for c in OFFICIAL_CHECKPOINTS.values()
        if c.dataset == dataset and c.model.startswith(f"{family}_")
    }


def torch_load_failure(err: BaseException) -> str:
    """Why ``torch.load(..., weights_only=True)`` refused a file, in one short clause (not
    torch's advice to load it with ``weights_only=False``, which runs the code a file holds)."""
    text = str(err).strip()
    if "Unsupported global" in text or "This file can still be loaded" in text:
        return "it pickles Python objects, e.g. a whole model, not only tensors"
    if "Weights only load failed" in text or "UnpicklingError" in type(err).__name__:
        return "it is not a file written by torch.save, or it is damaged"
    return (text.splitlines() or [type(err).__name__])[0][:160]


def read_official_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read an official file and return its state dict, unwrapped and without ``module.``."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, pickle with code, not a torch file...
        raise CheckpointError(
            f"cannot read {path} as a PyTorch checkpoint ({torch_load_failure(err)}): expected "
            "an official .pth / .pth.tar state dict saved by torch.save (is the download "
            "complete?), or one of our checkpoint folders"
        ) from None
    for key in _WRAPPERS:
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(
            f"{path} holds no state dict (looked for a bare dict of tensors or one under "
            f"{', '.join(_WRAPPERS)})"
        )
    return {k.removeprefix("module."): v for k, v in obj.items()}


def clean_state_dict(state: dict[str, torch.Tensor], family: str) -> dict[str, torch.Tensor]:
    """Drop exactly the documented unused keys of ``family``."""
    drop = _DROP[family]
    if drop is None:
        return dict(state)
    return {k: v for k, v in state.items() if not drop.search(k)}


def _family_models(family: str) -> list[str]:
    """The registered models of one family (``list_models("dformer")`` also lists DFormerv2)."""
    return [n for n in list_models(family) if model_family(n) == family]


def _architecture_hints(state: dict[str, torch.Tensor], family: str) -> dict[str, int]:
    """Builder options a file fixes beyond the variant and class count (DFormerv2: the decoder
    width, 1024 or 512 depending on the official config)."""
    if family != "dformerv2" or "decode_head.conv_seg.weight" not in state:
        return {}
    hints = {"decoder_channels": int(state["decode_head.conv_seg.weight"].shape[1])}
    if "decode_head.squeeze.conv.weight" in state:
        hints["ham_channels"] = int(state["decode_head.squeeze.conv.weight"].shape[0])
    return hints


@functools.lru_cache(maxsize=64)
def _meta_state(name: str, num_classes: int, **kwargs: int) -> dict[str, torch.Size]:
    """Names -> shapes of a registered model's state dict (built on the meta device; cached:
    callers must not modify the result)."""
    with torch.device("meta"):
        model = create_model(name, num_classes=num_classes, **kwargs)
    return {k: v.shape for k, v in model.state_dict().items()}


def _class_count(state: dict[str, torch.Tensor], family: str) -> int | None:
    """Infer the class count from the classifier's shape (the keys whose first dimension
    follows ``num_classes``)."""
    name = _family_models(family)[0]
    a, b = _meta_state(name, 3), _meta_state(name, 5)
    keys = [k for k in a if a[k] != b[k] and len(a[k]) > 0 and a[k][0] == 3]
    for key in keys:
        if key in state:
            return int(state[key].shape[0])
    return None


def describe_state_dict(state: dict[str, torch.Tensor], family: str) -> str:
    """Which registered variant and class count a cleaned state dict looks like: the variants of
    ``family`` first, then (without an exact match) those of the other segmenter families."""
    best, best_k, best_score = None, 0, 0.0
    for fam in [family, *(f for f in _DROP if f != family)]:
        k = _class_count(state, fam)
        if k is None:
            continue
        hints = _architecture_hints(state, fam)
        for name in _family_models(fam):
            ref = _meta_state(name, k, **hints)
            same = sum(1 for n, s in ref.items() if n in state and state[n].shape == s)
            score = same / max(len(ref), len(state))
            if score > best_score:
                best, best_k, best_score = name, k, score
        if best_score == 1.0:
            break
    if best is None:
        return "it does not look like any registered variant"
    exact = " exactly" if best_score == 1.0 else f" most closely ({best_score:.0%} of keys agree)"
    return f"it looks{exact} like {best} with num_classes={best_k}"


def load_official_checkpoint(model: nn.Module, path: str | os.PathLike) -> nn.Module:
    """Load an official DFormer / DFormerv2 / GeminiFusion file into ``model``, strictly."""
    family = getattr(model, "family", None)
    if family not in _DROP:
        raise CheckpointError(
            "official checkpoints exist only for DFormer / DFormerv2 / GeminiFusion models"
        )
    return _strict_load(model, clean_state_dict(read_official_state_dict(path), family), path)


def _strict_load(model: nn.Module, state: dict[str, torch.Tensor], path: str | os.PathLike):
    family = model.family
    diff = StateDictDiff.of(model, state)
    missing, unexpected, shaped = diff.missing, diff.unexpected, diff.shapes
    if diff:
        name = getattr(model, "model_name", type(model).__name__)
        lines = [
            f"{path} does not fit {name} (num_classes={getattr(model, 'num_classes', '?')}); "
            f"{describe_state_dict(state, family)}.",
            f"  missing ({len(missing)}): {missing[:10]}{' ...' if len(missing) > 10 else ''}",
            f"  unexpected ({len(unexpected)}): {unexpected[:10]}"
            f"{' ...' if len(unexpected) > 10 else ''}",
            f"  mis-shaped ({len(shaped)}): {shaped[:10]}{' ...' if len(shaped) > 10 else ''}",
            "Pick the matching --segmenter variant and class count.",
        ]
        raise CheckpointError("\n".join(lines))
    model.load_state_dict(state, strict=True)
    return model


def load_segmenter_model(name: str, checkpoint: str | os.PathLike | None, **kwargs) -> nn.Module:
    """Build segmenter ``name`` and load ``checkpoint``: one of ours (folder, weights file or run
    folder) or an official ``.pth`` / ``.pth.tar`` (class count read from the file unless
    ``num_classes`` is given). ``checkpoint=None`` gives random weights."""
    family = model_family(name)
    if family not in _DROP:
        choices = [n for f in _DROP for n in _family_models(f)]
        raise ValueError(f"{name} is not a segmenter; choose one of {choices}")
    if checkpoint is None:
        return create_model(name, **kwargs)
    if is_geomprompt_checkpoint(checkpoint):
        return from_pretrained(checkpoint, expected_model=name, **kwargs)
    state = clean_state_dict(read_official_state_dict(checkpoint), family)
    kwargs.setdefault("num_classes", _class_count(state, family) or 37)
    for key, value in _architecture_hints(state, family).items():
        kwargs.setdefault(key, value)
    return _strict_load(create_model(name, **kwargs), state, checkpoint)
