"""Run by test_training under ``torchrun --nproc_per_node=2``: two DDP training steps on CPU (gloo)."""

from __future__ import annotations

import dataclasses
import sys

import torch
import torch.distributed as dist

from event3r_stream.model import ModelConfig, build_model
from event3r_stream.training.config import load_train_config
from event3r_stream.training.trainer import Trainer, distributed_session
from synthetic_pairs import PlanePairs


def main(out: str) -> None:
    cfg = load_train_config("finetune-mbm")  # MBM terms too: every parameter group under DDP
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, steps=2, minutes=0, batch_size=2,
                                                            val_every=2, val_batches=1, log_every=1))
    with distributed_session("cpu") as (info, device):
        torch.manual_seed(0)  # the same initial weights on every rank
        model = build_model(ModelConfig(width=64, height=48))
        trainer = Trainer(model, cfg, PlanePairs(8, width=64, height=48), PlanePairs(2, seed0=40, width=64, height=48),
                          out, device=device, dist_info=info, progress=False)
        trainer.fit()
        trainer.close()
        flat = torch.cat([p.detach().flatten() for p in model.parameters()])
        gathered = [torch.zeros_like(flat) for _ in range(info.world)]
        dist.all_gather(gathered, flat)
        if info.main and info.world == 2 and torch.equal(gathered[0], gathered[1]):
            print("identical weights on both ranks")


if __name__ == "__main__":
    main(sys.argv[1])
