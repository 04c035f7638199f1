"""The training loop shared by both stages: optimizer, schedule, DDP, checkpoints, logs, validation.

- AdamW (betas and weight decay from the config; no decay on biases, norms and embeddings), linear
  warmup then cosine to ``min_lr_ratio * lr``. The cosine runs over *progress*
  ``max(step / steps, elapsed / (minutes * 60))``, so a wall-clock budget (``minutes``) gets a full
  schedule as well as a step budget does; training stops when progress reaches 1.
- Gradient clipping, bf16 autocast on CUDA (fp16 with a gradient scaler where bf16 is missing),
  fp32 on CPU. ``torch.compile`` and channels-last convolutions on request.
- Multi-process via ``torchrun`` (DistributedDataParallel; gloo on CPU, nccl on CUDA): each rank
  reads its share of the data (DistributedSampler), rank 0 writes logs and checkpoints, and the
  time-budget stop is agreed on by all ranks.
- Run folder: ``last.pt`` (+ ``.sha256``, full training state, for ``resume``), ``model.pt``
  (+ ``.sha256``, weights and config, for the Predictor), ``best.pt`` (the weights of the lowest
  validation AbsRel so far, labeled stage), ``log.csv``, ``curves.png``.
- Validation every ``val_every`` steps: the stage's loss on ``val_batches`` batches of held-out
  pairs spread evenly over the whole held-out set (the same pairs every time) and, when labeled,
  view 1's depth AbsRel (median-scaled per frame) next to the constant-depth AbsRel of the same
  frames.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import (DataLoader, Dataset, DistributedSampler, RandomSampler, Sampler, Subset,
                              WeightedRandomSampler)
from tqdm import tqdm

from ..model.checkpoint import load_checkpoint
from ..model.config import ModelConfig
from ..model.event3r import Event3R
from .augment import hflip, swap_views
from .checkpoint import save_checkpoint
from .config import Loop, TrainConfig
from .logbook import CsvLog, plot_curves
from .mbm import MaskedBinModeling
from ..metrics import constant_depth_metrics, depth_metrics
from .losses import conf_regr3d_loss
from .objectives import FinetuneObjective, PretrainObjective

LAST, FINAL, BEST, LOG, CURVES = "last.pt", "model.pt", "best.pt", "log.csv", "curves.png"


@dataclass(frozen=True)
class Dist:
    """This process's place in a ``torchrun`` job (rank 0 of 1 without one)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> Dist:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        return cls(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))


def setup_distributed(device: str = "auto") -> tuple[Dist, torch.device]:
    """Join the ``torchrun`` process group when there is one; pick this rank's device."""
    d = Dist.from_env()
    use_cuda = torch.cuda.is_available() if device == "auto" else device.startswith("cuda")
    dev = torch.device(f"cuda:{d.local_rank}" if use_cuda else "cpu") if device in ("auto", "cuda") else torch.device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if d.world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return d, dev


