"""A deterministic, resumable batch order shared by one process and many.

Each epoch draws one permutation of the dataset (``torch.Generator`` seeded ``seed + epoch``),
drops the tail that does not fill a whole optimizer step, and splits each step's global batch of
``G = micro_batch * world_size * accum`` indices into chunks of ``micro_batch``: chunk
``m * world_size + rank`` goes to micro-step ``m`` of process ``rank``. One process with
``accum = 2`` therefore sees exactly the micro-batches that two processes with ``accum = 1`` see,
which makes runs comparable across world sizes, and starting at any step resumes exactly.
"""

from __future__ import annotations

import torch


class StepBatchSampler:
    """Yields lists of dataset indices: this process's micro-batches for one epoch.

    Args:
        n: dataset size.
        micro_batch: samples per forward pass on one process.
        accum: gradient-accumulation steps per optimizer step.
        rank, world_size: this process and the number of processes.
        seed: base seed; epoch ``e`` uses ``seed + e``.
    """

    def __init__(
        self, n: int, micro_batch: int, accum: int, rank: int, world_size: int, seed: int
    ) -> None:
        self.n, self.micro_batch, self.accum = n, micro_batch, accum
        self.rank, self.world_size, self.seed = rank, world_size, seed
        self.global_batch = micro_batch * accum * world_size
        if self.global_batch > n:
            raise ValueError(
                f"one optimizer step needs {self.global_batch} images (batch {micro_batch} x "
                f"accumulation {accum} x {world_size} processes) but the split has {n}: lower "
                "--batch-size or --effective-batch"
            )
        self.epoch = 0
        self.start_step = 0

    @property
    def steps_per_epoch(self) -> int:
        return self.n // self.global_batch

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        """Select the epoch, and the optimizer step within it to start from (for resuming)."""
        self.epoch, self.start_step = epoch, start_step

    def __len__(self) -> int:
        return (self.steps_per_epoch - self.start_step) * self.accum

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed + self.epoch)
        perm = torch.randperm(self.n, generator=g).tolist()
        b = self.micro_batch
        for step in range(self.start_step, self.steps_per_epoch):
            base = step * self.global_batch
            for m in range(self.accum):
                chunk = m * self.world_size + self.rank
                yield perm[base + chunk * b : base + (chunk + 1) * b]
