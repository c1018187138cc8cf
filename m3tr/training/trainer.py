"""The training loop: AdamW with a lower backbone rate, warm-up + cosine schedule, clipping,
mixed precision on CUDA, DDP, atomic checkpoints that resume exactly, per-epoch validation.

Follows MapTRv2's recipe (AdamW, lr 6e-4, weight decay 0.01, backbone lr x0.1, cosine
annealing after a linear warm-up, gradient-norm clipping at 35, fp16 on GPU).

Resume: ``<out_dir>/checkpoint.pt`` (the training's resume folder,
``checkpoints/<model>/<fingerprint>/`` under :mod:`m3tr.training.pipeline`) is rewritten
(atomically) at the end of every epoch and, with ``checkpoint_every_steps``, every N
optimizer steps. It holds the epoch in
progress, the number of items every process has consumed in it, the optimizer steps
done and every process's RNG states; :meth:`Trainer.fit` continues from it when its
fingerprint (configuration + data) matches, and the sampler starts mid-epoch at the
same item. On the CPU with ``deterministic`` a resumed training ends with the same
weights as an uninterrupted one.

DDP equivalence: with W processes of batch b each optimizer step averages the
gradients of the W per-process losses; a single process with ``grad_accum_steps = W``
and the same b computes the same update on the same items (the sampler interleaves the
shards), which the tests check. ``train.effective_batch_size`` fixes the samples per
optimizer step whatever the number of processes (the accumulation is derived).

An epoch passes over the regime's pairs or over its distinct training samples
(``train.epoch_over``, :class:`~m3tr.training.config.TrainConfig`); a training takes
``epochs x ceil(m / accumulation)`` optimizer steps, with ``m = ceil(ceil(epoch items / W) / b)``
micro-batches per process and epoch (at most ``max_steps_per_epoch x accumulation``).
"""

from __future__ import annotations

import contextlib
import logging
import math
import random
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from m3tr.config import to_dict
from m3tr.formatting import is_ap_key, percent, percent_metrics
from m3tr.tracking import Run
from m3tr.training.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from m3tr.training.config import TrainConfig
from m3tr.training.data import collate, to_device
from m3tr.training.ddp import DistContext, all_gather_objects, all_reduce_mean, barrier, broadcast_object
from m3tr.training.optim import FusedAdamW
from m3tr.training.samplers import EpochSampler

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
BEST = "best.pt"

Validator = Callable[[nn.Module, int], dict[str, float]]


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def param_groups(model: nn.Module, cfg: TrainConfig) -> list[dict[str, Any]]:
    """AdamW groups: backbone parameters (name prefix in ``cfg.backbone_prefixes``) at lr x mult."""
    backbone, rest = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        (backbone if name.startswith(tuple(cfg.backbone_prefixes)) else rest).append(p)
    groups = [{"params": rest, "lr": cfg.lr, "name": "default"}]
    if backbone:
        groups.append({"params": backbone, "lr": cfg.lr * cfg.backbone_lr_mult, "name": "backbone"})
    return groups


def build_optimizer(model: nn.Module, cfg: TrainConfig, device: torch.device,
                    torch_optim: bool = False) -> torch.optim.Optimizer:
    """AdamW over :func:`param_groups` with ``cfg.lr`` and ``cfg.weight_decay``.

    On the CPU and CUDA it is torch's fused kernel (one pass over each parameter instead of
    a dozen elementwise ops; the plain AdamW's update to float rounding), called by
    :class:`~m3tr.training.optim.FusedAdamW`: the parameters, moments and steps of
    ``torch.optim.AdamW(fused=True)`` bitwise, its state-dict format (checkpoints load in
    either), ``LambdaLR`` and ``GradScaler`` as with torch's, and no import of
    ``torch._dynamo`` in the process. ``torch_optim`` builds that ``torch.optim.AdamW(fused=True)``
    instead (the reference of tests and benchmarks); on other devices it is the plain
    ``torch.optim.AdamW``.
    """
    fused = torch.device(device).type in ("cpu", "cuda")
    groups = param_groups(model, cfg)
    if fused and not torch_optim:
        return FusedAdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused)


def lr_factor(step: int, total_steps: int, cfg: TrainConfig) -> float:
    """Learning-rate factor at optimizer step ``step``: linear warm-up, then cosine to ``min_lr_ratio``."""
    if cfg.warmup_steps and step < cfg.warmup_steps:
        return cfg.warmup_start_factor + (1.0 - cfg.warmup_start_factor) * step / cfg.warmup_steps
    span = max(1, total_steps - cfg.warmup_steps)
    t = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def epoch_items(train_set: torch.utils.data.Dataset, cfg: TrainConfig) -> int:
    """Items of one epoch: the pairs (``epoch_over: pairs``) or the distinct training samples
    (``epoch_over: samples``, read from ``train_set.num_samples``)."""
    if cfg.epoch_over == "pairs":
        return len(train_set)
    num_samples = getattr(train_set, "num_samples", None)
    if num_samples is None:
        raise ValueError("train.epoch_over 'samples' needs a training set with a num_samples attribute (MapDataset)")
    return int(num_samples)