def param_groups(params: list[tuple[str, nn.Parameter]], weight_decay: float) -> list[dict[str, Any]]:
    """Weight decay on matrices and kernels only (timm's rule: none on 1-D tensors and embeddings)."""
    decay, no_decay = [], []
    for name, p in params:
        (no_decay if p.dim() <= 1 or name.endswith(("time_embed", "mask_token")) else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def fused_adamw() -> dict[str, bool]:
    """``fused=True`` where this torch has the fused AdamW kernel for CPU and CUDA (2.4 and later)."""
    version = tuple(int(x) for x in torch.__version__.split("+")[0].split(".")[:2])
    return {"fused": True} if version >= (2, 4) else {}


def lr_at(step: int, progress: float, cfg: TrainConfig) -> float:
    """Warmup (by steps) then cosine over ``progress`` in [0, 1]."""
    o = cfg.optim
    if step < o.warmup_steps:
        return o.lr * (step + 1) / o.warmup_steps
    cos = 0.5 * (1 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
    return o.lr * (o.min_lr_ratio + (1 - o.min_lr_ratio) * cos)


def epoch_sampler(dataset: Dataset, loop: Loop, epoch: int, dist_info: Dist) -> Sampler:
    """The order of one epoch: this rank's share (DDP), draws weighted by parallax
    (``loop.parallax_cap``), or a plain shuffle; seeded by ``loop.seed`` and ``epoch``."""
    if loop.parallax_cap > 0:
        if dist_info.world > 1:
            raise ValueError("loop.parallax_cap: weighted draws are single-process only (no DistributedSampler)")
        if not hasattr(dataset, "parallax"):
            raise ValueError("loop.parallax_cap needs a training set that knows its pairs' parallax")
        weights = torch.from_numpy(np.clip(dataset.parallax(), 0.02, loop.parallax_cap))
        return WeightedRandomSampler(weights, len(dataset), generator=torch.Generator().manual_seed(loop.seed + epoch))
    if dist_info.world > 1:
        sampler = DistributedSampler(dataset, dist_info.world, dist_info.rank, seed=loop.seed)
        sampler.set_epoch(epoch)
        return sampler
    return RandomSampler(dataset, generator=torch.Generator().manual_seed(loop.seed + epoch))


class Trainer:
    """Trains one stage of an :class:`Event3R` on a torch Dataset of sample dicts."""

    def __init__(
        self, model: Event3R, cfg: TrainConfig, train_set: Dataset, val_set: Dataset | None, out_dir: str | Path,
        device: torch.device | None = None, dist_info: Dist = Dist(), compile: bool = False,
        channels_last: bool = False, progress: bool = True,
    ):
        self.cfg, self.dist, self.out = cfg, dist_info, Path(out_dir)
        self.device = device or torch.device("cpu")
        if self.device.type == "cpu":
            torch.set_flush_denormal(True)  # denormal floats made some CPU steps 10x slower
        self.model = model.to(self.device)
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.train_set, self.val_set, self.show_progress = train_set, val_set, progress
        mbm = MaskedBinModeling(model.temporal, cfg.mbm).to(self.device) if (
            model.temporal is not None and (cfg.stage == "pretrain" or cfg.pairing.mbm)) else None
        self.mbm = mbm
        if cfg.stage == "pretrain":
            if mbm is None:
                raise ValueError("MBM pretraining needs a model with a temporal encoder")
            self.objective: nn.Module = PretrainObjective(model, mbm, cfg.loss, cfg.augment)
        else:
            self.objective = FinetuneObjective(model, mbm, cfg.loss, cfg.augment)
        named = [(n, p) for n, p in self.objective.named_parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(param_groups(named, cfg.optim.weight_decay), lr=cfg.optim.lr,
                                           betas=tuple(cfg.optim.betas), **fused_adamw())
        amp_dtype = torch.bfloat16 if self.device.type == "cuda" and torch.cuda.is_bf16_supported() else torch.float16
        self.amp = (self.device.type == "cuda", amp_dtype)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.device.type == "cuda" and amp_dtype == torch.float16)
        self.runner: nn.Module = self.objective
        if dist_info.world > 1:
            self.runner = nn.parallel.DistributedDataParallel(
                self.objective, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=True)
        if compile:
            self.runner = torch.compile(self.runner)
        self.step, self.elapsed, self.epoch = 0, 0.0, 0
        self.metrics: dict[str, float] = {}
        self.best_absrel = math.inf
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.loop.seed * 1000 + dist_info.rank)

    # -- state ---------------------------------------------------------------------------------

    def state(self, full: bool) -> dict[str, Any]:
        """Checkpoint dict: weights and config; with ``full`` also the optimizer and progress."""
        state: dict[str, Any] = {
            "model_config": self.model.config.to_dict(), "model": self.model.state_dict(),
            "step": self.step, "metrics": dict(self.metrics), "stage": self.cfg.stage,
        }
        if full:
            state["train"] = {
                "config": self.cfg.to_dict(), "optimizer": self.optimizer.state_dict(),
                "mbm": None if self.mbm is None else self.mbm.state_dict(),
                "elapsed_s": self.elapsed, "epoch": self.epoch, "best_absrel": self.best_absrel,
                "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {},
            }
        return state

    def resume(self, path: str | Path) -> None:
        """Continue from a ``last.pt`` written by this trainer (same model config)."""
        data = load_checkpoint(path)
        if ModelConfig.from_dict(data["model_config"]) != self.model.config:
            raise ValueError(f"{path}: checkpoint of a different model config")
        if "train" not in data:
            raise ValueError(f"{path}: holds weights only, no training state to resume")
        self.model.load_state_dict(data["model"])
        tr = data["train"]
        self.optimizer.load_state_dict(tr["optimizer"])
        if self.mbm is not None and tr.get("mbm"):
            self.mbm.load_state_dict(tr["mbm"])
        if tr.get("scaler"):
            self.scaler.load_state_dict(tr["scaler"])
        self.step, self.elapsed, self.epoch = int(data["step"]), float(tr["elapsed_s"]), int(tr["epoch"])
        self.metrics = dict(data.get("metrics", {}))
        self.best_absrel = float(tr.get("best_absrel", math.inf))

    def save(self, name: str, full: bool) -> None:
        if self.dist.main:
            save_checkpoint(self.out / name, self.state(full))

    def keep_best(self) -> None:
        """Save ``best.pt`` when the validation AbsRel is the lowest so far (early stopping's pick)."""
        absrel = self.metrics.get("val_absrel", math.nan)
        if absrel < self.best_absrel:
            self.best_absrel = absrel
            self.save(BEST, full=False)

    # -- data ----------------------------------------------------------------------------------

    def batches(self) -> Iterator[dict[str, torch.Tensor]]:
        """Endless shuffled training batches on the device (a new order each epoch)."""
        loop = self.cfg.loop
        while True:
            sampler = epoch_sampler(self.train_set, loop, self.epoch, self.dist)
            if hasattr(self.train_set, "set_epoch"):  # per-epoch augmentation seeds (sim.dataset)
                self.train_set.set_epoch(self.epoch)
            loader = DataLoader(self.train_set, batch_size=loop.batch_size, sampler=sampler, drop_last=True,
                                num_workers=loop.workers, pin_memory=self.device.type == "cuda",
                                persistent_workers=False)
            got = False
            for batch in loader:
                got = True
                yield self.prepare(batch)
            if not got:
                raise ValueError(f"dataset of {len(self.train_set)} samples gives no batch of {loop.batch_size}")
            self.epoch += 1

    def prepare(self, batch: dict[str, torch.Tensor], train: bool = True) -> dict[str, torch.Tensor]:
        """Move to the device; in training flip and swap views at random (ground truth follows)."""
        b = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
        if not train:
            return b
        B, p, g = b["vox1"].shape[0], self.cfg.pairing, self.generator
        b = hflip(b, torch.rand(B, device=self.device, generator=g) < p.hflip_prob)
        if "pts1" in b and "vox2" in b:
            b = swap_views(b, torch.rand(B, device=self.device, generator=g) < p.swap_prob)
        return b

    # -- loop ----------------------------------------------------------------------------------

    def progress(self) -> float:
        loop = self.cfg.loop
        parts = [0.0]
        if loop.steps:
            parts.append(self.step / loop.steps)
        if loop.minutes:
            parts.append(self.elapsed / (loop.minutes * 60))
        return max(parts)

    def agreed_progress(self) -> float:
        """Rank 0's progress, so that every rank uses the same learning rate and stops together."""
        p = torch.tensor([self.progress()], dtype=torch.float64, device=self.device)
        if self.dist.world > 1:
            dist.broadcast(p, 0)
        return float(p.item())

    def train_step(self, batch: dict[str, torch.Tensor], progress: float) -> dict[str, float]:
        """One optimizer step at schedule ``progress``; returns the logged scalars."""
        lr = lr_at(self.step, progress, self.cfg)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.objective.train()
        with torch.autocast(self.device.type, dtype=self.amp[1], enabled=self.amp[0]):
            loss, logs = self.runner(batch)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {loss.item()} at step {self.step}")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.optimizer)
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.optim.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        out = {"loss": loss.item(), "lr": lr, "grad_norm": float(grad_norm)}
        out.update({k: float(v) for k, v in logs.items()})
        return out

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean loss terms over ``val_batches`` held-out batches, and depth AbsRel when labeled."""
        if self.val_set is None or len(self.val_set) == 0:
            return {}
        self.objective.eval()
        bs = self.cfg.loop.batch_size
        picks = np.unique(np.linspace(0, len(self.val_set) - 1, self.cfg.loop.val_batches * bs).astype(np.int64))
        loader = DataLoader(Subset(self.val_set, picks.tolist()), batch_size=bs, shuffle=False, num_workers=0)
        sums: dict[str, float] = {}
        rel, const, n = [], [], 0
        rng = torch.random.get_rng_state()
        torch.manual_seed(12345)  # the same masks and augmentations at every validation
        for raw in loader:
            batch = self.prepare(raw, train=False)
            with torch.autocast(self.device.type, dtype=self.amp[1], enabled=self.amp[0]):
                if self.cfg.stage == "pretrain":
                    loss, logs = self.objective(batch)
                else:
                    out1, out2 = self.model(batch["vox1"], batch["vox2"])
                    loss, logs = conf_regr3d_loss(out1, out2, batch, self.cfg.loss.conf_alpha)
            for k, v in {"loss": loss, **logs}.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            if self.cfg.stage != "pretrain":
                pred = out1["pts3d"][..., 2].float().cpu().numpy()
                gt, valid = batch["depth1"].float().cpu().numpy(), batch["valid1"].cpu().numpy()
                rel += [depth_metrics(p, g, v)["abs_rel"] for p, g, v in zip(pred, gt, valid)]
                const += [constant_depth_metrics(g, v)["abs_rel"] for g, v in zip(gt, valid)]
            n += 1
        torch.random.set_rng_state(rng)
        out = {f"val_{k}": v / max(n, 1) for k, v in sums.items()}
        if rel:
            out["val_absrel"] = float(np.nanmean(rel))
            out["val_absrel_const"] = float(np.nanmean(const))
        return out

    def close(self) -> None:
        """Drop the DDP wrapper (and its hold on the process group) once training is over."""
        self.runner = self.objective

    def fit(self) -> dict[str, float]:
        """Train until the step or time budget is spent; returns the last validation metrics."""
        loop = self.cfg.loop
        if not loop.steps and not loop.minutes:
            raise ValueError("set a step budget (steps) or a time budget (minutes)")
        log = CsvLog(self.out / LOG, after_step=self.step) if self.dist.main else None
        bar = tqdm(total=loop.steps or None, initial=self.step, disable=not (self.dist.main and self.show_progress),
                   desc=f"{self.cfg.stage}", unit="step", dynamic_ncols=True)
        data = self.batches()
        start, before = time.monotonic(), self.elapsed
        try:
            while (progress := self.agreed_progress()) < 1.0:
                row = self.train_step(next(data), progress)
                self.step += 1
                self.elapsed = before + time.monotonic() - start
                row.update(step=self.step, epoch=self.epoch, elapsed_s=self.elapsed)
                bar.update(1)
                bar.set_postfix(loss=f"{row['loss']:.4f}", lr=f"{row['lr']:.2e}")
                validate = self.step % loop.val_every == 0
                if validate:
                    self.metrics = self.validate() if self.dist.main else {}
                    self.keep_best()
                    row.update(self.metrics)
                if log is not None and (self.step % loop.log_every == 0 or validate):
                    log.write(row)
                if self.step % loop.ckpt_every == 0:
                    self.save(LAST, full=True)
        finally:
            bar.close()
            if self.step:
                self.save(LAST, full=True)
        if self.step % loop.val_every:
            self.metrics = self.validate() if self.dist.main else {}
            self.keep_best()
            if log is not None:
                log.write({"step": self.step, "epoch": self.epoch, "elapsed_s": self.elapsed, **self.metrics})
        self.save(FINAL, full=False)
        if log is not None:
            plot_curves(self.out / LOG, self.out / CURVES, title=f"{self.model.config.name} {self.cfg.stage}")
        return self.metrics


def init_from(model: Event3R, path: str | Path, strict: bool = True) -> list[str]:
    """Load the weights of a checkpoint (pretraining result, import-dust3r output) into ``model``.

    Returns the names of ``model``'s tensors the checkpoint did not have (empty when strict).
    """
    data = load_checkpoint(path)
    if ModelConfig.from_dict(data["model_config"]) != model.config:
        raise ValueError(f"{path}: weights of model config {data['model_config'].get('name')!r}, "
                         f"not {model.config.name!r}")
    missing, unexpected = model.load_state_dict(data["model"], strict=strict)
    return list(missing) + list(unexpected)


@contextlib.contextmanager
def distributed_session(device: str = "auto") -> Iterator[tuple[Dist, torch.device]]:
    """``setup_distributed`` and, on exit, leave the process group.

    On a normal exit every rank first waits at a barrier, and the objects still holding the group
    (a DDP wrapper's reducer) are collected before it is destroyed: gloo's worker threads torn down
    during interpreter finalization abort the process (SIGABRT) instead of exiting.
    """
    info, dev = setup_distributed(device)
    try:
        yield info, dev
        if dist.is_initialized():
            dist.barrier()
    finally:
        gc.collect()
        if dist.is_initialized():
            dist.destroy_process_group()
