"""PyTorch's own distribution, and nothing home-made: ``torchrun`` + torch.distributed + DDP.

``torchrun --nproc-per-node N --no-python exoapp train ...`` starts N processes and sets ``RANK``,
``WORLD_SIZE`` and ``LOCAL_RANK`` (plus ``MASTER_ADDR``/``MASTER_PORT``) in each. :func:`init_distributed`
reads them and joins the process group: gloo on CPUs, nccl when CUDA is available (one GPU per local
rank). Without those variables it is a single process and touches no process group at all.
:func:`wrap_model` wraps the model in DistributedDataParallel, which all-reduces the gradients in
``backward``, when there is more than one process; the trainer shards the data with
DistributedSampler.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn

from exoapp.errors import ExoappError


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits in the job."""

    rank: int  # global rank, 0 .. world_size - 1
    world_size: int  # number of processes
    local_rank: int  # rank on this machine (selects the GPU under nccl)
    device: torch.device  # where this process's model and batches live
    is_main: bool  # rank 0: the one that prints, shows progress and writes files

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def _env_int(name: str) -> int:
    raw = os.environ[name]
    try:
        return int(raw)
    except ValueError:
        raise ExoappError(
            f"{name}={raw!r}: not an integer", hint="start the job with torchrun, or unset RANK/WORLD_SIZE"
        ) from None


def init_distributed() -> DistInfo:
    """Join torchrun's process group when its variables are set; a single process otherwise."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        dev = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
        return DistInfo(0, 1, 0, dev, True)
    rank = _env_int("RANK")
    world = _env_int("WORLD_SIZE")
    local = _env_int("LOCAL_RANK") if "LOCAL_RANK" in os.environ else 0
    if world < 1 or not 0 <= rank < world:
        raise ExoappError(
            f"RANK={rank}, WORLD_SIZE={world}: inconsistent", hint="start the job with torchrun"
        )
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
        device, backend = torch.device("cuda", local), "nccl"
    else:
        device, backend = torch.device("cpu"), "gloo"
    if world > 1 and not dist.is_initialized():
        try:
            dist.init_process_group(backend=backend, rank=rank, world_size=world)
        except (RuntimeError, ValueError) as e:
            raise ExoappError(
                f"cannot join the {backend} process group (rank {rank} of {world}): {e}",
                hint="check MASTER_ADDR/MASTER_PORT and that every rank started",
            ) from None
    return DistInfo(rank, world, local, device, rank == 0)


def wrap_model(model: nn.Module, info: DistInfo) -> nn.Module:
    """The model on ``info.device``, in DistributedDataParallel when ``world_size > 1``."""
    model = model.to(info.device)
    if info.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel

        ids = [info.local_rank] if info.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids)
    return model


def unwrap_model(model: nn.Module) -> nn.Module:
    """The plain module inside a DDP wrapper (for ``state_dict`` without the ``module.`` prefix)."""
    inner = getattr(model, "module", None)
    return inner if isinstance(inner, nn.Module) else model


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op in a single process)."""
    if info.world_size > 1 and dist.is_initialized():
        dist.barrier()


def shutdown(info: DistInfo) -> None:
    """Leave the process group (no-op in a single process)."""
    if info.world_size > 1 and dist.is_initialized():
        dist.destroy_process_group()
