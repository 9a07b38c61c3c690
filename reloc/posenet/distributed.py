"""Training on several processes with torch's own engine: ``torchrun --nproc-per-node N -m reloc.train``.

torchrun starts N copies of the training and tells each its place (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``). Every rank draws the same global batch from the same seed and learns from its own
share of it; DistributedDataParallel averages the gradients, so N ranks take the steps one process
with the same ``--batch-size`` would (BatchNorm statistics aside: each rank's come from its share, unless
the ranks are GPUs, which synchronise them). Rank 0 alone validates, writes the checkpoint and draws
progress bars. Without torchrun there is one rank and none of this runs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from reloc.errors import ConfigError


@dataclass
class Ranks:
    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")  # where collectives put their tensors (NCCL: the GPU)

    @classmethod
    def from_environment(cls) -> Ranks:
        """The place torchrun gave this process; one rank of one without torchrun."""
        return cls(int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)))

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def start(self, device: torch.device) -> None:
        """Join the process group: NCCL between GPUs, gloo between CPU processes."""
        self.device = device
        if self.distributed and not dist.is_initialized():
            if device.type == "cuda":
                torch.cuda.set_device(device)
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")

    def stop(self) -> None:
        if self.distributed and dist.is_initialized():
            dist.destroy_process_group()

    def check_batch_size(self, batch_size: int) -> None:
        """The global batch must split evenly: DDP averages the ranks' gradients with equal weights."""
        if self.distributed and batch_size % self.world_size:
            raise ConfigError(f"--batch-size {batch_size} is the global batch: it must divide among the "
                              f"{self.world_size} processes (a multiple of {self.world_size})")

    def share(self, n: int) -> slice:
        """This rank's rows of a global batch of ``n``: contiguous, sizes within one of each other."""
        bounds = np.linspace(0, n, self.world_size + 1).round().astype(int)
        return slice(int(bounds[self.rank]), int(bounds[self.rank + 1]))

    def mean(self, values: dict[str, float]) -> dict[str, float]:
        """``values`` averaged over the ranks (every rank gets the result)."""
        if not self.distributed or not values:
            return values
        t = torch.tensor(list(values.values()), dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return dict(zip(values, (t / self.world_size).cpu().tolist()))

    def barrier(self) -> None:
        if self.distributed:
            dist.barrier()
