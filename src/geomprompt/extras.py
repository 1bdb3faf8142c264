"""Optional dependencies: which extra brings each package, and the one-line message when one is
missing.

The core install (``pip install -e .``) runs the models, training, evaluation and prediction.
The extras add what only some commands use:

========== ================================ ===========================================
extra      packages                         what needs them
========== ================================ ===========================================
deploy     onnx, onnxruntime, openvino,     ``export``, ``predict --backend``, bench's
           nncf                             fast paths
baselines  transformers                     ``eval --depth-source da2`` (Depth Anything V2),
                                            bench's DA2 rows (skipped without it)
train      tensorboard                      training logs for TensorBoard
reports    matplotlib                       ``report``, the figures of ``sweep``,
                                            ``stream-eval`` and ``demo`` (without it they
                                            write their tables and say so)
robot      rosbags, mcap                    ROS 1 / ROS 2 bags and MCAP files in ``predict``
rerun      rerun-sdk                        ``predict --rerun FILE.rrd``
app        gradio                           ``geomprompt app``, the local web app
cluster    submitit                         ``reproduce`` / ``demo --executor slurm``
realsense  pyrealsense2                     ``predict realsense`` (a live RealSense camera)
all        all of the above but realsense
========== ================================ ===========================================
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from types import ModuleType

__all__ = [
    "BACKEND_PACKAGES",
    "EXTRAS",
    "MissingExtraError",
    "figures_available",
    "install_hint",
    "missing_extra",
    "missing_of",
    "require",
    "require_all",
]

#: Optional package (top-level import name) -> the extra that installs it.
EXTRAS: dict[str, str] = {
    "onnx": "deploy",
    "onnxruntime": "deploy",
    "openvino": "deploy",
    "nncf": "deploy",
    "transformers": "baselines",
    "tensorboard": "train",
    "matplotlib": "reports",
    "rosbags": "robot",
    "mcap": "robot",
    "rerun": "rerun",
    "gradio": "app",
    "gradio_client": "app",
    "submitit": "cluster",
    "pyrealsense2": "realsense",
}

#: The packages each graph backend runs on (``predict --backend``, bench's graph paths): the
#: modules are exported to ONNX first.
BACKEND_PACKAGES: dict[str, tuple[str, ...]] = {
    "onnxruntime": ("onnx", "onnxruntime"),
    "openvino": ("onnx", "openvino"),
}

#: Packages a single option needs beyond its extra (``export --dynamo``).
_BY_HAND: dict[str, str] = {"onnxscript": "pip install onnxscript"}


class MissingExtraError(ModuleNotFoundError):
    """An optional package is not installed; the message says which extra brings it."""


def install_hint(package: str) -> str:
    """How to install ``package``: the extra that brings it (``pip install -e ".[deploy]"``)."""
    top = package.split(".")[0]
    if top in EXTRAS:
        extra = EXTRAS[top]
        return f'install the [{extra}] extra: pip install -e ".[{extra}]" (in the checkout)'
    return _BY_HAND.get(top, f"pip install {top}")


def missing_extra(err: BaseException) -> str | None:
    """The one-line message for an import error of an optional package, else ``None``."""
    if isinstance(err, MissingExtraError):
        return str(err)
    name = getattr(err, "name", None)
    if not isinstance(err, ModuleNotFoundError) or not name:
        return None
    top = name.split(".")[0]
    if top not in EXTRAS and top not in _BY_HAND:
        return None
    return f"the optional package {top} is not installed: {install_hint(top)}"


def require(package: str, what: str) -> ModuleType:
    """Import ``package``, or raise :class:`MissingExtraError` saying that ``what`` needs it and
    which extra to install.

    Args:
        package: the import name, e.g. ``"openvino"`` or ``"matplotlib.pyplot"``.
        what: what needs it, for the message, e.g. ``"the OpenVINO backend"``.
    """
    try:
        return importlib.import_module(package)
    except ModuleNotFoundError as err:
        top = package.split(".")[0]
        if err.name is None or err.name.split(".")[0] != top:
            raise  # something the package itself imports is missing: not ours to explain
        raise MissingExtraError(
            f"{top} is not installed ({what} needs it): {install_hint(top)}", name=top
        ) from None


def require_all(packages: Iterable[str], what: str) -> None:
    """:func:`require` each of ``packages`` (the first missing one raises)."""
    for package in packages:
        require(package, what)


def missing_of(packages: Iterable[str], what: str) -> str | None:
    """The one-line message for the first of ``packages`` that is not installed, else ``None``
    (for work that is skipped, not refused, without its extra)."""
    try:
        require_all(packages, what)
    except MissingExtraError as err:
        return str(err)
    return None


def figures_available(command: str) -> bool:
    """Whether matplotlib can draw ``command``'s figures. Without it, one line on stderr says
    the figures are skipped (the tables are still written) and which extra adds them; call it
    before the work, so the line comes first."""
    import sys

    message = missing_of(["matplotlib"], "drawing figures")
    if message is not None:
        print(f"{command}: figures skipped (the tables are written): {message}", file=sys.stderr,
              flush=True)  # fmt: skip
    return message is None