def use_deterministic_algorithms() -> None:
    """``torch.use_deterministic_algorithms(True, warn_only=True)`` without its import of
    ``torch._inductor``.

    The public call imports ``torch._inductor.config`` to set inductor's own flag, seconds
    of start-up in every training process (``docs/performance.md``). Nothing in m3tr
    compiles with inductor, so the process-wide
    switch it sets next, ``torch._C._set_deterministic_algorithms``, is all that matters;
    when inductor is loaded already (or that function is missing) the public call is used.
    """
    setter = getattr(torch._C, "_set_deterministic_algorithms", None)
    if setter is None or "torch._inductor" in sys.modules:
        torch.use_deterministic_algorithms(True, warn_only=True)
    else:
        setter(True, warn_only=True)


@dataclass
class TrainResult:
    """What a finished :meth:`Trainer.fit` reports.

    Attributes:
        history: one dict per epoch (``epoch``, ``train/epoch_loss``, ``lr``, validation metrics).
        step_losses: the total loss of every optimizer step run by this call (mean over
            processes and accumulated micro-batches).
        best_epoch, best_value: epoch of ``best.pt`` and its metric (None without validation);
            of epochs with the same best value, the latest.
        global_step: optimizer steps done in total. resumed_from_step: None for a fresh start.
    """

    history: list[dict[str, Any]] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    best_epoch: int | None = None
    best_value: float | None = None
    global_step: int = 0
    resumed_from_step: int | None = None


