"""import-dust3r: DUSt3R/CroCo state dicts (real key names and shapes) mapped into Event3R."""

from __future__ import annotations

import argparse
import dataclasses

import torch

from event3r_stream.cli import main
from event3r_stream.model import Predictor, build_model, load_checkpoint, load_model_config
from event3r_stream.model.dust3r import map_dust3r_state

DEC_PARTS = ["norm1", "attn.qkv", "attn.proj", "cross_attn.projq", "cross_attn.projk", "cross_attn.projv",
             "cross_attn.proj", "norm2", "norm3", "norm_y", "mlp.fc1", "mlp.fc2"]


def linear_shapes(name: str, dim: int) -> dict[str, tuple[int, ...]]:
    out_in = {"qkv": (3 * dim, dim), "fc1": (4 * dim, dim), "fc2": (dim, 4 * dim)}.get(name.split(".")[-1], (dim, dim))
    if "norm" in name.split(".")[-1]:
        return {f"{name}.weight": (dim,), f"{name}.bias": (dim,)}
    return {f"{name}.weight": out_in, f"{name}.bias": (out_in[0],)}


def dust3r_shapes(enc: int, enc_depth: int, dec: int, dec_depth: int, patch: int = 16,
                  croco: bool = False) -> dict[str, tuple[int, ...]]:
    """DUSt3R_ViTLarge_BaseDecoder_*_linear's state-dict layout for the given sizes (CroCo: no
    second decoder, a pretraining head instead of the pointmap heads)."""
    s: dict[str, tuple[int, ...]] = {"patch_embed.proj.weight": (enc, 3, patch, patch), "patch_embed.proj.bias": (enc,)}
    for i in range(enc_depth):
        for part in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
            s.update(linear_shapes(f"enc_blocks.{i}.{part}", enc))
    s.update(linear_shapes("enc_norm", enc))
    s.update({"decoder_embed.weight": (dec, enc), "decoder_embed.bias": (dec,)})
    for stack in ("dec_blocks",) if croco else ("dec_blocks", "dec_blocks2"):
        for i in range(dec_depth):
            for part in DEC_PARTS:
                s.update(linear_shapes(f"{stack}.{i}.{part}", dec))
    s.update(linear_shapes("dec_norm", dec))
    if croco:
        s.update({"prediction_head.weight": (3 * patch * patch, dec), "prediction_head.bias": (3 * patch * patch,)})
    else:
        for h in ("downstream_head1", "downstream_head2"):
            s.update({f"{h}.proj.weight": (4 * patch * patch, dec), f"{h}.proj.bias": (4 * patch * patch,)})
    s["mask_token"] = (1, 1, dec)
    return s


def small_large_config(**changes):
    """dust3r-large's layout at reduced widths and depths (fast to allocate)."""
    cfg = load_model_config("dust3r-large")
    sizes = dict(width=64, height=48, enc_dim=64, enc_heads=4, enc_depth=2, dec_dim=32, dec_heads=2, dec_depth=2)
    return dataclasses.replace(cfg, **{**sizes, **changes})


def save_checkpoint_like_dust3r(path, shapes, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = {k: torch.randn(*v, generator=g) for k, v in shapes.items()}
    # as DUSt3R saves it: the constructor string in an argparse Namespace (never evaluated)
    args = argparse.Namespace(model="AsymmetricCroCo3DStereo(__import__('os').system('false'))", lr=1e-4)
    torch.save({"model": state, "args": args, "epoch": 3}, path)
    return state


def test_full_dust3r_large_table_maps_every_tensor_but_the_rgb_embedding():
    shapes = dust3r_shapes(1024, 24, 768, 12)
    assert len(shapes) == 877  # DUSt3R_ViTLarge_BaseDecoder_224_linear
    source = {k: torch.empty(v, device="meta") for k, v in shapes.items()}
    with torch.device("meta"):
        model = build_model(load_model_config("dust3r-large"))
    target = {k: v.shape for k, v in model.state_dict().items()}
    mapped, report = map_dust3r_state(source, target)
    assert report.accounted() == set(shapes)
    assert set(report.skipped) == {"patch_embed.proj.weight", "patch_embed.proj.bias", "mask_token"}
    assert not report.mismatched and len(mapped) == 874
    assert all(k.startswith(("temporal.", "bridge.")) for k in report.kept)


def test_import_command_consumes_every_key_and_loads_the_weights(tmp_path, capsys):
    cfg = small_large_config()
    path = tmp_path / "dust3r.pth"
    state = save_checkpoint_like_dust3r(path, dust3r_shapes(64, 2, 32, 2))
    config_file = tmp_path / "small.toml"
    config_file.write_text(toml_of(cfg))
    assert main(["import-dust3r", str(path), "--config", str(config_file), "--out", str(tmp_path / "init.pt")]) == 0
    printed = capsys.readouterr().out
    assert f"consumed {len(state) - 3} tensors" in printed
    assert "skipped mask_token" in printed and "skipped patch_embed.proj.weight" in printed
    data = load_checkpoint(tmp_path / "init.pt")
    for k, v in state.items():
        if not k.startswith(("patch_embed", "mask_token")):
            assert torch.equal(data["model"][k], v), k
    pred = Predictor.from_checkpoint(tmp_path / "init.pt", device="cpu").predict(torch.randn(5, 48, 64), torch.randn(5, 48, 64))
    assert pred.pts1.shape == (1, 48, 64, 3)


def test_croco_checkpoint_gets_dec_blocks2_from_dec_blocks():
    shapes = dust3r_shapes(64, 2, 32, 2, croco=True)
    source = {k: torch.randn(v) for k, v in shapes.items()}
    model = build_model(small_large_config())
    mapped, report = map_dust3r_state(source, {k: v.shape for k, v in model.state_dict().items()})
    assert len(report.copied) == 2 * len(DEC_PARTS) * 2
    assert torch.equal(mapped["dec_blocks2.1.cross_attn.projk.weight"], source["dec_blocks.1.cross_attn.projk.weight"])
    assert "prediction_head.weight" in report.skipped
    assert report.accounted() == set(shapes)
    assert {k for k in report.kept if k.startswith("downstream_head")}  # heads stay initialised


def test_shape_mismatches_are_reported_by_name_and_strict_fails(tmp_path, capsys):
    path = tmp_path / "wide.pth"
    save_checkpoint_like_dust3r(path, dust3r_shapes(96, 2, 32, 2))  # encoder wider than the model
    config_file = tmp_path / "small.toml"
    config_file.write_text(toml_of(small_large_config()))
    out = tmp_path / "init.pt"
    assert main(["import-dust3r", str(path), "--config", str(config_file), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "shape mismatch enc_blocks.0.attn.qkv.weight: checkpoint [288, 96], model [192, 64]" in printed
    assert main(["import-dust3r", str(path), "--config", str(config_file), "--out", str(out), "--strict"]) == 2
    assert "shape mismatches" in capsys.readouterr().err


def test_unreadable_checkpoint_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a checkpoint")
    assert main(["import-dust3r", str(bad), "--out", str(tmp_path / "x.pt")]) == 2
    assert "bad.pth" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def toml_of(cfg) -> str:
    """A model config as TOML text (tables of scalars and lists only)."""
    lines = []
    for table, values in cfg.to_dict().items():
        if not isinstance(values, dict):
            lines.insert(0, f"{table} = {value_toml(values)}")
            continue
        lines.append(f"[{table}]")
        lines += [f"{k} = {value_toml(v)}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def value_toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(value_toml(x) for x in v) + "]"
    return repr(v)
