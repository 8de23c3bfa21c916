"""Where training runs: the device (``--device``), mixed precision (``--amp``), and torch
DistributedDataParallel when the process was started by ``torchrun`` (nccl on GPUs, gloo on CPUs).

``torchrun --nproc_per_node K snowlo train ...`` starts K copies of the command; each reads its rank
from the environment torchrun sets (RANK, LOCAL_RANK, WORLD_SIZE), takes every K-th pair of each
epoch's order, and DDP averages the gradients. Rank 0 alone writes checkpoints and logs and runs
validation. Nothing here is home-made parallelism: torch.distributed does the communication.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import torch
from torch import nn

from ..runtime.errors import UsageError

AMP_DTYPES = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}


@dataclass(frozen=True)
class Placement:
    """This process's part of a run: its device, its rank among ``world`` processes, the autocast dtype."""

    device: torch.device
    rank: int = 0
    world: int = 1
    amp: torch.dtype | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1

    def wrap(self, model: nn.Module) -> nn.Module:
        """The module to call for training: DDP around ``model`` in a distributed run, else ``model``."""
        if not self.distributed:
            return model
        ids = [self.device.index] if self.device.type == "cuda" else None
        return nn.parallel.DistributedDataParallel(model, device_ids=ids)

    def mean(self, value: float) -> float:
        """``value`` averaged over the ranks (the logged loss of a distributed epoch)."""
        if not self.distributed:
            return value
        tensor = torch.tensor([value], dtype=torch.float64, device=self.device)
        torch.distributed.all_reduce(tensor)
        return float(tensor.item()) / self.world

    def barrier(self) -> None:
        if self.distributed:
            torch.distributed.barrier()


CPU = Placement(torch.device("cpu"))  # one process on the CPU, full precision: the default


def resolve_device(spec: str, local_rank: int = 0) -> torch.device:
    """``auto`` (CUDA when torch sees a GPU, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``. In a
    distributed run ``auto`` / ``cuda`` mean the GPU of this process's local rank."""
    spec = spec.strip().lower()
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cpu":
        return torch.device("cpu")
    if spec == "cuda" or spec.startswith("cuda:"):
        if not torch.cuda.is_available():
            build = f"torch {torch.__version__}" + ("" if torch.version.cuda else ", a CPU-only build")
            raise UsageError(f"--device {spec}: no CUDA device is available to torch ({build}); use --device cpu or auto")
        index = local_rank if spec == "cuda" else _index(spec)
        if index >= torch.cuda.device_count():
            raise UsageError(f"--device {spec}: there are {torch.cuda.device_count()} CUDA devices (cuda:0 .. cuda:{torch.cuda.device_count() - 1})")
        return torch.device("cuda", index)
    raise UsageError(f"--device {spec!r}: expected auto, cpu, cuda or cuda:N")


def _index(spec: str) -> int:
    try:
        return int(spec.split(":", 1)[1])
    except ValueError:
        raise UsageError(f"--device {spec!r}: expected cuda:N with N a number") from None


def check(device: str = "auto", amp: str = "off") -> torch.device:
    """The device this process would train on with these options; UsageError for a bad pair."""
    if amp not in AMP_DTYPES:
        raise UsageError(f"--amp {amp!r}: expected one of {', '.join(AMP_DTYPES)}")
    placed = resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    if amp == "fp16" and placed.type != "cuda":
        raise UsageError("--amp fp16 is for CUDA devices; on the CPU use --amp bf16")
    return placed


def start(device: str = "auto", amp: str = "off") -> Placement:
    """This process's placement; in a torchrun process also joins the process group."""
    placed = check(device, amp)
    world, rank = int(os.environ.get("WORLD_SIZE", "1")), int(os.environ.get("RANK", "0"))
    if placed.type == "cuda":
        torch.cuda.set_device(placed)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if placed.type == "cuda" else "gloo")
    return Placement(placed, rank, world, AMP_DTYPES[amp])


def stop(placement: Placement) -> None:
    if placement.distributed and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def autocast(device: torch.device, dtype: torch.dtype | None):
    """Mixed precision for the networks only (the caller keeps geometry, solve and loss outside it)."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)