class Trainer:
    """Trains ``model`` with ``criterion`` on ``train_set`` under ``cfg``.

    Args:
        model: the detector (``model(batch) -> outputs``).
        criterion: ``criterion(outputs, batch) -> dict`` of named losses, with ``weight_dict``.
        train_set: a :class:`~m3tr.training.data.MapDataset` over the regime's pairs.
        cfg: the ``train:`` section.
        out_dir: where ``checkpoint.pt`` and ``best.pt`` go (written by rank 0 only).
        ctx: the process's DDP context (one process on ``cfg.device`` by default).
        validate: ``(model, epoch) -> {"val/mAP_C": ..., ...}``, called on rank 0.
        run: MLflow run (disabled by default; pass a disabled one on ranks > 0).
        fingerprint: identity of configuration + data; a checkpoint with another is not resumed.
        config: plain dict stored in the checkpoints (to rebuild the model for prediction).
        on_step: called with the optimizer step count after every step (fault injection,
            progress hooks).
    """

    def __init__(
        self,
        model: nn.Module,
        criterion: nn.Module,
        train_set: torch.utils.data.Dataset,
        cfg: TrainConfig,
        out_dir: str | Path,
        ctx: DistContext | None = None,
        validate: Validator | None = None,
        run: Run | None = None,
        fingerprint: str = "",
        config: dict[str, Any] | None = None,
        on_step: Callable[[int], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.ctx = ctx or DistContext()
        self.device = self.ctx.device
        self.model = model.to(self.device)
        self.criterion = criterion.to(self.device)
        self.train_set = train_set
        self.out_dir = Path(out_dir)
        self.validate = validate
        self.run = run if run is not None else Run.disabled()
        self.fingerprint = fingerprint
        self.config = config or {}
        self.on_step = on_step
        self.use_amp = bool(cfg.amp and self.device.type == "cuda")
        if cfg.deterministic and self.device.type == "cpu":
            use_deterministic_algorithms()
            # Deterministic mode also fills every new tensor with NaN, a debugging aid for
            # kernels that read memory they did not write; no result depends on it, and on
            # the CPU it slows every step (docs/performance.md).
            torch.utils.deterministic.fill_uninitialized_memory = False

        self.accum = cfg.accumulation(self.ctx.world_size)
        self.epoch_items = epoch_items(train_set, cfg)
        self.sampler = EpochSampler(len(train_set), shuffle=True, seed=cfg.seed, rank=self.ctx.rank,
                                    world_size=self.ctx.world_size, pad=True, epoch_length=self.epoch_items)
        self.micro_per_epoch = math.ceil(self.sampler.shard_len() / cfg.batch_size)
        if cfg.max_steps_per_epoch is not None:
            self.micro_per_epoch = min(self.micro_per_epoch, cfg.max_steps_per_epoch * self.accum)
        self.steps_per_epoch = math.ceil(self.micro_per_epoch / self.accum)
        self.total_steps = self.steps_per_epoch * cfg.epochs

        self.ddp_model: nn.Module = self.model
        if self.ctx.distributed:
            device_ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp_model = nn.parallel.DistributedDataParallel(self.model, device_ids=device_ids,
                                                                 find_unused_parameters=True)
        self.optimizer = build_optimizer(self.model, cfg, self.device)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: lr_factor(step, self.total_steps, cfg)
        )
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp)
        self.epoch = 0
        self.position = 0
        self.global_step = 0
        self.history: list[dict[str, Any]] = []
        self.best: dict[str, Any] = {"epoch": None, "value": None}
        # per-step metrics wait here for the next checkpoint (one MLflow request, not one per step)
        self._step_metrics: list[tuple[dict[str, float], int]] = []

    # ------------------------------------------------------------------ checkpoints
    def _state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "position": self.position,
            "global_step": self.global_step,
            "world_size": self.ctx.world_size,
            "history": self.history,
            "best": self.best,
            "fingerprint": self.fingerprint,
            "config": self.config,
            "train_config": to_dict(self.cfg),
            "run_id": self.run.run_id,
        }

    def _flush_step_metrics(self) -> None:
        self.run.log_metrics_steps(self._step_metrics)
        self._step_metrics = []

    def save(self) -> None:
        """Write the resume checkpoint (every rank takes part: the RNG states are gathered)
        after sending the buffered per-step metrics to MLflow."""
        self._flush_step_metrics()
        rngs = all_gather_objects(rng_state(), self.ctx)
        if self.ctx.is_main:
            save_checkpoint(self.out_dir / CHECKPOINT, {**self._state(), "rng": rngs})
            log.info("checkpoint at step %d (epoch %d, item %d): %s", self.global_step, self.epoch + 1, self.position,
                     self.out_dir / CHECKPOINT)
        barrier(self.ctx)

    def _save_best(self) -> None:
        if self.ctx.is_main:
            save_checkpoint(self.out_dir / BEST, {
                "model": self.model.state_dict(), "epoch": self.epoch, "best": self.best,
                "history": self.history, "config": self.config, "fingerprint": self.fingerprint,
                "run_id": self.run.run_id,
            })

    def try_resume(self) -> bool:
        """Continue from ``checkpoint.pt`` if it exists with the same fingerprint."""
        path = self.out_dir / CHECKPOINT
        found = broadcast_object(path.is_file(), self.ctx)
        if not found:
            return False
        state = load_checkpoint(path, map_location=self.device)
        if state.get("fingerprint") != self.fingerprint:
            log.warning("%s was written for another configuration or data; starting afresh", path)
            return False
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        self.epoch, self.position, self.global_step = state["epoch"], state["position"], state["global_step"]
        self.history, self.best = list(state["history"]), dict(state["best"])
        rngs = state["rng"]
        if len(rngs) == self.ctx.world_size:
            set_rng_state(rngs[self.ctx.rank])
        else:
            log.warning("checkpoint from %d processes resumed on %d: RNG streams reseeded", len(rngs), self.ctx.world_size)
            seed_everything(self.cfg.seed + 1000 * self.ctx.rank + self.global_step)
            self.position = 0  # item positions are per process; restart the epoch
        log.info("resumed %s at epoch %d, item %d, step %d", path, self.epoch + 1, self.position, self.global_step)
        return True

    # ------------------------------------------------------------------ training
    def _loader(self) -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(
            self.train_set,
            batch_size=self.cfg.batch_size,
            sampler=self.sampler,
            collate_fn=collate,
            num_workers=self.cfg.num_workers,
            # the loader's own generator keeps iterator creation from consuming the global RNG
            generator=torch.Generator().manual_seed(self.cfg.seed),
        )

    def _losses(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        with torch.autocast("cuda", dtype=torch.float16, enabled=self.use_amp):
            outputs = self.ddp_model(batch)
            losses = self.criterion(outputs, batch)
        weights = self.criterion.weight_dict
        total = sum(losses[k].float() * weights[k] for k in losses if k in weights)
        return total, losses

    def _optimizer_step(self) -> float:
        self.scaler.unscale_(self.optimizer)
        grad_norm = float("nan")
        if self.cfg.grad_clip_norm > 0:
            grad_norm = float(nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip_norm))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        self.scheduler.step()
        self.global_step += 1
        return grad_norm

    def fit(self, resume: bool = True) -> TrainResult:
        """Train until ``cfg.epochs`` are done (continuing a matching checkpoint when ``resume``)."""
        result = TrainResult()
        if not (resume and self.try_resume()):
            seed_everything(self.cfg.seed + 1000 * self.ctx.rank)
        else:
            result.resumed_from_step = self.global_step
        self.model.train()
        cfg, bs, accum = self.cfg, self.cfg.batch_size, self.accum
        while self.epoch < cfg.epochs:
            self.sampler.set_epoch(self.epoch, start=self.position)
            micro = self.position // bs
            epoch_losses: list[float] = []
            group: dict[str, float] = {}
            bar = tqdm(total=self.micro_per_epoch, initial=micro, desc=f"epoch {self.epoch + 1}/{cfg.epochs}",
                       disable=not self.ctx.is_main, dynamic_ncols=True, leave=False)
            for batch in self._loader():
                if micro >= self.micro_per_epoch:
                    break
                batch = to_device(batch, self.device)
                group_size = min(accum, self.micro_per_epoch - (micro // accum) * accum)  # short last group
                micro += 1
                step_now = micro % accum == 0 or micro == self.micro_per_epoch
                sync = contextlib.nullcontext()
                if self.ctx.distributed and not step_now:
                    sync = self.ddp_model.no_sync()
                with sync:
                    total, losses = self._losses(batch)
                    self.scaler.scale(total / group_size).backward()
                self.position += len(batch["sample_id"])
                for k, v in losses.items():
                    group[k] = group.get(k, 0.0) + float(v.detach()) / group_size
                group["loss"] = group.get("loss", 0.0) + float(total.detach()) / group_size
                bar.update(1)
                if not step_now:
                    continue
                lr = self.optimizer.param_groups[0]["lr"]
                grad_norm = self._optimizer_step()
                mean = all_reduce_mean(group, self.ctx)
                group = {}
                result.step_losses.append(mean["loss"])
                epoch_losses.append(mean["loss"])
                bar.set_postfix(loss=f"{mean['loss']:.3f}", cls=f"{mean.get('loss_cls', float('nan')):.3f}",
                                pts=f"{mean.get('loss_pts', float('nan')):.3f}")
                if self.global_step % cfg.log_every_steps == 0:  # sent to MLflow at the next save
                    self._step_metrics.append(({**{f"train/{k}": v for k, v in mean.items()}, "train/lr": lr,
                                                "train/grad_norm": grad_norm}, self.global_step))
                if cfg.checkpoint_every_steps and self.global_step % cfg.checkpoint_every_steps == 0 \
                        and micro < self.micro_per_epoch:
                    self.save()
                if self.on_step is not None:
                    self.on_step(self.global_step)
            bar.close()
            self._end_epoch(epoch_losses)
        result.history, result.global_step = list(self.history), self.global_step
        result.best_epoch, result.best_value = self.best["epoch"], self.best["value"]
        return result

    def _end_epoch(self, epoch_losses: list[float]) -> None:
        cfg = self.cfg
        record: dict[str, Any] = {
            "epoch": self.epoch + 1,
            "train/epoch_loss": float(np.mean(epoch_losses)) if epoch_losses else None,
            "lr": self.optimizer.param_groups[0]["lr"],
            "step": self.global_step,
        }
        validate_now = self.validate is not None and cfg.val_every_epochs and (
            (self.epoch + 1) % cfg.val_every_epochs == 0 or self.epoch + 1 == cfg.epochs
        )
        metrics: dict[str, float] = {}
        if validate_now:
            if self.ctx.is_main:
                state = rng_state()  # validation must not shift the training's random streams
                self.model.eval()
                with torch.no_grad():
                    metrics = self.validate(self.model, self.epoch + 1)
                self.model.train()
                set_rng_state(state)
            metrics = broadcast_object(metrics, self.ctx)
            record.update(metrics)
        self.history.append(record)
        self.epoch += 1
        self.position = 0
        key = f"val/{cfg.best_metric}"
        value = metrics.get(key)
        improved = False
        if validate_now and value is not None:
            # a tie goes to the later epoch: when every validation ties (e.g. all 0.0 on a tiny
            # budget), best.pt is the last weights trained, not the first epoch's
            improved = self.best["value"] is None or value >= self.best["value"]
        elif not validate_now and self.validate is None:
            improved = True  # no validation: the latest weights are the best we know
        if improved:
            self.best = {"epoch": self.epoch, "value": value, "metric": key}
        # MLflow's step is the optimizer step for every metric, so validation curves line up
        # with the losses and a reader sees convergence per step; the epoch is a metric.
        # AP and mAP go to MLflow and the log in percent, as the tables show them (run.json keeps fractions)
        self.run.log_metrics(percent_metrics({**{k: v for k, v in record.items() if k not in ("epoch", "step")
                                                 and v is not None}, "train/epoch": float(self.epoch)}),
                             step=self.global_step)
        log.info("epoch %d: %s", self.epoch,
                 {k: (percent(v) if is_ap_key(k) else v) for k, v in record.items() if k != "epoch"})
        self.save()
        if improved:
            self._save_best()
        barrier(self.ctx)
