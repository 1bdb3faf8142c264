"""The one training loop behind ``train`` and ``train-segmenter`` (nanoGPT-style).

One code path for CPU, one GPU and ``torchrun`` (DDP detected from the environment), rank-0 I/O,
gradient accumulation that keeps the effective batch, warm-up + poly per optimizer step, gradient
clipping, EMA, atomic ``last``/``best`` checkpoints and exact resumption: the data order comes
from :class:`~geomprompt.training.sampler.StepBatchSampler`, augmentation from per-sample seeds
and the global torch RNG is re-seeded from the step before every forward, so a resumed run
repeats exactly what the uninterrupted one does.

:func:`fit` runs :func:`_set_up` (run folder, data, module, optimizer, resumption), then per
epoch :func:`_train_epoch` (micro-batches :func:`_forward_backward`, optimizer steps
:func:`_optimizer_step`, :func:`_after_step`: logs and mid-epoch checkpoints),
:func:`_validate` (``best/``) and :func:`_save_last` (``last/``), and :func:`_finish`.
"""

from __future__ import annotations

import copy
import math
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from geomprompt import runtime as D
from geomprompt.config import write_config
from geomprompt.runtime import DistInfo, seed_everything
from geomprompt.training.checkpoint import (
    load_last,
    load_state,
    prepare_run_dir,
    save_checkpoint,
)
from geomprompt.training.config import TrainConfig
from geomprompt.training.logs import ScalarLog
from geomprompt.training.sampler import StepBatchSampler
from geomprompt.training.schedule import lr_factor
from geomprompt.training.tasks import Task
from geomprompt.utils import write_json


class TrainingError(RuntimeError):
    """Training stopped; the message says at which step and batch, and what was kept."""

    for_user = True  # the console script prints the message as one line (exit 2)


def _kept(run: Path) -> str:
    """What a stopped run keeps: its ``last/`` checkpoint, or nothing yet."""
    if (run / "last").is_dir():
        return f"the last good checkpoint is {run / 'last'}"
    return f"no checkpoint was written to {run} yet"


@torch.no_grad()
def ema_update(ema: nn.Module, model: nn.Module, rate: float) -> None:
    """``ema.lerp_(w, rate)`` for floating parameters; buffers copied."""
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p.detach(), rate)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def _micro_seed(seed: int, step: int, micro: int, accum: int, rank: int, world: int) -> int:
    return (seed * 1_000_003 + (step * accum + micro) * world + rank) % (2**63)


@dataclass
class Progress:
    """What a run has done: ``step`` .. ``history`` are saved in ``last/`` and restored by
    ``--resume``; ``n_images`` and ``t_train`` count this process's training throughput."""

    step: int = 0
    best: float = -math.inf
    best_epoch: int = -1
    history: list[dict[str, Any]] = field(default_factory=list)
    n_images: int = 0
    t_train: float = 0.0


@dataclass
class Trainer:
    """What :func:`_set_up` builds once for a run and every later stage reads."""

    task: Task
    cfg: TrainConfig
    info: DistInfo
    run: Path
    train_set: Dataset
    val_set: Dataset
    module: nn.Module
    net: nn.Module  # ``module``, wrapped in DDP under torchrun
    ema: nn.Module | None
    optimizer: torch.optim.Optimizer
    base_lrs: list[float]
    scaler: torch.amp.GradScaler
    precision: str  # resolved: fp32, bf16 or fp16
    sampler: StepBatchSampler
    accum: int  # micro-batches per optimizer step
    total_steps: int
    warmup_steps: int
    log: ScalarLog

    @property
    def spe(self) -> int:
        """Optimizer steps per epoch."""
        return self.sampler.steps_per_epoch


