"""Where and how code runs: device, precision, seeds and PyTorch DDP, for every command.

One code path for one process and for ``torchrun`` (nccl on GPU, gloo on CPU): training,
evaluation, sweeps and the benchmark all read the device, the precision and the process group
from here.
"""

from __future__ import annotations

import functools
import os
import platform
import random
import warnings
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from geomprompt.config import PRECISIONS

__all__ = [
    "EVAL_SEED",
    "PRECISIONS",
    "DistInfo",
    "all_reduce_sum",
    "autocast",
    "barrier",
    "cpu_has_bf16",
    "eval_seed",
    "is_main_process",
    "process_group",
    "rank_and_world",
    "resolve_device",
    "resolve_precision",
    "seed_everything",
    "setup",
    "teardown",
]


# The authors' evaluation seed (12345): corruption draws ``default_rng(12345 + seed + index*10007)``
# and DFormer's per-image NMF bases ``manual_seed(12345 + seed + index)``; ``--seed 0`` (the
# default) reproduces their draws.
from geomprompt.corruptions.sampling import EVAL_SEED  # noqa: E402


def eval_seed(seed: int) -> int:
    """The evaluation RNG base for ``--seed seed`` (``EVAL_SEED + seed``)."""
    return EVAL_SEED + int(seed)


def _local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", "0"))


def resolve_device(device: str | torch.device | None = "auto") -> torch.device:
    """``auto``/``None`` -> this process's CUDA device when there is one (``LOCAL_RANK`` under
    torchrun), else the CPU; ``cpu``, ``cuda`` or ``cuda:N`` as asked, with an error that says
    what to pass when CUDA is asked for and absent."""
    if isinstance(device, torch.device):
        return device
    text = "auto" if device is None else str(device).strip().lower()
    if text == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda", _local_rank())
        return torch.device("cpu")
    if text != "cpu" and text != "cuda" and not text.startswith("cuda:"):
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}")
    try:
        dev = torch.device(text)
    except RuntimeError:
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"--device {device} was asked for, but this machine has no CUDA device: "
                "pass --device cpu (or auto)"
            )
        if dev.index is None:
            dev = torch.device("cuda", _local_rank())
    return dev


def resolve_precision(precision: str, device: torch.device) -> str:
    """``--precision`` as it applies on ``device``: ``fp32``, ``bf16`` or ``fp16``."""
    if precision not in PRECISIONS:
        raise ValueError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision == "auto":
        return "fp16" if device.type == "cuda" else "fp32"
    if precision == "fp16" and device.type != "cuda":
        raise ValueError("--precision fp16 needs a CUDA device; use --precision bf16 on a CPU")
    return precision


def cpu_cores() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one), at least 1.

    What ``all`` means in thread-count options: unlike ``torch.get_num_threads()`` it does not
    change when a command has set torch's thread count.
    """
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


#: The CPU flags that mean bf16 matrix products in hardware (x86 AVX512-BF16 / AMX, Arm BF16).
BF16_FLAGS: tuple[str, ...] = ("avx512_bf16", "amx_bf16", "bf16")


@functools.cache
def cpu_flags() -> frozenset[str]:
    """This CPU's feature flags (Linux ``/proc/cpuinfo``: x86 ``flags``, Arm ``Features``);
    empty where the OS does not say."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


@functools.cache
def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (:data:`BF16_FLAGS`). Elsewhere ``False``:
    without it PyTorch and OpenVINO emulate bf16 and a bf16 step costs several times an fp32 one
    (10x seen on an AVX2 CPU)."""
    return bool(cpu_flags() & set(BF16_FLAGS))


def autocast(device: torch.device, precision: str) -> AbstractContextManager:
    """``torch.autocast`` for ``bf16`` / ``fp16`` (after :func:`resolve_precision`), else nothing.

    bf16 on a CPU without bf16 hardware (:func:`cpu_has_bf16`) runs, slowly, with a warning."""
    precision = resolve_precision(precision, device)
    if precision == "fp32":
        return nullcontext()
    if precision == "bf16" and device.type == "cpu" and not cpu_has_bf16():
        warnings.warn(
            f"--precision bf16 on this CPU ({platform.processor() or platform.machine()}) is "
            "emulated: it has no AVX512-BF16/AMX, so bf16 is several times slower than fp32; "
            "use --precision fp32 (or auto)",
            stacklevel=2,
        )
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device.type, dtype=dtype)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ---------------------------------------------------------------------------- distributed
@dataclass(frozen=True)
class DistInfo:
    """This process's place in the job (one process: rank 0 of 1)."""

    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup(device: str | torch.device | None = "auto") -> DistInfo:
    """Read torchrun's environment, start the process group when there are several processes,
    and pick this process's device (``auto``: its ``LOCAL_RANK`` GPU, or the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = _local_rank()
    dev = resolve_device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank, world, local, dev)


@contextmanager
def process_group(device: str | torch.device | None = "auto") -> Iterator[DistInfo]:
    """``with process_group(device) as info:`` :func:`setup` on entry, :func:`teardown` on exit."""
    info = setup(device)
    try:
        yield info
    finally:
        teardown()


def teardown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def rank_and_world() -> tuple[int, int]:
    """``(rank, world size)`` of the running process group, ``(0, 1)`` without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def is_main_process() -> bool:
    return rank_and_world()[0] == 0


def all_reduce_sum(t: torch.Tensor, device: torch.device | None = None) -> torch.Tensor:
    """Sum ``t`` over processes, on a copy (the input is untouched); ``t`` itself for one process.

    With nccl the sum runs on ``device`` (default: ``t``'s) and the result comes back to ``t``'s
    device; gloo sums on the CPU.
    """
    if rank_and_world()[1] == 1:
        return t
    where = (device or t.device) if dist.get_backend() == "nccl" else torch.device("cpu")
    out = t.detach().to(where).clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out.to(t.device)


def barrier() -> None:
    if rank_and_world()[1] > 1:
        dist.barrier()
