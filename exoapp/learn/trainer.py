"""One training loop for every exoapp model: AdamW, minibatches, optional DDP, a progress bar.

``fit`` minimises ``loss_fn(model, batch)`` (a scalar tensor) over ``train`` for ``epochs`` epochs.
Under torchrun (``info.world_size > 1``) the model is wrapped in DistributedDataParallel and each
rank sees its own shard of every epoch through DistributedSampler (``set_epoch`` reshuffles it), so
the gradient step is the same as one process with ``batch_size × world_size``; the epoch's losses
are averaged over all ranks. ``loss_fn`` must call the model's ``forward`` (``model(...)``) on the
object it is given, so that DDP's gradient all-reduce is armed.

Deterministic for a given seed in one process: the seed fixes torch's global generator (parameter
initialisation is the caller's, before ``fit``), the shuffling generator and the noise any
``loss_fn`` draws from torch's global generator.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import Any

import torch
import torch.distributed as dist
import typer
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler

from exoapp.errors import ExoappError
from exoapp.learn.distributed import DistInfo, wrap_model

LossFn = Callable[[nn.Module, Any], torch.Tensor]


def _to(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, torch.Tensor):
        return batch.to(device)
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to(b, device) for b in batch)
    if isinstance(batch, dict):
        return {k: _to(v, device) for k, v in batch.items()}
    return batch


def _mean_over_ranks(total: float, count: int, info: DistInfo) -> float:
    """Sum-weighted mean of a per-batch loss over every rank (NaN when nothing was seen)."""
    if info.world_size > 1 and dist.is_initialized():
        t = torch.tensor([total, float(count)], dtype=torch.float64, device=info.device)
        dist.all_reduce(t)
        total, count = float(t[0]), int(t[1])
    return total / count if count else math.nan


def evaluate_loss(
    model: nn.Module, loss_fn: LossFn, data: Dataset, *, batch_size: int, info: DistInfo
) -> float:
    """Mean of ``loss_fn`` over ``data`` (no gradients; sharded over ranks when distributed)."""
    sampler: DistributedSampler | None = (
        DistributedSampler(data, num_replicas=info.world_size, rank=info.rank, shuffle=False)
        if info.world_size > 1
        else None
    )
    loader = DataLoader(data, batch_size=batch_size, shuffle=False, sampler=sampler)
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            loss = loss_fn(model, _to(batch, info.device))
            n = _batch_len(batch)
            total += float(loss) * n
            count += n
    model.train(was_training)
    return _mean_over_ranks(total, count, info)


def _batch_len(batch: Any) -> int:
    if isinstance(batch, torch.Tensor):
        return int(batch.shape[0])
    if isinstance(batch, (list, tuple)) and batch:
        return _batch_len(batch[0])
    if isinstance(batch, dict) and batch:
        return _batch_len(next(iter(batch.values())))
    return 1


def fit(
    model: nn.Module,
    loss_fn: LossFn,
    train: Dataset,
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    seed: int,
    info: DistInfo,
    val: Dataset | None = None,
    label: str = "training",
    weight_decay: float = 0.0,
    grad_clip: float | None = 1.0,
    schedule: str = "constant",
) -> list[dict]:
    """Train ``model`` in place; return one ``{"epoch", "train_loss", "val_loss"}`` dict per epoch.

    ``val_loss`` is None without ``val``. ``schedule``: ``"constant"`` learning rate, or ``"cosine"``
    (decays per step from ``lr`` to 0 over the run). Raises ExoappError for an empty training set or
    a loss that turns NaN/inf (lower ``lr`` or check the data).
    """
    n = len(train)  # type: ignore[arg-type]
    if n == 0:
        raise ExoappError(f"{label}: the training set is empty", hint="check --data and the split")
    if epochs < 1 or batch_size < 1 or not lr > 0:
        raise ExoappError(f"{label}: epochs and batch_size must be >= 1 and lr > 0")
    torch.manual_seed(seed)
    net = model if isinstance(model, nn.parallel.DistributedDataParallel) else wrap_model(model, info)
    gen = torch.Generator().manual_seed(seed)
    sampler: DistributedSampler | RandomSampler
    if info.world_size > 1:
        sampler = DistributedSampler(
            train, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=seed
        )
    else:
        sampler = RandomSampler(train, generator=gen)  # type: ignore[arg-type]  # map-style: Sized
    loader = DataLoader(train, batch_size=batch_size, sampler=sampler, drop_last=False)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    history: list[dict] = []
    steps = epochs * len(loader)
    if schedule not in ("constant", "cosine"):
        raise ExoappError(f"{label}: unknown schedule {schedule!r}", hint="'constant' or 'cosine'")
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps) if schedule == "cosine" else None
    bar_ctx = typer.progressbar(length=steps, label=label, file=sys.stderr) if info.is_main else None
    bar = bar_ctx.__enter__() if bar_ctx is not None else None
    try:
        for epoch in range(epochs):
            if isinstance(sampler, DistributedSampler):
                sampler.set_epoch(epoch)
            net.train()
            total, count = 0.0, 0
            for raw in loader:
                batch = _to(raw, info.device)
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(net, batch)
                if not torch.isfinite(loss):
                    raise ExoappError(
                        f"{label}: the loss became {float(loss)} in epoch {epoch + 1}",
                        hint="lower --lr or check the data for outliers",
                    )
                loss.backward()
                if grad_clip is not None:
                    nn.utils.clip_grad_norm_(net.parameters(), grad_clip)
                opt.step()
                if sched is not None:
                    sched.step()
                k = _batch_len(batch)
                total += float(loss.detach()) * k
                count += k
                if bar is not None:
                    bar.update(1)
            train_loss = _mean_over_ranks(total, count, info)
            val_loss = (
                evaluate_loss(net, loss_fn, val, batch_size=batch_size, info=info)
                if val is not None
                else None
            )
            history.append({"epoch": epoch + 1, "train_loss": train_loss, "val_loss": val_loss})
    finally:
        if bar_ctx is not None:
            bar_ctx.__exit__(None, None, None)
    return history