def fit(
    task: Task,
    cfg: TrainConfig,
    *,
    resume: bool = False,
    force: bool = False,
    stop_after_steps: int | None = None,
) -> dict[str, Any]:
    """Train ``task`` (a :mod:`geomprompt.training.tasks` task) with ``cfg``.

    Args:
        task: builds the module and computes the loss and validation predictions.
        cfg: the resolved config (written to ``cfg.out/config.yaml``).
        resume: continue the run in ``cfg.out`` from ``last/``.
        force: start over in an existing run folder.
        stop_after_steps: stop (as if killed) after this many optimizer steps; for tests.

    Returns:
        The run summary (also written to ``summary.json``).
    """
    t_start = time.time()
    with D.process_group(cfg.device) as info:
        t, progress = _set_up(task, cfg, info, resume, force)
        first_step = progress.step  # where this process started: 0, or the step last/ records
        for epoch in range(progress.step // t.spe, cfg.epochs):
            _train_epoch(t, progress, epoch, stop_after_steps)
            if (epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs:
                _validate(t, progress, epoch)
            _save_last(t, progress)
            D.barrier()
        return _finish(t, progress, first_step, t_start)


# ---------------------------------------------------------------------------------- set-up
def _set_up(
    task: Task, cfg: TrainConfig, info: DistInfo, resume: bool, force: bool
) -> tuple[Trainer, Progress]:
    """Run folder, datasets, module, optimizer, EMA and (with ``resume``) the saved state."""
    device = info.device
    precision = D.resolve_precision(cfg.precision, device)
    run = Path(cfg.out)
    if info.is_main:
        prepare_run_dir(run, resume, force)
    D.barrier()
    seed_everything(cfg.seed)  # identical initialisation on every rank
    train_set, val_set = task.build(cfg, device, info)
    module: nn.Module = task.module
    accum = _accumulation(cfg, info)
    world = info.world_size
    sampler = StepBatchSampler(len(train_set), cfg.batch_size, accum, info.rank, world, cfg.seed)
    groups = task.param_groups(cfg)
    optimizer = torch.optim.AdamW(groups, weight_decay=cfg.weight_decay, fused=True)
    scaler = torch.amp.GradScaler("cuda", enabled=precision == "fp16")
    ema = copy.deepcopy(module).requires_grad_(False) if cfg.ema else None
    t = Trainer(
        task=task,
        cfg=cfg,
        info=info,
        run=run,
        train_set=train_set,
        val_set=val_set,
        module=module,
        net=module,
        ema=ema,
        optimizer=optimizer,
        base_lrs=[g["lr"] for g in optimizer.param_groups],
        scaler=scaler,
        precision=precision,
        sampler=sampler,
        accum=accum,
        total_steps=cfg.epochs * sampler.steps_per_epoch,
        warmup_steps=int(round(cfg.warmup_epochs * sampler.steps_per_epoch)),
        log=ScalarLog(None),
    )
    progress = _restore(t) if resume else Progress()
    if info.is_main:  # only once the run is known to start (a refused --resume keeps its own)
        write_config(cfg, run / "config.yaml")
    D.barrier()
    if info.enabled:
        t.net = DDP(module, device_ids=[device.index] if device.type == "cuda" else None)
    t.log = ScalarLog(run / "tb" if info.is_main else None)
    return t, progress


def _accumulation(cfg: TrainConfig, info: DistInfo) -> int:
    """Micro-batches per optimizer step that keep ``cfg.effective_batch`` (a note when the
    effective batch is not a multiple of the per-step images)."""
    world = info.world_size
    accum = max(1, cfg.effective_batch // (cfg.batch_size * world))
    if accum * cfg.batch_size * world != cfg.effective_batch and info.is_main:
        print(
            f"note: effective batch {cfg.effective_batch} is not a multiple of batch "
            f"{cfg.batch_size} x {world} processes; using {accum * cfg.batch_size * world}"
        )
    return accum


def _restore(t: Trainer) -> Progress:
    """Load ``last/`` into the module, EMA, optimizer and scaler; the progress it records."""
    folder, model_state, ema_state, state = load_last(t.run)
    # last/ holds what task.saveable() returns (the segmenter's keys lack ``model.``).
    load_state(t.task.saveable(t.module), model_state, folder / "model.safetensors")
    if t.ema is not None and ema_state is not None:
        load_state(t.task.saveable(t.ema), ema_state, folder / "ema.safetensors")
    t.optimizer.load_state_dict(state["optimizer"])
    t.scaler.load_state_dict(state["scaler"])
    progress = Progress(state["step"], state["best"], state["best_epoch"])
    progress.history = state.get("history", [])
    if t.info.is_main:
        print(
            f"resuming {t.run} at optimizer step {progress.step} (epoch {progress.step // t.spe})"
        )
    return progress


# ------------------------------------------------------------------------------- one epoch
def _train_epoch(t: Trainer, p: Progress, epoch: int, stop_after_steps: int | None) -> None:
    """The optimizer steps of ``epoch`` from ``p.step`` on (a resumed epoch starts mid-way)."""
    cfg = t.cfg
    t.task.on_epoch(epoch, cfg, [t.module] + ([t.ema] if t.ema is not None else []))
    t.sampler.set_epoch(epoch, p.step - epoch * t.spe)
    loader = DataLoader(
        t.task.train_view(t.train_set, epoch),
        batch_sampler=t.sampler,
        num_workers=cfg.workers,
        persistent_workers=False,
    )
    t.net.train()
    bar = tqdm(
        total=len(t.sampler) // t.accum,
        desc=f"epoch {epoch + 1}/{cfg.epochs}",
        disable=not t.info.is_main,
        leave=False,
        dynamic_ncols=True,
    )
    logs: dict[str, float] = {}
    t0 = time.time()
    for micro, batch in enumerate(loader):
        m = micro % t.accum
        if m == 0:
            _set_lr(t, p.step)
        _forward_backward(t, batch, p.step, epoch, m, logs)
        p.n_images += len(batch["index"]) * t.info.world_size
        if m < t.accum - 1:
            continue
        reduced = _optimizer_step(t, p, logs)
        logs = {}
        img_s = p.n_images / max(p.t_train + time.time() - t0, 1e-9)
        bar.set_postfix(loss=f"{reduced.get('loss', 0.0):.3f}", img_s=f"{img_s:.1f}")
        bar.update(1)
        if _after_step(t, p, reduced, stop_after_steps):
            bar.close()
            _save_last(t, p)
            raise TrainingError(f"stopped after {p.step} optimizer steps (as asked)")
    bar.close()
    p.t_train += time.time() - t0


def _set_lr(t: Trainer, step: int) -> None:
    """Warm-up + poly learning rate of optimizer step ``step`` in every group."""
    factor = lr_factor(step, t.warmup_steps, t.total_steps, t.cfg.poly_power)
    for g, base in zip(t.optimizer.param_groups, t.base_lrs):
        g["lr"] = base * factor


def _forward_backward(
    t: Trainer, batch: dict[str, Any], step: int, epoch: int, m: int, logs: dict[str, float]
) -> None:
    """Loss and gradients of micro-batch ``m`` of optimizer step ``step`` (DDP syncs on the
    last one); its scalars, divided by the accumulation, are added to ``logs``."""
    info, device = t.info, t.info.device
    torch.manual_seed(_micro_seed(t.cfg.seed, step, m, t.accum, info.rank, info.world_size))
    sync = nullcontext() if (not info.enabled or m == t.accum - 1) else t.net.no_sync()
    with sync:
        with D.autocast(device, t.precision):
            loss, scalars = t.task.loss(t.net, batch, device, t.cfg)
        bad = torch.tensor([0.0 if torch.isfinite(loss) else 1.0], device=device)
        if float(D.all_reduce_sum(bad)) > 0:
            names = list(batch.get("name", []))
            raise TrainingError(
                f"non-finite loss at optimizer step {step} (epoch {epoch}, micro-batch "
                f"{m}) on images {names}; {_kept(t.run)}. "
                "Lower the learning rate, or try --precision fp32."
            )
        t.scaler.scale(loss / t.accum).backward()
    for k, v in scalars.items():
        logs[k] = logs.get(k, 0.0) + float(v) / t.accum


def _optimizer_step(t: Trainer, p: Progress, logs: dict[str, float]) -> dict[str, float]:
    """Clip, step, EMA; ``p.step`` advances and ``p.history`` gets the step's scalars.

    Returns:
        ``logs`` averaged over the processes.
    """
    if t.cfg.grad_clip > 0:
        t.scaler.unscale_(t.optimizer)
        torch.nn.utils.clip_grad_norm_(t.module.parameters(), t.cfg.grad_clip)
    t.scaler.step(t.optimizer)
    t.scaler.update()
    t.optimizer.zero_grad(set_to_none=True)
    if t.ema is not None:
        ema_update(t.ema, t.module, t.cfg.ema_rate)
    p.step += 1
    world, device = t.info.world_size, t.info.device
    reduced = {
        k: float(D.all_reduce_sum(torch.tensor([v], device=device))) / world
        for k, v in logs.items()
    }
    lrs = [g["lr"] for g in t.optimizer.param_groups]
    p.history.append({"step": p.step, "lr": lrs, **reduced, **t.task.scalars()})
    return reduced


def _after_step(
    t: Trainer, p: Progress, reduced: dict[str, float], stop_after_steps: int | None
) -> bool:
    """TensorBoard scalars every ``log_every`` steps, ``last/`` every ``checkpoint_every``
    steps (the epoch's end writes it anyway); whether to stop here (``stop_after_steps``)."""
    cfg, step = t.cfg, p.step
    if t.log.enabled and (step % cfg.log_every == 0 or step == t.total_steps):
        t.log.add_all("train", reduced, step)
        t.log.add("train/lr", t.optimizer.param_groups[-1]["lr"], step)
        t.log.add_all("train", t.task.scalars(), step)
    end_of_epoch = step % t.spe == 0
    if cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and not end_of_epoch:
        _save_last(t, p)
    return stop_after_steps is not None and step >= stop_after_steps


# ------------------------------------------------------------------ validation, checkpoints
def _validate(t: Trainer, p: Progress, epoch: int) -> None:
    """Validation mIoU of the EMA (or the raw weights) after ``epoch``; a new best is saved
    as ``best/``."""
    eval_model = t.ema if t.ema is not None else t.module
    metrics = t.task.validate(eval_model, t.val_set, t.info.device, t.info, t.cfg)
    if not t.info.is_main:
        return
    miou, acc = metrics["miou"], metrics["pixel_accuracy"]
    p.history.append({"step": p.step, "epoch": epoch + 1, "val_miou": miou})
    t.log.add("val/miou", miou, p.step)
    t.log.add("val/pixel_accuracy", acc, p.step)
    tqdm.write(f"epoch {epoch + 1}: val mIoU {miou:.2f} (pixel acc {acc:.2f})")
    if miou > p.best:
        p.best, p.best_epoch = miou, epoch + 1
        meta = {"val_miou": miou, "epoch": epoch + 1}
        meta["weights"] = "ema" if t.ema is not None else "raw"
        save_checkpoint(
            t.run, "best", t.task.saveable(eval_model), metadata={**t.task.metadata(t.cfg), **meta}
        )


def _trainer_state(t: Trainer, p: Progress) -> dict[str, Any]:
    """What ``last/trainer_state.pt`` holds (read back by :func:`_restore`)."""
    return {
        "optimizer": t.optimizer.state_dict(),
        "scaler": t.scaler.state_dict(),
        "step": p.step,
        "best": p.best,
        "best_epoch": p.best_epoch,
        "history": p.history,
    }


def _save_last(t: Trainer, p: Progress) -> None:
    """Write ``last/`` (rank 0): weights, EMA and the trainer state."""
    if t.info.is_main:
        save_checkpoint(
            t.run,
            "last",
            t.task.saveable(t.module),
            ema=t.task.saveable(t.ema) if t.ema is not None else None,
            trainer_state=_trainer_state(t, p),
            metadata=t.task.metadata(t.cfg),
        )


def _finish(t: Trainer, p: Progress, first_step: int, t_start: float) -> dict[str, Any]:
    """The run summary, written to ``summary.json`` (rank 0)."""
    summary = {
        "best_val_miou": p.best,
        "best_epoch": p.best_epoch,
        "steps": p.step,
        "start_step": first_step,
        "seconds": time.time() - t_start,
        "train_images_per_second": p.n_images / max(p.t_train, 1e-9),
        "world_size": t.info.world_size,
        "history": p.history,
    }
    if t.info.is_main:
        write_json(t.run / "summary.json", summary)
        t.log.close()
        print(f"best validation mIoU {p.best:.2f} at epoch {p.best_epoch} ({t.run / 'best'})")
    return summary
