"""Event3R model: shapes of every config, temporal encoder, RoPE, DUSt3R block semantics."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from event3r_stream.config import available
from event3r_stream.errors import InputError
from event3r_stream.model import Encoded, ModelConfig, build_model, load_model_config
from event3r_stream.model.blocks import Attention, DecoderBlock
from event3r_stream.model.rope import RoPE2D, apply_rope, grid_positions
from event3r_stream.model.temporal import TemporalEncoder

SMALL = dict(width=64, height=48)


def small(name: str) -> ModelConfig:
    return dataclasses.replace(load_model_config(name), **SMALL)


@pytest.mark.parametrize("name", ["tiny", "tiny-no-te"])
def test_trainable_configs_give_pointmaps_for_both_views(name):
    torch.manual_seed(0)
    cfg = small(name)
    model = build_model(cfg).eval()
    v1, v2 = torch.randn(2, cfg.bins, 48, 64), torch.randn(2, cfg.bins, 48, 64)
    with torch.no_grad():
        out1, out2 = model(v1, v2)
    for out in (out1, out2):
        assert out["pts3d"].shape == (2, 48, 64, 3)
        assert out["conf"].shape == (2, 48, 64)
        assert torch.isfinite(out["pts3d"]).all()
        assert (out["conf"] >= 1).all()
    assert (model.temporal is None) == (name == "tiny-no-te")


@pytest.mark.parametrize("name", ["base", "dust3r-large"])
def test_large_configs_shapes_on_meta_device(name):
    """Full widths at their own resolution; depth cut to 2 + 2 for speed (depth changes no shape)."""
    cfg = load_model_config(name)
    hooks = (1, 0) if cfg.head_hooks else ()
    cfg = dataclasses.replace(cfg, enc_depth=2, dec_depth=2, head_hooks=hooks)
    with torch.device("meta"):
        model = build_model(cfg)
        v = torch.empty(1, cfg.bins, cfg.height, cfg.width)
        enc = model.encode(v)
        out1, out2 = model.pair(enc, enc)
    assert enc.tokens.shape == (1, (cfg.height // 16) * (cfg.width // 16), cfg.enc_dim)
    assert out1["pts3d"].shape == (1, cfg.height, cfg.width, 3)
    assert out2["conf"].shape == (1, cfg.height, cfg.width)


def test_every_shipped_model_config_parses_and_round_trips():
    for name in available("model"):
        cfg = load_model_config(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg


def test_bad_model_configs_are_rejected_with_the_key():
    with pytest.raises(ValueError, match="odd"):
        ModelConfig(bins=4)
    with pytest.raises(ValueError, match="encoder.depthh"):
        ModelConfig.from_dict({"encoder": {"depthh": 3}})
    with pytest.raises(InputError, match="no model config"):
        load_model_config("no-such-model")


def test_temporal_encoder_sees_non_centre_bins_and_their_order():
    torch.manual_seed(0)
    te = TemporalEncoder(bins=5).eval()
    x = torch.randn(1, 5, 32, 32)
    base = te.centre_features(x)
    changed = x.clone()
    changed[:, 0] += 1.0  # a non-centre bin
    permuted = x[:, [4, 1, 2, 3, 0]]  # same set of bins, centre unchanged
    with torch.no_grad():
        assert (te.centre_features(changed) - base).abs().max() > 1e-3
        assert (te.centre_features(permuted) - base).abs().max() > 1e-3


def test_centre_only_last_layer_equals_the_full_temporal_encoder():
    torch.manual_seed(0)
    te = TemporalEncoder(bins=5).eval()
    x = torch.randn(2, 5, 32, 48)
    with torch.no_grad():
        full = te(x)
        assert full.shape == (2, 4 * 6, 5, 32)
        torch.testing.assert_close(te.centre_features(x), full[:, :, 2], atol=1e-5, rtol=1e-5)


def test_rope_attention_score_depends_only_on_position_difference():
    torch.manual_seed(0)
    rope = RoPE2D(100.0)
    d = 16
    q, k = torch.randn(1, 1, 1, d), torch.randn(1, 1, 1, d)

    def score(pq, pk):
        aq = rope.angles(torch.tensor([pq]), d)
        ak = rope.angles(torch.tensor([pk]), d)
        return float((apply_rope(q, aq) * apply_rope(k, ak)).sum())

    ref = score((2, 3), (5, 1))
    assert score((7, 9), (10, 7)) == pytest.approx(ref, abs=1e-4)  # same difference, shifted
    assert score((0, 0), (3, -2)) == pytest.approx(ref, abs=1e-4)
    assert abs(score((2, 3), (6, 1)) - ref) > 1e-3  # another difference


def test_rope_halves_follow_croco_y_then_x():
    """First half of each head rotates with the row (y), the second with the column (x)."""
    rope = RoPE2D(100.0)
    t = torch.randn(1, 1, 1, 8)
    only_y = apply_rope(t, rope.angles(torch.tensor([[3, 0]]), 8))
    only_x = apply_rope(t, rope.angles(torch.tensor([[0, 3]]), 8))
    torch.testing.assert_close(only_y[..., 4:], t[..., 4:])
    torch.testing.assert_close(only_x[..., :4], t[..., :4])
    # 1D RoPE on the y half: pairs (i, i + D'/2) rotate by pos * 100^(-2i/D')
    a, b = t[..., 0], t[..., 2]
    torch.testing.assert_close(only_y[..., 0], a * torch.cos(torch.tensor(3.0)) - b * torch.sin(torch.tensor(3.0)))


def test_attention_qkv_layout_is_q_then_k_then_v():
    torch.manual_seed(0)
    attn = Attention(16, heads=2)
    x = torch.randn(2, 5, 16)
    wq, wk, wv = attn.qkv.weight.chunk(3)
    bq, bk, bv = attn.qkv.bias.chunk(3)

    def heads(t):
        return t.view(2, 5, 2, 8).transpose(1, 2)

    q, k, v = heads(x @ wq.T + bq), heads(x @ wk.T + bk), heads(x @ wv.T + bv)
    w = (q @ k.transpose(-1, -2) / 8**0.5).softmax(-1)
    ref = attn.proj((w @ v).transpose(1, 2).reshape(2, 5, 16))
    torch.testing.assert_close(attn(x), ref, atol=1e-5, rtol=1e-5)


def test_decoders_exchange_previous_layer_outputs_like_dust3r():
    torch.manual_seed(0)
    cfg = dataclasses.replace(small("tiny"), dec_depth=2)
    model = build_model(cfg).eval()
    with torch.no_grad():
        e1, e2 = model.encode_views(torch.randn(1, 5, 48, 64), torch.randn(1, 5, 48, 64))
        d1, d2 = model.decode(e1, e2)
        ang = model.rope.angles(grid_positions(*e1.grid), cfg.dec_dim // cfg.dec_heads)
        f1, f2 = model.decoder_embed(e1.tokens), model.decoder_embed(e2.tokens)
        for blk1, blk2 in zip(model.dec_blocks, model.dec_blocks2):
            f1, f2 = blk1(f1, f2, ang, ang), blk2(f2, f1, ang, ang)  # both from the previous layer
    assert len(d1) == cfg.dec_depth + 1
    torch.testing.assert_close(d1[0], e1.tokens)
    torch.testing.assert_close(d1[-1], model.dec_norm(f1))
    torch.testing.assert_close(d2[-1], model.dec_norm(f2))
    assert isinstance(model.dec_blocks[0], DecoderBlock)


def test_batched_views_and_encoded_pairs_agree_with_forward():
    torch.manual_seed(0)
    model = build_model(small("tiny")).eval()
    v1, v2 = torch.randn(2, 5, 48, 64), torch.randn(2, 5, 48, 64)
    with torch.no_grad():
        out1, out2 = model(v1, v2)
        e1, e2 = model.encode(v1), model.encode(v2)
        swapped1, _ = model.pair(Encoded.cat([e1, e2]), Encoded.cat([e2, e1]))
    torch.testing.assert_close(swapped1["pts3d"][:2], out1["pts3d"], atol=1e-4, rtol=1e-4)


def test_descriptor_is_a_unit_vector_per_window_and_tells_windows_apart():
    torch.manual_seed(0)
    model = build_model(small("tiny")).eval()
    v = torch.randn(3, 5, 48, 64)
    with torch.no_grad():
        d = model.descriptor(model.encode(v))
    assert d.shape == (3, 256)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(3))
    assert float(F.cosine_similarity(d[0], d[1], dim=0)) < 0.9999


def test_log1p_input_transform_is_odd_and_compressive():
    model = build_model(small("tiny"))
    x = torch.tensor([-100.0, -1.0, 0.0, 1.0, 100.0])
    y = model.prepare(x)
    torch.testing.assert_close(y, -y.flip(0))
    assert float(y[-1]) < 5
