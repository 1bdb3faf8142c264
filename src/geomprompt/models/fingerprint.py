"""Which segmenter weights a prompt module was trained against.

A GeomPrompt / GeomPrompt-Recovery module is fitted to one frozen segmenter's weights: other
weights of the same architecture (another training run, a fine-tuning, another dataset's
official file) give it a segmenter it never saw. ``geomprompt train`` records the weights'
fingerprint in the module's ``config.json`` (``"segmenter_weights"``: the SHA-256 of the weights
file's bytes and its size); every command that loads a prompt module with a segmenter compares
it with the fingerprint of ``--segmenter-checkpoint`` (:func:`check_segmenter_weights`).

The fingerprint is of the content, not of the path: a copied, moved or renamed file still
matches, and other weights under the old name do not. Checkpoints written before the field
existed record none and are not compared.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

__all__ = ["check_segmenter_weights", "weights_fingerprint", "weights_file"]


def weights_file(checkpoint: str | os.PathLike) -> Path:
    """The file holding a segmenter checkpoint's weights: an official file as it is, the
    ``model.safetensors`` of one of ours (a checkpoint folder or a run folder)."""
    from geomprompt.models.io import WEIGHTS_NAME, resolve_checkpoint_dir

    path = Path(checkpoint)
    if path.is_file():
        return path
    return resolve_checkpoint_dir(path) / WEIGHTS_NAME


#: Fingerprints computed in this process, by (path, size, mtime): a command that checks the
#: weights before loading them does not read them twice.
_SEEN: dict[tuple[str, int, int], dict[str, Any]] = {}


def weights_fingerprint(checkpoint: str | os.PathLike) -> dict[str, Any]:
    """``{"sha256": hex digest, "bytes": size}`` of a segmenter checkpoint's weights file."""
    path = weights_file(checkpoint)
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SEEN:
        with open(path, "rb") as f:
            digest = hashlib.file_digest(f, "sha256").hexdigest()
        _SEEN[key] = {"sha256": digest, "bytes": st.st_size}
    return dict(_SEEN[key])


def check_segmenter_weights(cfg: Any) -> None:
    """Each prompt module ``cfg`` names (``prompt_checkpoint``, ``recovery_checkpoint``) that
    records its segmenter's fingerprint matches ``cfg.segmenter_checkpoint``'s; else a
    ``ValueError`` naming both files. Paths that cannot be read are left to the loaders."""
    from geomprompt.config import flag
    from geomprompt.models.io import CheckpointError, read_config

    seg = getattr(cfg, "segmenter_checkpoint", None)
    if not isinstance(seg, (str, os.PathLike)) or not seg or not Path(seg).exists():
        return
    mine: dict[str, Any] | None = None
    for name in ("prompt_checkpoint", "recovery_checkpoint"):
        path = getattr(cfg, name, None)
        if not isinstance(path, (str, os.PathLike)) or not path:
            continue  # none, or a module given in Python
        try:
            config = read_config(path)
        except (CheckpointError, ValueError, OSError):
            continue
        recorded = config.get("segmenter_weights")
        if not isinstance(recorded, dict) or "sha256" not in recorded:
            continue
        try:
            mine = mine or weights_fingerprint(seg)
        except (CheckpointError, OSError):
            return
        if mine["sha256"] != recorded["sha256"]:
            trained = config.get("segmenter_checkpoint", "other weights")
            raise ValueError(
                f"{flag(name)} {path} was trained against the segmenter weights {trained} "
                f"(sha256 {recorded['sha256'][:12]}, {recorded.get('bytes', '?')} bytes), but "
                f"--segmenter-checkpoint {seg} holds other weights (sha256 "
                f"{mine['sha256'][:12]}, {mine['bytes']} bytes): a prompt module fits only "
                "the frozen weights it was trained with; pass those, or train the prompt "
                "module against these"
            )
