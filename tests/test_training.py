"""Training: overfitting one pair, MBM learning, the Trainer's files, resume, budgets, torchrun."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from event3r_stream.errors import InputError
from event3r_stream.model import ModelConfig, Predictor, build_model, load_checkpoint
from event3r_stream.model.checkpoint import sidecar
from event3r_stream.training.augment import EventAugment
from event3r_stream.training.config import load_train_config, train_config_from_dict
from event3r_stream.training.logbook import read_log
from event3r_stream.training.losses import conf_regr3d_loss, correspondence_loss, scale_invariant_depth_loss
from event3r_stream.training.mbm import MaskedBinModeling, MBMSettings
from event3r_stream.training.objectives import FinetuneObjective, LossWeights, PretrainObjective
from event3r_stream.training.trainer import Dist, Trainer, epoch_sampler, lr_at
from synthetic_pairs import PlanePairs, plane_pair

W, H = 64, 48
TESTS = Path(__file__).parent


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: on a shared 2-core machine a second OpenMP thread mostly waits."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def tiny(**changes) -> ModelConfig:
    return dataclasses.replace(ModelConfig(width=W, height=H), **changes)


def quick_config(name: str = "finetune", **loop):
    cfg = load_train_config(name)
    loop = {"steps": 4, "minutes": 0, "batch_size": 2, "val_every": 2, "log_every": 1, "ckpt_every": 100,
            "val_batches": 1, **loop}
    return dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, **loop),
                               optim=dataclasses.replace(cfg.optim, warmup_steps=2))


@pytest.mark.slow
def test_tiny_model_overfits_one_pair():
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    sample = plane_pair(3, width=48, height=32)
    batch = {k: v[None] for k, v in sample.items()}
    model = build_model(tiny(width=48, height=32))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    errors = []
    for _ in range(200):
        out1, out2 = model(batch["vox1"], batch["vox2"])
        loss, parts = conf_regr3d_loss(out1, out2, batch)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        errors.append(float(parts["regr"]))
    assert min(errors[-20:]) < errors[0] / 10, (errors[0], errors[-20:])


@pytest.mark.slow
def test_mbm_loss_falls_on_unlabeled_windows():
    torch.manual_seed(0)
    data = PlanePairs(4, labeled=False, width=32, height=32)
    vox = torch.cat([torch.stack([data[i]["vox1"] for i in range(4)]), torch.stack([data[i]["vox2"] for i in range(4)])])
    model = build_model(tiny(width=32, height=32))
    mbm = MaskedBinModeling(model.temporal, MBMSettings(patches=16))
    objective = PretrainObjective(model, mbm, LossWeights(), EventAugment())
    params = [p for p in objective.parameters() if p.requires_grad]
    assert {id(p) for p in params} == {id(p) for p in [*model.temporal.parameters(), *mbm.parameters()]}
    opt = torch.optim.AdamW(params, lr=2e-3)

    def evaluate() -> dict[str, float]:
        state = torch.random.get_rng_state()
        torch.manual_seed(7)
        with torch.no_grad():
            _, terms = objective({"vox1": vox})
        torch.random.set_rng_state(state)
        return {k: float(v) for k, v in terms.items()}

    before = evaluate()
    for _ in range(40):
        loss, _ = objective({"vox1": vox})
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = evaluate()
    assert after["mbm"] < 0.8 * before["mbm"], (before, after)
    assert after["contrastive"] < before["contrastive"], (before, after)


EXTRA_TERMS = {  # config, weight field, log key, the term from the outputs and the batch
    "depth": ("finetune-depth", "depth_weight", "silog",
              lambda o1, o2, b: scale_invariant_depth_loss(o1["pts3d"][..., 2], b["depth1"], b["valid1"])),
    "correspondence": ("finetune-correspondence", "correspondence_weight", "corr",
                       lambda o1, o2, b: correspondence_loss(o2["pts3d"], b["pts2"], b["valid2"], b["K"])),
}


@pytest.mark.parametrize("term", sorted(EXTRA_TERMS))
def test_an_extra_weight_adds_its_term_to_dust3rs_loss(term):
    config, field, key, loss_of = EXTRA_TERMS[term]
    torch.manual_seed(0)
    ds = PlanePairs(2, width=W, height=H)
    batch = {k: torch.stack([ds[i][k] for i in range(2)]) for k in ds[0]}
    model = build_model(tiny()).eval()
    plain = FinetuneObjective(model, None, LossWeights(), EventAugment())
    weights = load_train_config(config).loss
    assert getattr(weights, field) > 0
    with_term = FinetuneObjective(model, None, dataclasses.replace(weights, **{field: 2.5}), EventAugment())
    with torch.no_grad():
        base, _ = plain(batch)
        total, logs = with_term(batch)
        out1, out2 = model(batch["vox1"], batch["vox2"])
    extra = loss_of(out1, out2, batch)
    assert float(extra) > 0
    torch.testing.assert_close(logs[key], extra)
    torch.testing.assert_close(total, base + 2.5 * extra)


def test_mbm_crop_uses_the_matching_window_of_the_clean_features():
    torch.manual_seed(0)
    model = build_model(tiny())
    mbm = MaskedBinModeling(model.temporal, MBMSettings(crop=0.5))
    x = torch.randn(2, 5, H, W)
    clean = model.temporal(x)
    xc, _, cc = mbm.crop(model.temporal, x, x, clean, torch.Generator().manual_seed(3))
    assert xc.shape == (2, 5, 24, 32)
    torch.testing.assert_close(model.temporal(xc), cc, atol=1e-5, rtol=1e-5)


def test_mask_hides_chosen_bins_in_a_fraction_of_patches():
    model = build_model(tiny())
    mbm = MaskedBinModeling(model.temporal, MBMSettings(mask_ratio=0.5, max_bins=2))
    mask = mbm.sample_mask(64, 200, torch.device("cpu"), torch.Generator().manual_seed(0))
    per_sample_bins = mask.any(dim=1).sum(dim=1)
    assert per_sample_bins.min() >= 1 and per_sample_bins.max() <= 2
    assert 0.4 < float(mask.any(dim=2).float().mean()) < 0.6


def test_schedule_warms_up_then_decays_to_the_floor():
    cfg = load_train_config("finetune")
    o = cfg.optim
    assert lr_at(0, 0.0, cfg) == pytest.approx(o.lr / o.warmup_steps)
    assert lr_at(o.warmup_steps, 0.0, cfg) == pytest.approx(o.lr)
    assert lr_at(10**6, 0.5, cfg) == pytest.approx(o.lr * (o.min_lr_ratio + (1 - o.min_lr_ratio) / 2))
    assert lr_at(10**6, 1.0, cfg) == pytest.approx(o.lr * o.min_lr_ratio)


class Parallaxes(torch.utils.data.Dataset):
    """Pairs that only know their parallax (what ``epoch_sampler`` reads)."""

    def __init__(self, parallax: list[float]):
        self.values = np.asarray(parallax)

    def __len__(self) -> int:
        return len(self.values)

    def __getitem__(self, index: int) -> int:
        return index

    def parallax(self) -> np.ndarray:
        return self.values


def test_parallax_cap_draws_pairs_in_proportion_to_their_clipped_parallax():
    ds = Parallaxes([0.0, 0.01, 0.1, 0.4, 2.0])
    loop = dataclasses.replace(load_train_config("finetune").loop, parallax_cap=0.4)
    draws = np.concatenate([list(epoch_sampler(ds, loop, epoch, Dist())) for epoch in range(4000)])
    expected = np.array([0.02, 0.02, 0.1, 0.4, 0.4])
    np.testing.assert_allclose(np.bincount(draws, minlength=5) / len(draws), expected / expected.sum(), atol=0.01)
    assert list(epoch_sampler(ds, loop, 3, Dist())) == list(epoch_sampler(ds, loop, 3, Dist()))  # seeded
    uniform = dataclasses.replace(loop, parallax_cap=0.0)
    assert sorted(epoch_sampler(ds, uniform, 0, Dist())) == [0, 1, 2, 3, 4]  # a plain shuffle
    with pytest.raises(ValueError, match="single-process"):
        epoch_sampler(ds, loop, 0, Dist(rank=0, world=2))
    with pytest.raises(ValueError, match="parallax"):
        epoch_sampler(PlanePairs(2, width=W, height=H), loop, 0, Dist())


def test_train_config_rejects_unknown_keys():
    with pytest.raises(ValueError, match="lrr"):
        train_config_from_dict({"optim": {"lrr": 1}})
    with pytest.raises(ValueError, match="stage"):
        train_config_from_dict({"stage": "warmup"})


@pytest.mark.slow
def test_trainer_writes_logs_checkpoints_and_resumes(tmp_path):
    torch.manual_seed(0)
    train, val = PlanePairs(4, width=W, height=H), PlanePairs(2, seed0=50, width=W, height=H)
    cfg = quick_config("finetune-mbm", steps=4)  # the joint loss of the paper, MBM terms included
    trainer = Trainer(build_model(tiny()), cfg, train, val, tmp_path, progress=False)
    metrics = trainer.fit()
    for name in ("last.pt", "model.pt", "log.csv", "curves.png"):
        assert (tmp_path / name).is_file(), name
    assert sidecar(tmp_path / "model.pt").is_file()
    assert {"val_loss", "val_absrel", "val_absrel_const"} <= set(metrics)
    log = read_log(tmp_path / "log.csv")
    assert log["step"] == [1, 2, 3, 4]
    assert all(v > 0 for v in log["lr"])
    assert all(v > 0 for v in log["mbm"] + log["contrastive"])
    with open(tmp_path / "log.csv", "a") as fh:  # a row logged after last.pt, lost by an interruption
        fh.write("5" + "," * (len(read_log(tmp_path / "log.csv")) - 1) + "\n")
    # resume: the step count and optimizer state continue, the lost row is dropped
    more = Trainer(build_model(tiny()), quick_config("finetune-mbm", steps=6), train, val, tmp_path, progress=False)
    more.resume(tmp_path / "last.pt")
    assert more.step == 4 and len(more.optimizer.state) > 0
    more.fit()
    log = read_log(tmp_path / "log.csv")
    assert log["step"] == [1, 2, 3, 4, 5, 6]
    best = load_checkpoint(tmp_path / "best.pt")  # the weights of the lowest validation AbsRel
    assert best["metrics"]["val_absrel"] == pytest.approx(np.nanmin(log["val_absrel"]), rel=1e-5)
    assert more.best_absrel == best["metrics"]["val_absrel"]
    assert load_checkpoint(tmp_path / "model.pt")["step"] == 6


def test_time_budget_stops_training(tmp_path):
    cfg = quick_config(steps=0, minutes=0.02, val_every=1000)
    trainer = Trainer(build_model(tiny()), cfg, PlanePairs(2, width=W, height=H), None, tmp_path, progress=False)
    trainer.fit()
    assert trainer.step >= 1 and trainer.elapsed >= 0.02 * 60


def test_pretrain_stage_trains_only_the_temporal_encoder(tmp_path):
    torch.manual_seed(0)
    model = build_model(tiny())
    frozen = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("temporal.")}
    te_before = model.temporal.patch_embed.weight.clone()
    trainer = Trainer(model, quick_config("pretrain", steps=2), PlanePairs(2, labeled=False, width=W, height=H),
                      PlanePairs(2, seed0=9, labeled=False, width=W, height=H), tmp_path, progress=False)
    metrics = trainer.fit()
    assert "val_mbm" in metrics
    assert not torch.equal(model.temporal.patch_embed.weight, te_before)
    for k, v in model.state_dict().items():
        if k in frozen:
            assert torch.equal(v, frozen[k]), k


def test_saved_and_reloaded_checkpoint_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    trainer = Trainer(build_model(tiny()), quick_config(steps=1), PlanePairs(2, width=W, height=H), None,
                      tmp_path, progress=False)
    trainer.fit()
    sample = plane_pair(11, width=W, height=H)
    live = Predictor(trainer.model, device="cpu").predict(sample["vox1"], sample["vox2"])
    loaded = Predictor.from_checkpoint(tmp_path / "model.pt", device="cpu")
    again = loaded.predict(sample["vox1"].numpy(), sample["vox2"].numpy())
    for key, value in live.numpy().items():
        assert (again.numpy()[key] == value).all(), key


def test_predictor_gives_both_orders_of_a_pair():
    torch.manual_seed(0)
    model = build_model(tiny()).eval()
    p = Predictor(model, device="cpu")
    s = plane_pair(1, width=W, height=H)
    pred = p.predict(s["vox1"], s["vox2"])
    with torch.no_grad():
        a1, a2 = model(s["vox1"][None], s["vox2"][None])
        b1, b2 = model(s["vox2"][None], s["vox1"][None])
    torch.testing.assert_close(pred.pts1, a1["pts3d"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(pred.pts2_in_1, a2["pts3d"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(pred.pts2, b1["pts3d"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(pred.conf1_in_2, b2["conf"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(pred.depth2, b1["pts3d"][..., 2], atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="T = 5"):
        p.predict(torch.zeros(3, H, W), torch.zeros(3, H, W))


def test_checkpoint_hash_is_checked(tmp_path):
    trainer = Trainer(build_model(tiny()), quick_config(steps=1), PlanePairs(2, width=W, height=H), None,
                      tmp_path, progress=False)
    trainer.fit()
    path = tmp_path / "model.pt"
    sidecar(path).write_text("0" * 64 + "  model.pt\n")
    with pytest.raises(InputError, match="SHA-256 mismatch"):
        Predictor.from_checkpoint(path)
    sidecar(path).unlink()
    with pytest.raises(InputError, match="no recorded SHA-256"):
        Predictor.from_checkpoint(path)


@pytest.mark.slow
def test_torchrun_two_cpu_processes_run_two_steps(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(TESTS / "ddp_two_steps.py"), str(tmp_path)]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    log = read_log(tmp_path / "log.csv")
    assert log["step"][-1] == 2
    assert load_checkpoint(tmp_path / "model.pt")["step"] == 2
    # both ranks ended with the same weights (DDP averaged the gradients)
    assert "identical weights on both ranks" in result.stdout


def test_train_command_reports_missing_data_in_one_line(tmp_path, capsys):
    from event3r_stream.cli import main

    code = main(["train", "--stage", "finetune", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "run"),
                 "--steps", "1"])
    assert code == 2
    err = capsys.readouterr().err
    assert "nothing" in err and len(err.strip().splitlines()) == 1


def plane_bank(name: str, windows: int = 6):
    """A sim ``Bank`` of a camera sliding past a textured plane (arrays from :func:`plane_pair`)."""
    import numpy as np

    from event3r_stream.sim.shards import Bank

    samples = [plane_pair(i, width=128, height=96) for i in range(windows)]
    T_wc = np.stack([np.eye(4)] * windows)
    T_wc[:, 0, 3] = 0.02 * np.arange(windows)
    return Bank(name, np.stack([s["vox1"].numpy() for s in samples]).astype(np.float16),
                np.stack([samples[0]["depth1"].numpy()] * windows).astype(np.float16), T_wc,
                0.1 * np.arange(windows), samples[0]["K"].numpy().astype(np.float64),
                np.full(windows, 5000, dtype=np.int64), np.ones((windows, windows)))


@pytest.mark.slow
def test_train_command_runs_both_stages_on_a_shard_folder(tmp_path):
    pytest.importorskip("event3r_stream.sim.shards")
    from event3r_stream.cli import main
    from event3r_stream.sim.shards import write_shard

    data = tmp_path / "data"
    data.mkdir()
    write_shard(data / "shard_000.h5", [plane_bank(f"plane-{i}") for i in range(3)])
    common = ["--data", str(data), "--batch-size", "2", "--threads", "1", "--no-progress"]
    assert main(["train", "--stage", "pretrain", "--out", str(tmp_path / "pre"), "--steps", "2", *common]) == 0
    assert main(["train", "--stage", "finetune", "--out", str(tmp_path / "ft"), "--steps", "2",
                 "--init", str(tmp_path / "pre" / "model.pt"), *common]) == 0
    pre, ft = load_checkpoint(tmp_path / "pre" / "model.pt"), load_checkpoint(tmp_path / "ft" / "model.pt")
    assert pre["stage"] == "pretrain" and ft["stage"] == "finetune" and ft["step"] == 2
    assert main(["train", "--stage", "finetune", "--out", str(tmp_path / "ft"), "--steps", "3", "--resume",
                 *common]) == 0
    assert load_checkpoint(tmp_path / "ft" / "model.pt")["step"] == 3


def test_shipped_checkpoint_is_found_or_reported():
    from event3r_stream.model.checkpoint import shipped_checkpoint

    with pytest.raises(InputError, match="no shipped checkpoint"):
        shipped_checkpoint("no-such-weights")


def test_shipping_weights_records_their_hash_in_the_manifest(tmp_path):
    import json

    from event3r_stream.model.checkpoint import recorded_sha256
    from event3r_stream.training.checkpoint import ship_checkpoint

    trainer = Trainer(build_model(tiny()), quick_config(steps=1), PlanePairs(2, width=W, height=H), None,
                      tmp_path / "run", progress=False)
    trainer.fit()
    shipped = ship_checkpoint(tmp_path / "run" / "last.pt", "mine", folder=tmp_path / "pkg")
    entry = json.loads((tmp_path / "pkg" / "manifest.json").read_text())["mine.pt"]
    data = load_checkpoint(shipped, sha256=entry["sha256"])
    assert "train" not in data and data["step"] == 1
    assert recorded_sha256(shipped) is None  # outside the package folder only an explicit hash counts
