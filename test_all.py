"""Tests: exact properties of the paper's formulas, masks and invariances, on the CPU in seconds."""

import dataclasses
import functools
import glob
import hashlib
import json
import math
import os
import zlib

import numpy as np
import pytest
import torch

import attention as attn
import envs
import proxy
import tasks
from tactile_wam import (PRESETS, VARIANTS, CausalVAE, Config, FlowSchedule, TactileWAM, Variant,
                         euler_step, interpolate, mosaic, normalize, patchify,
                         predict_x0, rope_angles, unnormalize, unpatchify, vae_input,
                         velocity_target)
from data import check_batch, example_batch
from train import count_parameters

# ----------------------------------------------------------------------------- proxy Phi


def _phi_by_hand(prev, cur, eps=1e-6):
    """App. B written out with loops in numpy, one sensor at a time: (3, H, W) -> (6,)."""
    def grey(x):
        return 0.299 * x[0] + 0.587 * x[1] + 0.114 * x[2]

    def grad(img):
        h, w = img.shape
        gx, gy = np.zeros_like(img), np.zeros_like(img)
        for y in range(h):
            for x in range(w):
                right = img[y, x + 1] if x + 1 < w else 0.0
                left = img[y, x - 1] if x > 0 else 0.0
                down = img[y + 1, x] if y + 1 < h else 0.0
                up = img[y - 1, x] if y > 0 else 0.0
                gx[y, x], gy[y, x] = 0.5 * (right - left), 0.5 * (down - up)
        return gx, gy

    out = []
    half = cur.shape[-1] // 2
    for sl in (slice(0, half), slice(half, None)):
        i0, i1 = grey(prev[..., sl]), grey(cur[..., sl])
        gx, gy = grad(i1)
        norm = np.sqrt(gx**2 + gy**2 + eps)
        ux, uy = (i1 - i0) * gx / norm, (i1 - i0) * gy / norm
        div = grad(ux)[0] + grad(uy)[1]
        out += [ux.mean(), uy.mean(), div.mean()]
    return np.array(out)


def _texture(shift_x=0.0, shift_y=0.0, h=12, w=24):
    """A smooth texture on both sensors, translated by (shift_x, shift_y) pixels."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    xs = x % (w // 2)
    img = 0.5 + 0.4 * np.sin(0.7 * (xs - shift_x)) * np.cos(0.5 * (y - shift_y))
    return np.repeat(img[None], 3, axis=0)


def test_phi_is_zero_without_change():
    cur = torch.tensor(_texture())
    assert torch.equal(proxy.phi(cur, cur), torch.zeros(6, dtype=cur.dtype))


def test_phi_matches_hand_computation():
    prev, cur = _texture(0.0), _texture(0.6, 0.3)
    got = proxy.phi(torch.tensor(prev), torch.tensor(cur)).numpy()
    np.testing.assert_allclose(got, _phi_by_hand(prev, cur), rtol=1e-10, atol=1e-12)


def test_phi_sign_flips_with_shift_direction():
    base = torch.tensor(_texture())
    right = proxy.phi(base, torch.tensor(_texture(0.5)))
    left = proxy.phi(base, torch.tensor(_texture(-0.5)))
    # Within a sensor the response is the same up to sign for opposite small shifts.
    assert abs(right[0]) > 1e-3 and abs(right[3]) > 1e-3
    assert torch.sign(right[0]) == -torch.sign(left[0])
    assert torch.sign(right[3]) == -torch.sign(left[3])


def test_phi_keeps_sensors_apart():
    prev = torch.tensor(_texture())
    cur = prev.clone()
    cur[..., 12:] = torch.tensor(_texture(0.5))[..., 12:]  # only the right sensor changes
    f = proxy.phi(prev, cur)
    assert torch.equal(f[:3], torch.zeros(3, dtype=f.dtype)) and f[3:].abs().sum() > 0


def test_phi_is_differentiable():
    prev = torch.tensor(_texture())
    cur = torch.tensor(_texture(0.5)).requires_grad_()
    proxy.phi(prev, cur).sum().backward()
    assert torch.isfinite(cur.grad).all() and cur.grad.abs().sum() > 0


def test_touch_bias_formula():
    f = torch.tensor([[3.0, 4.0, 0, 0, 0, 0], [0.1, 0, 0, 0, 0, 0], [30.0, 40, 0, 0, 0, 0]])
    b = proxy.touch_bias(f, alpha=2.0, theta=1.0, temperature=2.0, b_max=1.5)
    expected = torch.tensor([min(2 * np.tanh((5 - 1) / 2), 1.5), 0.0, 1.5])
    torch.testing.assert_close(b, expected.float())
    assert not proxy.touch_bias(f.requires_grad_(), 1.0, 0.0, 1.0, 1.0).requires_grad
    # Between zero and the clip, where tanh bends: ||F|| - theta = T / 2 gives 2 tanh(0.5).
    half = proxy.touch_bias(torch.tensor([[2.0, 0, 0, 0, 0, 0]]), 2.0, 1.0, 2.0, 1.5)
    assert half.item() == pytest.approx(2 * math.tanh(0.5)) and half.item() < 1.0


def test_proxy_tensors_have_paper_shapes():
    cfg = Config.preset("full")
    frames = torch.rand(1, cfg.frames, 3, 8, 16)
    assert proxy.transition_proxy(frames, cfg.blocks).shape == (1, 4, 8, 6)
    f_obs = proxy.observed_proxy(frames, frames[:, 0], cfg.blocks, cfg.frames_per_block)
    assert f_obs.shape == (1, 4, 6)
    # Block 3's observed cue is Phi(I_{u_3 - 8}, I_{u_3}) with u_3 = 16: one jump, not a sum.
    torch.testing.assert_close(f_obs[:, 2], proxy.phi(frames[:, 8], frames[:, 16]))
    torch.testing.assert_close(proxy.transition_proxy(frames, 4)[:, 1, 0],
                               proxy.phi(frames[:, 8], frames[:, 9]))


def test_proxy_loss_is_weighted_smooth_l1():
    a, b = torch.zeros(2, 4, 8, 6), torch.full((2, 4, 8, 6), 0.5)
    assert proxy.proxy_loss(a, b).item() == pytest.approx(0.5 * 0.5**2)

# ----------------------------------------------------------------------------- masks

# Two blocks, one latent frame per block, one token per frame, one action per block:
# clean video f0 f1 | clean touch f0 f1 | noisy video f1 f2 | noisy touch f1 f2 | a1 a2 | s1 s2
NAMES = ["cv0", "cv1", "ct0", "ct1", "nv1", "nv2", "nt1", "nt2", "a1", "a2", "s1", "s2"]
# eq:videoclean as written: no video query reads a tactile key, noisy video reads its action.
READS_VIDEOCLEAN = {
    "cv0": "cv0", "cv1": "cv0 cv1",
    "ct0": "cv0 ct0", "ct1": "cv0 cv1 ct0 ct1",
    "nv1": "cv0 nv1 a1 s1", "nv2": "cv0 cv1 nv2 a2 s2",
    "nt1": "cv0 ct0 nv1 nt1 a1 s1", "nt2": "cv0 cv1 ct0 ct1 nv2 nt2 a2 s2",
    "a1": "cv0 ct0 nv1 nt1 a1 s1", "a2": "cv0 cv1 ct0 ct1 nv2 nt2 a2 s2",
    "s1": "s1", "s2": "s2",
}
# Without VideoClean, video also reads the touch the block-causal rule admits.
READS_NAIVE = {**READS_VIDEOCLEAN, "cv0": "cv0 ct0", "cv1": "cv0 cv1 ct0 ct1",
               "nv1": "cv0 ct0 nv1 nt1 a1 s1", "nv2": "cv0 cv1 ct0 ct1 nv2 nt2 a2 s2"}


def _small_layout():
    return attn.token_layout(2, 1, 1, 1, 1)


@pytest.mark.parametrize("videoclean, table", [(True, READS_VIDEOCLEAN), (False, READS_NAIVE)])
def test_mask_matches_the_teacher_forcing_table(videoclean, table):
    allowed = attn.build_mask(_small_layout(), videoclean)
    for i, q in enumerate(NAMES):
        got = {NAMES[j] for j in range(len(NAMES)) if allowed[i, j]}
        assert got == set(table[q].split()), q


@pytest.mark.parametrize("variant", ["full", "rgb"])
def test_sampling_sequence_is_the_training_one_with_the_clean_past_first(variant):
    cfg = Config.preset("tiny", variant=variant, blocks=3)
    model = TactileWAM(cfg)
    lay = model.layout
    key = torch.stack([lay.group, lay.block, lay.clean.long(), lay.frame, lay.patch], 1).tolist()
    for block in (1, 2, 3):
        sub, allowed, rope = model.sequence(now=block)
        n = int(sub.clean.sum())
        assert sub.clean[:n].all() and not sub.clean[n:].any()  # the KV cache is a prefix
        assert (sub.block[:n] < block).all() and (sub.block[n:] == block).all()
        rows = torch.stack([sub.group, sub.block, sub.clean.long(), sub.frame, sub.patch], 1)
        idx = torch.tensor([key.index(r) for r in rows.tolist()])
        want = (lay.clean & (lay.block < block)) | (~lay.clean & (lay.block == block))
        assert sorted(idx.tolist()) == want.nonzero()[:, 0].tolist()
        assert torch.equal(allowed, model.allowed[idx][:, idx])
        torch.testing.assert_close(rope, model.rope[:, idx], rtol=0, atol=0)


def test_mask_properties_on_the_full_layout():
    cfg = Config.preset("full")
    with torch.device("meta"):
        model = TactileWAM(cfg)
    lay, allowed = model.layout, model.allowed
    bq, bk = lay.block[:, None], lay.block[None, :]
    noisy_q = ~lay.clean[:, None]
    assert not (allowed & (bk > bq)).any()  # nothing sees the future
    # A noisy query never reads its own block's clean copy (it would see its own answer).
    assert not (allowed & noisy_q & lay.clean[None] & (bk >= bq)).any()
    assert not (allowed & noisy_q & ~lay.clean[None] & (bk != bq)).any()  # other noisy blocks
    assert not (allowed & lay.clean[:, None] & ~lay.clean[None]).any()  # clean reads clean only
    video_q = (lay.group == attn.VIDEO)[:, None]
    touch_k = ((lay.group == attn.TACTILE_HISTORY) | (lay.group == attn.FUTURE_TACTILE))[None]
    assert not (allowed & video_q & touch_k).any()  # eq:videoclean
    assert allowed.diagonal().all()
    naive = attn.build_mask(lay, videoclean=False)
    assert (naive & video_q & touch_k).any()
    assert len(lay) == 7 * 50 + 7 * 50 + 8 * 50 + 8 * 50 + 96 + 4
    assert [(g, c) for g, c, _ in lay.runs] == [
        (attn.VIDEO, True), (attn.TACTILE_HISTORY, True), (attn.VIDEO, False),
        (attn.FUTURE_TACTILE, False), (attn.ACTION, False), (attn.STATE, False)]


def test_bias_touches_only_action_to_touch_of_the_same_block():
    lay = attn.token_layout(3, 2, 2, 3, 4)
    b = torch.tensor([[0.5, 1.0, 1.5]])
    allowed = attn.build_mask(lay, videoclean=True)
    bias = (attn.logit_mask(lay, allowed, b) - attn.logit_mask(lay, allowed))[0, 0].nan_to_num()
    rows, cols = bias.nonzero(as_tuple=True)
    assert (lay.group[rows] == attn.ACTION).all()
    assert (lay.group[cols] == attn.FUTURE_TACTILE).all()
    assert (lay.block[cols] == lay.block[rows]).all()  # the same block, nothing else
    assert (bias[rows, cols] == b[0, lay.block[rows] - 1]).all()
    assert attn.build_mask(lay, videoclean=True)[rows, cols].all()  # admitted links only
    # Every action query of block i gets b_i on all 2 latents x 3 touch tokens of block i.
    assert len(rows) == 3 * 4 * (2 * 3)


def test_flex_attention_matches_sdpa():
    pytest.importorskip("torch.nn.attention.flex_attention")
    torch.manual_seed(0)
    lay = attn.token_layout(2, 1, 4, 4, 3)
    n = len(lay)
    q, k, v = (torch.randn(2, 2, n, 16) for _ in range(3))
    mask = attn.logit_mask(lay, attn.build_mask(lay, True), torch.tensor([[0.3, 0.7],
                                                                         [1.0, 0.0]]))
    try:
        flex = attn.attend(q, k, v, mask, "flex")
    except Exception as err:  # FlexAttention needs a compiler toolchain on some CPUs
        pytest.skip(f"FlexAttention unavailable here: {err}")
    torch.testing.assert_close(flex, attn.attend(q, k, v, mask, "sdpa"), atol=1e-5, rtol=1e-5)

def test_patch_order_is_wans():
    lat = torch.randn(2, 5, 3, 4, 6)
    tokens = patchify(lat)
    assert tokens.shape == (2, 3 * 2 * 3, 20)
    torch.testing.assert_close(unpatchify(tokens, (2, 3)), lat, rtol=0, atol=0)
    # Wan: value (q * 2 + r) * z + c of token (f, h, w) is channel c at pixel (2h + q, 2w + r).
    f, h, w, q, r, c = 1, 1, 2, 1, 0, 3
    token = (f * 2 + h) * 3 + w
    assert tokens[0, token, (q * 2 + r) * 5 + c] == lat[0, c, f, 2 * h + q, 2 * w + r]


def test_rope_puts_each_blocks_touch_actions_and_state_together():
    model = TactileWAM(Config.preset("tiny", blocks=3, latents_per_block=2, actions_per_block=8))
    lay, cfg = model.layout, model.cfg
    p = model.tactile_grid[0] * model.tactile_grid[1]
    # Channel 0 rotates with frequency 1: its angle is the 1-D position itself.
    angles = rope_angles(lay, cfg)
    pos = angles[:, 0].double()
    for c in range(1, cfg.blocks + 1):
        touch = pos[(lay.group == attn.FUTURE_TACTILE) & (lay.block == c)]
        action = pos[(lay.group == attn.ACTION) & (lay.block == c)]
        state = pos[(lay.group == attn.STATE) & (lay.block == c)]
        assert touch.min() <= action.min() and action.max() <= touch.max() + p
        assert state.item() == p * (c - 1) * cfg.latents_per_block  # the anchor frame
    noisy = (lay.group == attn.FUTURE_TACTILE) & (lay.frame == 1)
    clean = (lay.group == attn.TACTILE_HISTORY) & (lay.frame == 1)
    torch.testing.assert_close(angles[noisy], angles[clean])  # shared copies

# ----------------------------------------------------------------------------- VAE and images


def test_vae_is_causal_and_first_frame_alone():
    torch.manual_seed(0)
    vae = CausalVAE(4, 4, 8)
    x = torch.randn(1, 3, 9, 16, 16)
    z = vae.encode(x)
    assert z.shape == (1, 4, 3, 4, 4)
    y = x.clone()
    y[:, :, 5:] = torch.randn_like(y[:, :, 5:])  # frames 5..8 form latent 2
    torch.testing.assert_close(vae.encode(y)[:, :, :2], z[:, :, :2], rtol=0, atol=0)
    y[:, :, 1:] = 0  # latent 0 sees frame 0 only
    torch.testing.assert_close(vae.encode(y)[:, :, :1], z[:, :, :1], rtol=0, atol=0)
    assert vae.decode(z).shape == x.shape


def test_frozen_vae_passes_gradients_to_its_inputs_only():
    cfg = Config.preset("tiny")
    model = TactileWAM(cfg)
    model.vae.freeze()
    model.train()
    assert not model.vae.training and not any(p.requires_grad for p in model.vae.parameters())
    z = torch.randn(1, cfg.latent_channels, 2, 4, 8, requires_grad=True)
    model.vae.decode(z).sum().backward()
    assert z.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.vae.parameters())


def test_mosaic_concatenates_then_resizes_the_whole():
    left = torch.zeros(1, 3, 8, 8, dtype=torch.uint8)
    right = torch.full((1, 3, 8, 8), 255, dtype=torch.uint8)
    m = mosaic(left, right, (4, 5))
    assert m.shape == (1, 3, 4, 5)
    assert (m[..., :2] == 0).all() and (m[..., 3:] == 1).all()
    # Output column 2 samples input x = 7.5, across the seam: the mosaic was resized as one.
    torch.testing.assert_close(m[..., 2], torch.full((1, 3, 4), 0.5))

# ----------------------------------------------------------------------------- flow matching


def test_flow_matching_formulas():
    torch.manual_seed(0)
    x0, eps, s = torch.randn(5, 3), torch.randn(5, 3), torch.rand(5, 1)
    xs = interpolate(x0, eps, s)
    torch.testing.assert_close(xs, (1 - s) * x0 + s * eps)
    v = velocity_target(x0, eps)
    torch.testing.assert_close(v, eps - x0)
    torch.testing.assert_close(predict_x0(xs, v, s), x0)
    # With the exact velocity the path is straight: Euler lands on x0 from pure noise.
    x, sigmas = eps.clone(), FlowSchedule(1000, 5.0).inference_sigmas(7).tolist()
    for a, b in zip(sigmas[:-1], sigmas[1:]):
        x = euler_step(x, v, a, b)
    torch.testing.assert_close(x, x0)


def test_schedule_weights_are_dreamzeros():
    sched = FlowSchedule(1000, 5.0)
    assert len(sched.sigmas) == 1000
    assert sched.sigmas.max() == 1.0 and sched.sigmas.min() > 0
    # FlowMatchScheduler(shift=5, sigma_min=0, extra_one_step=True), 1000 training steps.
    s = np.linspace(1, 0, 1001)[:-1]
    sigma = 5 * s / (1 + 4 * s)
    y = np.exp(-2 * ((1000 * sigma - 500) / 1000) ** 2)
    w = (y - y.min()) * (1000 / (y - y.min()).sum())
    np.testing.assert_allclose(sched.weights.numpy(), w, rtol=1e-5, atol=1e-6)
    assert sched.weights.mean().item() == pytest.approx(1.0, abs=1e-6)
    assert sched.weights[0] == 0 and 2.07 < sched.weights.max() < 2.09  # sigma = 1 gets none


def test_levels_are_uniform_over_the_shifted_sigmas():
    # A departure the README lists: App. B draws t over 1000 levels; which density is silent.
    # Here every level is equally likely, so sigma follows the shifted grid (level 0: noise).
    cfg = Config.preset("tiny", shift=5.0)
    model = TactileWAM(cfg)
    levels = model.draws(20000, torch.Generator().manual_seed(0))["level"]
    counts = torch.bincount(levels.flatten(), minlength=1000).float()
    assert levels.min() == 0 and levels.max() == 999 and len(counts) == 1000
    assert counts.std() / counts.mean() < 0.25  # 40 draws a level: a Poisson spread of 0.16
    s = torch.linspace(1, 0, 1001)[:-1]
    torch.testing.assert_close(model.schedule.sigmas, 5 * s / (1 + 4 * s))
    assert model.schedule.sigmas[0] == 1.0  # level 0 is pure noise


def test_normalization_round_trip_and_zero_range():
    q01, q99 = torch.tensor([0.0, -2.0, 1.0]), torch.tensor([1.0, 2.0, 1.0])
    x = torch.tensor([[0.25, 1.0, 7.0], [5.0, -9.0, 1.0]])
    y = normalize(x, q01, q99)
    torch.testing.assert_close(y, torch.tensor([[-0.5, 0.5, 7.0], [1.0, -1.0, 1.0]]))
    torch.testing.assert_close(unnormalize(y[:1], q01, q99), x[:1])


def test_normalization_is_fitted_on_all_episodes_pooled():
    """App. B: the 1st / 99th percentiles of all episodes' steps pooled (episodes of unequal
    length and range), 0 and 0 on padding; a constant dim gets q01 = q99 and keeps its value."""
    from data import fit_normalization

    rng = np.random.default_rng(0)
    mask = np.array([True] * 6 + [False, True])  # dim 6 pads
    episodes = []
    for steps, scale, shift in ((30, 0.1, 0.0), (70, 5.0, 3.0)):
        ep = {key: scale * rng.standard_normal((steps, 8)) + shift for key in ("action", "state")}
        ep["action"][:, 5] = 0.25  # zero range
        episodes.append({**ep, "action_mask": mask, "state_mask": mask})
    stats = fit_normalization(episodes)
    for key in ("action", "state"):
        pooled = np.concatenate([ep[key] for ep in episodes])
        q01, q99 = stats[f"{key}_q01"], stats[f"{key}_q99"]
        assert q01.dtype == q99.dtype == np.float32
        expected = np.where(mask, np.percentile(pooled, [1, 99], axis=0), 0)
        np.testing.assert_allclose(np.stack([q01, q99]), expected, rtol=1e-6, atol=1e-6)
        assert q01[6] == q99[6] == 0
    assert stats["action_q01"][5] == stats["action_q99"][5] == np.float32(0.25)
    x = torch.full((1, 8), 0.7)
    y = normalize(x, torch.from_numpy(stats["action_q01"]), torch.from_numpy(stats["action_q99"]))
    assert y[0, 5] == y[0, 6] == x[0, 5]  # zero-range dims pass through

# ----------------------------------------------------------------------------- presets


def test_full_preset_on_meta():
    cfg = Config.preset("full")
    assert (cfg.frames, cfg.latent_frames, cfg.blocks, cfg.latents_per_block) == (33, 9, 4, 2)
    assert (cfg.actions_per_block, cfg.action_dim, cfg.latent_channels) == (24, 8, 48)
    assert (cfg.image_size, cfg.spatial_factor, cfg.text_dim) == ((160, 320), 16, 4096)
    with torch.device("meta"):
        model = TactileWAM(cfg)
    assert count_parameters(model, backbone_only=True) == 4_999_787_712  # Wan2.2-TI2V-5B
    assert 4.8e9 < count_parameters(model) < 5.3e9
    sd = model.state_dict()
    assert sd["patch_embedding.weight"].shape == (3072, 48, 1, 2, 2)
    assert sd["blocks.29.ffn.0.weight"].shape == (14336, 3072)
    assert sd["blocks.0.self_attn.norm_q.weight"].shape == (3072,)
    assert sd["blocks.0.modulation"].shape == (1, 6, 3072)
    assert sd["head.head.weight"].shape == (192, 3072)
    assert sd["tactile_embedding.weight"].shape == (3072, 192)
    assert sd["action_time.0.weight"].shape == (3072, 6144)
    assert sd["action_head.0.weight"].shape == (1024, 3072)
    assert all(p.is_meta for p in model.parameters())


def test_tiny_preset_parameter_count():
    model = TactileWAM(Config.preset("tiny"))
    assert round(count_parameters(model) / 1e6, 2) == 1.36  # PRESETS comment


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="variant"):
        Config.preset("tiny", variant="nope")
    with pytest.raises(ValueError, match="preset"):
        Config.preset("huge")
    with pytest.raises(ValueError, match="image_size"):
        Config.preset("tiny", image_size=(30, 64))
    with pytest.raises(ValueError, match="actions_per_block must be a multiple"):
        Config.preset("tiny", actions_per_block=6)  # 4 frames a block: 1.5 actions a frame


def test_the_documented_fill_ins_are_the_defaults():
    """The values the README's departures table gives where the paper gives none."""
    cfg, tiny = Config(), Config.preset("tiny")
    assert (cfg.bias_alpha, cfg.bias_theta, cfg.bias_temperature, cfg.bias_max) == (
        2.0, 0.002, 0.01, 2.0)
    assert (cfg.lambda_tactile, cfg.lambda_proxy, cfg.touch_dropout, cfg.touch_warmup) == (
        0.1, 0.05, 0.1, 1.0)
    assert (cfg.execute, cfg.actions_per_block) == (8, 24)  # ManiFeel's
    assert (tiny.execute, tiny.actions_per_block) == (2, 4)
    assert (cfg.sample_steps, tiny.sample_steps, cfg.shift, tiny.shift) == (10, 8, 5.0, 1.0)


def test_variants_are_the_papers_and_share_one_recipe():
    assert set(VARIANTS) == {"rgb", "naive", "videoclean", "full", "no_videoclean", "force_only",
                             "bias_only"}
    with pytest.raises(TypeError):  # keywords only: Variant(True, True) says nothing
        Variant(True, True)
    # One recipe for every variant: the Config's defaults, which an override (--set) beats.
    for name in VARIANTS:
        cfg = Config.preset("tiny", name)
        assert (cfg.touch_dropout, cfg.touch_warmup, cfg.lambda_tactile) == (0.1, 1.0, 0.1)
        assert cfg.drops_touch == VARIANTS[name].tactile  # rgb has no touch to drop
    assert Config.preset("tiny", "full", lambda_tactile=0.5).lambda_tactile == 0.5
    rgb = TactileWAM(Config.preset("tiny", variant="rgb"))
    assert not hasattr(rgb, "tactile_embedding")
    assert not ((rgb.layout.group == attn.TACTILE_HISTORY)
                | (rgb.layout.group == attn.FUTURE_TACTILE)).any()

# ----------------------------------------------------------------------------- batch contract


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_example_batch_is_valid_and_gives_every_log(variant):
    cfg = Config.preset("tiny", variant=variant)
    batch = example_batch(cfg)
    assert check_batch(cfg, batch) == 2
    torch.manual_seed(0)
    loss, logs = TactileWAM(cfg).loss(batch)
    assert torch.isfinite(loss)
    parts = VARIANTS[variant]
    want = ["loss", "video", "action"] + ["tactile"] * parts.tactile + ["proxy"] * parts.proxy_loss
    assert sorted(logs) == sorted(want)  # no proxy decode where the proxy loss is off
    assert all(isinstance(v, float) for v in logs.values())


def test_example_batch_fits_the_full_preset():
    cfg = Config.preset("full")
    assert check_batch(cfg, example_batch(cfg, batch_size=1)) == 1


@pytest.mark.parametrize("key, change, message", [
    ("video", None, "missing 'video'"),
    ("state", torch.zeros(2, 3, 8), "state"),
    ("action", torch.full((2, 8, 8), float("nan")), "NaN"),
    ("action", torch.full((2, 8, 8), 2.0), r"\[-1.0, 1.0\]"),
    ("text_tokens", torch.zeros(2, 32, dtype=torch.int32), "text_tokens"),
    ("tactile", torch.zeros(2, 9, 1, 32, 64, dtype=torch.uint8), "tactile"),
])
def test_bad_batches_raise_value_errors(key, change, message):
    cfg = Config.preset("tiny")
    batch = example_batch(cfg)
    if change is None:
        del batch[key]
    else:
        batch[key] = change
    with pytest.raises(ValueError, match=message):
        check_batch(cfg, batch)

# ----------------------------------------------------------------------------- the model


def _losses(model, batch, seed=0):
    torch.manual_seed(seed)
    return model.loss(batch)[1]


def _velocities(model, batch, seed=0):
    """The loss's predicted velocities per block: {video, action: [block 1, .., block C]}."""
    seen, original = {}, model.velocities
    model.velocities = lambda *a: seen.setdefault("v", original(*a))
    try:
        _losses(model, batch, seed)
    finally:
        model.velocities = original
    cfg = model.cfg
    return {"video": seen["v"]["video"].split(cfg.latents_per_block, dim=2),
            "action": seen["v"]["action"].split(cfg.actions_per_block, dim=1)}


def _replace_touch(batch):
    other = example_batch(Config.preset("tiny"), seed=7)
    return {**batch, "tactile": other["tactile"], "tactile_prev": other["tactile_prev"]}


def _perturb(model, scale=0.1, seed=0):
    """Random weights everywhere, the zero-initialised gates and heads included."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if p.requires_grad:
                p.add_(scale * torch.randn(p.shape, generator=g))
    model.vae.freeze()
    return model


@pytest.mark.parametrize("variant, depth, invariant", [
    ("full", 1, True),  # action keys carry no touch before the first layer
    ("videoclean", 2, False), ("full", 2, False)])  # from the second on, through action keys
def test_videoclean_keeps_touch_out_of_the_first_layers_video(variant, depth, invariant):
    torch.manual_seed(1)
    model = _perturb(TactileWAM(Config.preset("tiny", variant=variant, depth=depth)))
    batch = example_batch(model.cfg)
    a, b = _velocities(model, batch), _velocities(model, _replace_touch(batch))
    for va, vb in zip(a["video"], b["video"]):
        assert torch.equal(va, vb) == invariant
    assert not torch.equal(a["action"][0], b["action"][0])


def test_naive_video_depends_on_touch():
    torch.manual_seed(1)
    model = TactileWAM(Config.preset("tiny", variant="naive"))
    _train_a_little(model)
    batch = example_batch(model.cfg)
    assert _losses(model, batch)["video"] != _losses(model, _replace_touch(batch))["video"]


def _train_a_little(model, steps=3):
    """A few steps so the zero-initialised output layers and gates carry signal."""
    model.vae.freeze()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    batch = example_batch(model.cfg, seed=3)
    for _ in range(steps):
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_earlier_blocks_do_not_see_the_last_block():
    torch.manual_seed(2)
    cfg = Config.preset("tiny", blocks=3)
    model = TactileWAM(cfg)
    _train_a_little(model)
    batch = example_batch(cfg)
    other = example_batch(cfg, seed=9)
    first_last = 1 + (cfg.blocks - 1) * cfg.frames_per_block
    changed = dict(batch)
    for key in ("video", "tactile"):
        changed[key] = batch[key].clone()
        changed[key][:, first_last:] = other[key][:, first_last:]
    k = (cfg.blocks - 1) * cfg.actions_per_block
    changed["action"] = batch["action"].clone()
    changed["action"][:, k:] = other["action"][:, k:]
    a, b = _velocities(model, batch), _velocities(model, changed)
    for key in ("video", "action"):
        for c in range(cfg.blocks - 1):
            assert torch.equal(a[key][c], b[key][c]), (key, c)
        assert not torch.equal(a[key][-1], b[key][-1])


@torch.no_grad()
def uncached_sample(model, obs, block, steps=None, noise=None, generator=None):
    """TactileWAM.sample without its cache: every Euler step recomputes the clean past with the
    noisy block in one sequence (the reference the cache must equal; bench.py times it)."""
    layout, allowed, rope = model.sampling_sequence(block)
    past, bias = model.observed_past(obs, block)
    mask = attn.logit_mask(layout, allowed, bias if model.cfg.parts.touch_bias else None)
    dev = model.device
    text_kv = model.text_keys_values(obs["text_tokens"].to(dev))
    x = {k: v.to(dev) for k, v in
         (noise or model.noise(bias.shape[0], generator=generator)).items()}
    state = obs["state"].to(dev)[:, None]
    sigmas = model.schedule.inference_sigmas(steps or model.cfg.sample_steps).tolist()
    for s, s_next in zip(sigmas[:-1], sigmas[1:]):
        level = torch.full((state.shape[0], model.cfg.blocks), s * model.cfg.train_levels,
                           device=dev)
        v = model.denoise(layout, {**past, **x, "state": state}, layout.levels(level), text_kv,
                          rope, mask)
        x = {k: euler_step(x[k], v[k], s, s_next) for k in x}
    return {"video": x["video"], "tactile": x.get("tactile"), "action_normalized": x["action"],
            "action": unnormalize(x["action"], model.action_q01, model.action_q99)}


def test_cached_sampling_equals_recomputing_the_past():
    torch.manual_seed(3)
    cfg = Config.preset("tiny")
    model = TactileWAM(cfg)
    _train_a_little(model)
    model.eval()
    batch = example_batch(cfg)
    for block in (1, 2):
        n = 1 + (block - 1) * cfg.frames_per_block
        obs = {"video": batch["video"][:, :n], "tactile": batch["tactile"][:, :n],
               "tactile_prev": batch["tactile_prev"], "state": batch["state"][:, block - 1],
               "text_tokens": batch["text_tokens"]}
        out = [f(model, obs, block, steps=3, generator=torch.Generator().manual_seed(0))
               for f in (TactileWAM.sample, uncached_sample)]
        for key in ("video", "tactile", "action"):
            torch.testing.assert_close(out[0][key], out[1][key], atol=1e-5, rtol=1e-5)
        assert out[0]["action"].shape == (2, cfg.actions_per_block, cfg.action_dim)
        assert out[0]["video"].shape == (2, cfg.latent_channels, 1, 4, 8)


def test_sample_returns_unnormalised_actions():
    torch.manual_seed(4)
    cfg = Config.preset("tiny")
    model = TactileWAM(cfg).eval()
    model.action_q01.zero_(), model.action_q99.fill_(4.0)
    batch = example_batch(cfg)
    obs = {"video": batch["video"][:, :1], "tactile": batch["tactile"][:, :1],
           "tactile_prev": batch["tactile_prev"], "state": batch["state"][:, 0],
           "text_tokens": batch["text_tokens"]}
    out = model.sample(obs, 1, steps=2)
    torch.testing.assert_close(out["action"], (out["action_normalized"] + 1) * 2)


def _fixed_draws(model, seed=0, batch_size=2):
    return model.draws(batch_size, torch.Generator().manual_seed(seed))


def test_proxy_weight_is_applied_exactly_once():
    cfg = Config.preset("tiny", lambda_tactile=0.7, lambda_proxy=3.0)
    torch.manual_seed(0)  # the model's init sets the proxy's size; unseeded, it fell below 1e-4
    model = _perturb(TactileWAM(cfg))
    loss, logs = model.loss(example_batch(cfg), draws=_fixed_draws(model))
    expected = logs["video"] + logs["action"] + 0.7 * logs["tactile"] + 3.0 * logs["proxy"]
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    assert logs["proxy"] > 1e-4  # large enough that a second 0.05 factor would show
    off = TactileWAM(Config.preset("tiny", variant="videoclean", lambda_proxy=3.0))
    off.load_state_dict(model.state_dict(), strict=False)
    loss, logs = off.loss(example_batch(cfg), draws=_fixed_draws(model))
    assert loss.item() == pytest.approx(logs["video"] + logs["action"] + 0.1 * logs["tactile"],
                                        rel=1e-6)


def test_frames_past_the_episode_end_are_not_trained():
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    batch = example_batch(cfg)
    end = 1 + (cfg.blocks - 1) * cfg.frames_per_block  # block C lies past the end
    batch["frame_valid"] = torch.arange(cfg.frames)[None].expand(2, -1) < end
    batch["action_mask"][:, (cfg.blocks - 1) * cfg.actions_per_block:] = False
    changed = dict(batch)
    for key in ("video", "tactile"):
        changed[key] = batch[key].clone()
        changed[key][:, end:] = 255 - changed[key][:, end:]
    a = model.loss(batch, draws=_fixed_draws(model))[1]
    b = model.loss(changed, draws=_fixed_draws(model))[1]
    for key in ("video", "tactile", "proxy", "action", "loss"):
        assert a[key] == b[key], key
    c = model.loss({k: v for k, v in changed.items() if k != "frame_valid"},
                   draws=_fixed_draws(model))[1]
    assert c["video"] != a["video"] and c["tactile"] != a["tactile"]


def test_tactile_and_action_heads_read_the_block_output():
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    batch = example_batch(cfg)
    a = model.loss(batch, draws=_fixed_draws(model))[1]
    with torch.no_grad():
        model.head.modulation.add_(1.0)  # Wan's video-head modulation only
    b = model.loss(batch, draws=_fixed_draws(model))[1]
    assert a["video"] != b["video"]
    assert a["tactile"] == b["tactile"] and a["action"] == b["action"]


def test_each_block_of_a_sample_is_noised_at_its_own_level():
    cfg = Config.preset("tiny", blocks=3)
    model = _perturb(TactileWAM(cfg))
    levels = model.draws(256, torch.Generator().manual_seed(0))["level"]  # (B, C)
    assert levels.shape == (256, 3) and (levels[:, 0] != levels[:, 1]).float().mean() > 0.9
    draws = _fixed_draws(model)
    draws["level"] = torch.tensor([[0, 500, 999], [999, 0, 500]])
    seen, original = [], model.denoise

    def spy(layout, inputs, *args):
        seen.append(inputs)
        return original(layout, inputs, *args)

    model.denoise = spy
    batch = example_batch(cfg)
    model.loss(batch, draws=draws)
    zv = model.encode(batch["video"], cfg.image_size)[0][:, :, 1:]
    sigma = model.schedule.sigmas[draws["level"]]  # (B, C); one latent frame a block
    k = cfg.actions_per_block
    for c in range(cfg.blocks):
        s, f, a = sigma[:, c], slice(c, c + 1), slice(c * k, (c + 1) * k)
        want = interpolate(zv[:, :, f], draws["video"][:, :, f], s.view(-1, 1, 1, 1, 1))
        torch.testing.assert_close(seen[0]["video"][:, :, f], want)
        want = interpolate(batch["action"][:, a], draws["action"][:, a], s.view(-1, 1, 1))
        torch.testing.assert_close(seen[0]["action"][:, a], want)


def test_state_tokens_take_their_blocks_action_level():
    lay = attn.token_layout(3, 2, 2, 3, 4)
    level = torch.tensor([[100.0, 500.0, 900.0]])
    t = lay.levels(level)[0]
    for group in (attn.STATE, attn.ACTION, attn.FUTURE_TACTILE):
        hit = lay.group == group
        assert (t[hit] == level[0, lay.block[hit] - 1]).all()
    assert (t[lay.clean] == 0).all()
    state = lay.group == attn.STATE
    assert (t[state] == t[(lay.group == attn.ACTION) & (lay.frame % 4 == 0)]).all()


def test_block_two_proxy_starts_from_the_observed_anchor():
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    g = torch.Generator().manual_seed(0)
    zt = torch.randn(2, cfg.latent_channels, cfg.latent_frames, 4, 8, generator=g)
    x0_hat = torch.randn(2, cfg.latent_channels, cfg.latent_frames - 1, 4, 8, generator=g)
    changed = x0_hat.clone()
    changed[:, :, :cfg.latents_per_block] *= -1  # block 1's prediction only
    a, b = (proxy.predicted_proxy(model.vae, z, x, cfg.blocks, cfg.latents_per_block)
            for z, x in ((zt, x0_hat), (zt, changed)))
    assert not torch.equal(a[:, 0], b[:, 0]) and torch.equal(a[:, 1], b[:, 1])


# The loss fixture of the recipe (made at dfa10b9, before the study's options left the core):
# weights that depend on each parameter's name only, a fixed Phi spread, example_batch() and
# fixed draws, each ladder variant in eval and in train mode (where touch dropout hides sample
# 1's history). RECIPE_LOSSES runs on any commit since 8e5a317, whose variant `camera_first`
# was `full` at the recipe, so the commits that made records are checked against it too.
RECIPE_LOSSES = """
import json, zlib
import torch
from tactile_wam import VARIANTS, Config, TactileWAM
try:
    from data import example_batch
except ImportError:  # before data.py left train.py
    from train import example_batch

RECIPE = dict(touch_dropout=0.1, touch_warmup=1.0, lambda_tactile=0.1, proxy_normalized=True)
out = {}
for variant in ("rgb", "naive", "videoclean", "full", "force_only", "bias_only"):
    if Config.preset("tiny").touch_dropout == 0.1 or variant == "rgb":  # the recipe's default
        cfg = Config.preset("tiny", variant=variant)
    else:
        name = "camera_first" if variant == "full" else variant
        cfg = Config.preset("tiny", variant=name, **{k: v for k, v in RECIPE.items()
                                                     if k not in dict(VARIANTS[name].sets)})
    model = TactileWAM(cfg)
    with torch.no_grad():
        for key, p in model.named_parameters():
            r = torch.randn(p.shape, generator=torch.Generator().manual_seed(
                zlib.crc32(key.encode())))
            if p.ndim >= 2 and not key.endswith("modulation"):
                p.copy_(r / (p.numel() / p.shape[0]) ** 0.5)
            else:
                p.copy_(1 + 0.1 * r if p.ndim == 1 and key.endswith("weight") else 0.1 * r)
        if hasattr(model, "proxy_scale"):
            model.proxy_scale.copy_(torch.tensor([3e-4, 2e-4, 1e-4, 4e-4, 5e-4, 6e-4]))
    model.vae.freeze()
    g = torch.Generator().manual_seed(0)
    lat = (2, cfg.latent_channels, cfg.blocks * cfg.latents_per_block)
    draws = {"level": torch.randint(0, cfg.train_levels, (2, cfg.blocks), generator=g),
             "video": torch.randn(*lat, *cfg.latent_hw(cfg.image_size), generator=g),
             "action": torch.randn(2, cfg.actions, cfg.action_dim, generator=g),
             "tactile": torch.randn(*lat, *cfg.latent_hw(cfg.tactile_size), generator=g),
             "touch_keep": torch.tensor([True, False])}
    if not cfg.parts.tactile:
        draws = {k: v for k, v in draws.items() if k not in ("tactile", "touch_keep")}
    for mode in ("eval", "train"):
        model.train(mode == "train")
        logs = model.loss(example_batch(cfg), None, draws)[1]  # older commits: noise=
        out[f"{variant}/{mode}"] = logs
print(json.dumps(out))
"""
DFA10B9_LOSSES = {
    "rgb/eval": dict(loss=2.673602819442749, video=1.8318835496902466, action=0.8417192697525024),
    "rgb/train": dict(loss=2.673602819442749, video=1.8318835496902466, action=0.8417192697525024),
    "naive/eval": dict(loss=2.7670514583587646, video=1.8059923648834229, action=0.836258053779602,
                       tactile=1.2480087280273438),
    "naive/train": dict(loss=2.715244770050049, video=1.781665563583374, action=0.8079938292503357,
                        tactile=1.2558540105819702),
    "videoclean/eval": dict(loss=2.7838172912597656, video=1.8263380527496338,
                            action=0.8335296511650085, tactile=1.239494800567627),
    "videoclean/train": dict(loss=2.770116090774536, video=1.823096513748169,
                             action=0.8219283819198608, tactile=1.250913381576538),
    "full/eval": dict(loss=3.941103219985962, video=1.8238773345947266, action=0.8425863981246948,
                      tactile=1.2389204502105713, proxy=23.01494598388672),
    "full/train": dict(loss=3.9259705543518066, video=1.8220577239990234, action=0.8282837867736816,
                       tactile=1.2502119541168213, proxy=23.012157440185547),
    "force_only/eval": dict(loss=3.934683322906494, video=1.8263380527496338,
                            action=0.8335296511650085, tactile=1.239494800567627,
                            proxy=23.017316818237305),
    "force_only/train": dict(loss=3.9208521842956543, video=1.823096513748169,
                             action=0.8219283819198608, tactile=1.250913381576538,
                             proxy=23.014720916748047),
    "bias_only/eval": dict(loss=2.790355920791626, video=1.8238773345947266,
                           action=0.8425863981246948, tactile=1.2389204502105713),
    "bias_only/train": dict(loss=2.775362730026245, video=1.8220577239990234,
                            action=0.8282837867736816, tactile=1.2502119541168213),
}


def _recipe_losses(cwd: str) -> dict:
    import subprocess
    import sys

    run = subprocess.run([sys.executable, "-c", RECIPE_LOSSES], cwd=cwd, capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": cwd})
    assert run.returncode == 0, run.stderr[-2000:]
    return json.loads(run.stdout)


def test_the_recipes_losses_are_those_of_dfa10b9():
    assert _recipe_losses(os.path.dirname(os.path.abspath(__file__))) == {
        k: pytest.approx(v, rel=1e-5) for k, v in DFA10B9_LOSSES.items()}


def test_a_checkpoint_of_options_that_left_is_refused_by_name(tmp_path):
    import train

    cfg = dataclasses.asdict(Config.preset("tiny"))
    path = tmp_path / "old.pt"
    for config in ({**cfg, "proxy_samples": 0}, {**cfg, "variant": "camera_first"}):
        torch.save({"model": {}, "config": config}, path)
        with pytest.raises(ValueError, match="left the code.*(proxy_samples|camera_first)"):
            train.load_checkpoint(str(path))


def test_every_record_in_results_runs_is_counted():
    import reproduce

    for path in sorted(glob.glob(os.path.join(reproduce.RESULTS_DIR, "runs", "*.json"))):
        with open(path) as f:
            record = json.load(f)
        assert reproduce.left_out(record) is None, path  # others go to results/superseded/


@pytest.mark.parametrize("commit", __import__("reproduce").SAME_LOSSES)
def test_a_record_commit_gives_todays_losses(commit, tmp_path):
    """What reproduce.SAME_LOSSES claims of each commit, checked on that commit's own code."""
    import subprocess

    here = os.path.dirname(os.path.abspath(__file__))
    archive = subprocess.run(["git", "-C", here, "archive", commit, "--", "*.py"],
                             capture_output=True)  # the commit's code alone
    if archive.returncode:
        pytest.skip(f"commit {commit} is not in this clone's history")
    subprocess.run(["tar", "-x", "-C", str(tmp_path)], input=archive.stdout, check=True)
    assert _recipe_losses(str(tmp_path)) == {
        k: pytest.approx(v, rel=1e-5) for k, v in DFA10B9_LOSSES.items()}


# Sums and norms of the actions that sample() draws for blocks 1 and 2 (3 Euler steps,
# generator seed 1) with the fixture's weights, at dfa10b9.
DFA10B9_SAMPLES = {
    "rgb": (15.642231861129403, 7.34393554324221,
            15.114603377878666, 7.252106896548848),
    "naive": (16.171040654182434, 7.3975657331075375,
              16.434594485908747, 7.370436986262163),
    "videoclean": (15.605975724756718, 7.3911647288099,
                   15.269057862460613, 7.3435657078130125),
    "full": (14.466650638729334, 7.460009234774075,
             14.86102769523859, 7.410820728108368),
    "force_only": (15.605975724756718, 7.3911647288099,
                   15.269057862460613, 7.3435657078130125),
    "bias_only": (14.466650638729334, 7.460009234774075,
                  14.86102769523859, 7.410820728108368),
    "no_videoclean": (14.55924828350544, 7.449860902128354,
                      15.617350429296494, 7.408057927556232),
}


def _named_weights(model):
    """Weights that depend on each parameter's name and shape only (RECIPE_LOSSES's)."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=torch.Generator().manual_seed(zlib.crc32(
                name.encode())))
            if p.ndim >= 2 and not name.endswith("modulation"):
                p.copy_(r / (p.numel() / p.shape[0]) ** 0.5)
            else:
                p.copy_(1 + 0.1 * r if p.ndim == 1 and name.endswith("weight") else 0.1 * r)
    model.vae.freeze()
    return model


@pytest.mark.parametrize("variant", sorted(DFA10B9_SAMPLES))
def test_sampled_actions_are_those_of_dfa10b9(variant):
    cfg = Config.preset("tiny", variant=variant)
    model = _named_weights(TactileWAM(cfg)).eval()
    batch = example_batch(cfg)
    got = []
    for block in (1, 2):
        n = 1 + (block - 1) * cfg.frames_per_block
        obs = {"video": batch["video"][:, :n], "tactile": batch["tactile"][:, :n],
               "tactile_prev": batch["tactile_prev"], "state": batch["state"][:, block - 1],
               "text_tokens": batch["text_tokens"]}
        a = model.sample(obs, block, steps=3, generator=torch.Generator().manual_seed(1))
        got += [a["action_normalized"].double().sum().item(),
                a["action_normalized"].double().norm().item()]
    assert got == pytest.approx(DFA10B9_SAMPLES[variant], abs=1e-6)


@pytest.mark.parametrize("variant, digest", [
    ("full", "e8896741b46f18a54c1469315090be22081d0b0b"),
    ("rgb", "837838d386f9f1d9330e08f9d80ea59d7f4573ab")])
def test_state_dict_keys_are_those_of_e5ff1a1_and_two_since(variant, digest):
    # SHA-1 of the state dict's names and shapes, in order, as the model of e5ff1a1 made them.
    sd = TactileWAM(Config.preset("tiny", variant=variant)).state_dict()
    added = {"proxy_scale", "no_contact"} if variant == "full" else set()  # the keys since
    assert added <= set(sd)
    text = ";".join(f"{k}:{tuple(v.shape)}" for k, v in sd.items() if k not in added)
    assert hashlib.sha1(text.encode()).hexdigest() == digest


def test_proxy_spread_is_the_std_of_each_of_phis_numbers():
    from data import proxy_spread

    f = torch.randn(5, 2, 4, 6, generator=torch.Generator().manual_seed(0)) * torch.arange(1, 7)
    assert torch.allclose(proxy_spread(f), f.reshape(-1, 6).std(0))
    assert proxy_spread(torch.zeros(3, 1, 1, 6)).min() > 0  # never a division by zero


def test_vae_phi_term_is_phi_of_consecutive_frames_on_touch_clips_only(monkeypatch, tmp_path):
    import train

    g = torch.Generator().manual_seed(0)
    unit = torch.rand(2, 5, 3, 8, 16, generator=g)
    assert torch.allclose(train.clip_phi(vae_input(unit)), proxy.phi(unit[:, :-1], unit[:, 1:]),
                          atol=1e-6)
    cfg = Config.preset("tiny")
    rng = np.random.default_rng(0)
    ep = {k: rng.integers(0, 256, (12, *cfg.image_size, 3), dtype=np.uint8)
          for k in ("rgb", "tactile")}
    ep["tactile"][:, 0] = 7  # a mark that tells touch clips from camera clips
    seen, clip_phi = [], train.clip_phi
    monkeypatch.setattr(train, "clip_phi", lambda x: seen.append(x) or clip_phi(x))
    train.pretrain_vae(TactileWAM(cfg), [ep], 2, str(tmp_path / "plain.pt"), 0)
    assert not seen
    train.pretrain_vae(TactileWAM(cfg), [ep], 2, str(tmp_path / "phi.pt"), 0, phi_weight=1.0)
    spread_calls, step_calls = seen[:256], seen[256:]
    assert len(step_calls) == 4  # per step: Phi of the reconstruction and of the truth
    marked = lambda x: torch.all(x[:, :, :, 0] == 7 / 255 * 2 - 1)
    assert all(marked(x) for x in spread_calls + step_calls[1::2])


def test_proxy_loss_is_on_phi_over_its_spread(monkeypatch):
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    batch, draws = example_batch(cfg), _fixed_draws(model)
    batch.update(model.touch_targets(batch["tactile"], batch["tactile_prev"]))
    seen, loss = [], proxy.proxy_loss
    monkeypatch.setattr(proxy, "proxy_loss", lambda *a: seen.append(a) or loss(*a))
    _, raw = model.loss(batch, draws=draws)
    scale = torch.arange(1.0, 7.0)
    model.proxy_scale.copy_(scale)
    _, logs = model.loss(batch, draws=draws)
    (raw_hat, raw_star, _), (f_hat, f_star, _) = seen
    assert torch.equal(raw_star, batch["tactile_proxy"])
    assert torch.equal(f_star, batch["tactile_proxy"] / scale)
    assert torch.allclose(f_hat * scale, raw_hat, rtol=1e-5, atol=1e-9)
    assert logs["proxy"] < raw["proxy"] and logs["video"] == raw["video"]


def test_a_dropped_samples_touch_history_is_the_no_contact_token():
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    lat = torch.randn(2, cfg.latent_channels, 3, *cfg.latent_hw(cfg.tactile_size))
    layout = model.layout.select(model.layout.group == attn.TACTILE_HISTORY)
    t = torch.zeros(2, len(layout))
    shown = model.embed_tokens(layout, {"clean_tactile": lat}, t)
    dropped = model.embed_tokens(layout, {"clean_tactile": lat,
                                          "touch_keep": torch.tensor([True, False])}, t)
    assert torch.equal(dropped[0], shown[0])
    assert torch.equal(dropped[1], model.no_contact.expand_as(dropped[1]))
    assert not hasattr(TactileWAM(Config.preset("tiny", "rgb")), "no_contact")


def test_touch_dropout_draws_from_its_own_stream_and_trains_only():
    from train import draw_step, draw_streams

    plain = TactileWAM(Config.preset("tiny", touch_dropout=0.0, touch_warmup=0.0))
    dropped = TactileWAM(Config.preset("tiny", touch_dropout=0.2, touch_warmup=0.0))
    a, b = draw_streams(0), draw_streams(0)
    for _ in range(3):  # every later step's draws too, not only the first
        (ia, na), (ib, nb) = draw_step(a, plain, 100, 512), draw_step(b, dropped, 100, 512)
        assert ia == ib and set(nb) - set(na) == {"touch_keep"}
        assert all(torch.equal(na[k], nb[k]) for k in na)
        assert 0.72 < nb["touch_keep"].float().mean() < 0.88  # P(keep) = 0.8
    assert "touch_keep" not in dropped.noise(2)  # a sampled block's start
    cfg = Config.preset("tiny", touch_dropout=0.5)
    model = _perturb(TactileWAM(cfg))
    batch, draws = example_batch(cfg), _fixed_draws(model)
    draws["touch_keep"] = torch.tensor([False, False])
    model.eval()  # an analysis of a trained model sees its touch
    assert model.loss(batch, draws=draws)[1] == model.loss(
        batch, draws={k: v for k, v in draws.items() if k != "touch_keep"})[1]
    model.train()
    assert model.loss(batch, draws=draws)[1] != model.loss(
        batch, draws={k: v for k, v in draws.items() if k != "touch_keep"})[1]
    for bad in (dict(touch_dropout=1.0), dict(touch_dropout=-0.1), dict(touch_warmup=1.5)):
        with pytest.raises(ValueError, match="touch_dropout|touch_warmup"):
            Config.preset("tiny", **bad)


def test_touch_warmup_hides_all_touch_first_then_falls_linearly_to_touch_dropout():
    from train import draw_step, draw_streams

    cfg = Config.preset("tiny", touch_dropout=0.1, touch_warmup=0.5)
    assert [cfg.touch_hidden_at(p) for p in (0, 0.25, 0.5, 0.9)] == pytest.approx(
        [1, 0.55, 0.1, 0.1])
    model, keeps = TactileWAM(cfg), []
    for progress in (0, 0.25, 0.5, 1):  # the same draws, read against each step's P
        keep = draw_step(draw_streams(0), model, 100, 4096, progress)[1]["touch_keep"]
        keeps.append(keep)
    assert not keeps[0].any() and torch.equal(keeps[2], keeps[3])
    assert 0.42 < keeps[1].float().mean() < 0.48 and 0.88 < keeps[2].float().mean() < 0.92
    assert not (keeps[1] & ~keeps[2]).any()  # a sample shown earlier stays shown
    assert hasattr(TactileWAM(Config.preset("tiny", touch_warmup=0.5)), "no_contact")


def test_dtype_is_fp32_on_a_cpu_and_bf16_on_cuda():
    import train

    cpu = torch.device("cpu")
    assert train.compute_dtype("auto", cpu) == torch.float32
    assert train.compute_dtype("bfloat16", cpu) == torch.bfloat16
    assert train.compute_dtype("auto", torch.device("cuda")) == torch.bfloat16


def test_precomputed_touch_targets_give_the_same_loss():
    # train.py computes them once per window in chunks of 64; the loss recomputes them per batch.
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    batch, draws = example_batch(cfg, 4, seed=1), _fixed_draws(model, batch_size=4)
    whole = model.touch_targets(batch["tactile"], batch["tactile_prev"])
    halves = [model.touch_targets(batch["tactile"][i:i + 2], batch["tactile_prev"][i:i + 2])
              for i in (0, 2)]
    for key, value in whole.items():
        assert torch.equal(value, torch.cat([h[key] for h in halves]))
    _, logs = model.loss(batch, draws=draws)
    _, logs_pre = model.loss({**batch, **whole}, draws=draws)
    assert logs_pre == logs


def test_predicted_proxy_of_a_block_reads_its_prediction_and_the_observed_past_only():
    cfg = Config.preset("tiny", blocks=3, latents_per_block=2, actions_per_block=8)
    model = _perturb(TactileWAM(cfg))
    g = torch.Generator().manual_seed(0)
    zt = torch.randn(2, cfg.latent_channels, cfg.latent_frames, 4, 8, generator=g)
    x0_hat = torch.randn(2, cfg.latent_channels, cfg.latent_frames - 1, 4, 8, generator=g,
                         requires_grad=True)
    lpb = cfg.latents_per_block
    f = proxy.predicted_proxy(model.vae, zt, x0_hat, cfg.blocks, lpb)
    assert f.shape == (2, cfg.blocks, cfg.frames_per_block, 6)
    for c in range(cfg.blocks):  # the gradient of block c reaches block c's latents only
        (grad,) = torch.autograd.grad(f[:, c].square().sum(), x0_hat, retain_graph=True)
        assert (grad.abs().sum((0, 1, 3, 4)) > 0).tolist() == [
            c * lpb <= i < (c + 1) * lpb for i in range(cfg.blocks * lpb)]
    later = zt.clone()
    later[:, :, 2 + lpb:] = 0  # observed latent frames 4 on: only the third block reads them
    g = proxy.predicted_proxy(model.vae, later, x0_hat, cfg.blocks, lpb)
    assert torch.equal(g[:, :2], f[:, :2]) and not torch.equal(g[:, 2], f[:, 2])


def test_sample_velocity_equals_the_training_forward():
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg)).eval()
    batch = example_batch(cfg)
    draws = _fixed_draws(model)
    draws["level"][:] = 0  # sigma = 1: x_s is the noise itself, as at the first Euler step
    captured = {}
    original = model.velocities

    def spy(x, e0, layout):
        out = original(x, e0, layout)
        captured.setdefault("train", out)
        return out

    model.velocities = spy
    with torch.no_grad():
        model.loss(batch, draws=draws)
    model.velocities = original
    lpb, k = cfg.latents_per_block, cfg.actions_per_block
    obs = {"video": batch["video"][:, :1], "tactile": batch["tactile"][:, :1],
           "tactile_prev": batch["tactile_prev"], "state": batch["state"][:, 0],
           "text_tokens": batch["text_tokens"]}
    start = {"video": draws["video"][:, :, :lpb], "tactile": draws["tactile"][:, :, :lpb],
             "action": draws["action"][:, :k]}
    out = model.sample(obs, 1, steps=1, noise=start)  # one Euler step: x = eps - v
    train = captured["train"]
    torch.testing.assert_close(start["action"] - out["action_normalized"],
                               train["action"][:, :k], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(start["video"] - out["video"], train["video"][:, :, :lpb],
                               atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(start["tactile"] - out["tactile"],
                               train["tactile"][:, :, :lpb], atol=1e-5, rtol=1e-5)


def _record_masks(monkeypatch) -> list:
    """The additive mask of every attention call from now on, in call order."""
    masks, real = [], attn.attend
    monkeypatch.setattr(attn, "attend", lambda q, k, v, mask, backend="sdpa": (
        masks.append(mask), real(q, k, v, mask, backend))[1])
    return masks


def test_touch_bias_reaches_the_attention_logits(monkeypatch):
    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg))
    batch, masks = example_batch(cfg), _record_masks(monkeypatch)
    model.loss(batch, draws=_fixed_draws(model))
    assert len(masks) == cfg.depth
    b = model.block_bias(model.encode(batch["tactile"], cfg.tactile_size)[1],
                         batch["tactile_prev"], cfg.blocks)
    assert (b > 0).any()
    lay, mask = model.layout, masks[0][:, 0]  # (B, N, N)
    for c in range(1, cfg.blocks + 1):
        q = (lay.group == attn.ACTION) & (lay.block == c)
        k = (lay.group == attn.FUTURE_TACTILE) & (lay.block == c)
        block = mask[:, q][:, :, k]
        assert torch.equal(block, b[:, c - 1, None, None].expand_as(block))
    plain = TactileWAM(Config.preset("tiny", variant="videoclean"))
    plain.load_state_dict(model.state_dict(), strict=False)
    masks.clear()
    plain.loss(batch, draws=_fixed_draws(model))
    assert set(masks[0].unique().tolist()) == {0.0, float("-inf")}


def test_tiny_model_overfits_one_batch():
    torch.manual_seed(0)
    cfg = Config.preset("tiny")
    model = TactileWAM(cfg)
    model.vae.freeze()
    batch = example_batch(cfg, batch_size=2)
    draws = model.draws(2, torch.Generator().manual_seed(0))  # one batch, one draws draw
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    first = model.loss(batch, draws=draws)[1]
    for _ in range(150):
        loss, _ = model.loss(batch, draws=draws)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = model.loss(batch, draws=draws)[1]
    for key in ("video", "tactile", "action"):  # memorised: each term falls tenfold
        assert last[key] < 0.1 * first[key], key


def test_presets_table_is_documented():
    assert set(PRESETS) == {"tiny", "full"}


def test_bench_model_report_on_the_tiny_cpu():
    """`bench.py gpu`'s report, run at the tiny preset in float32 on this CPU."""
    import bench

    r = bench.model_report("tiny", torch.device("cpu"), torch.float32, (1, 2), repeats=1)
    assert r["parameters"] == count_parameters(TactileWAM(Config.preset("tiny")))
    one, two = r["steps"][1], r["steps"][2]
    assert two["flops"] > one["flops"] > 0 and one["peak"] is None and r["memory"] is None
    params, state = one["block"]
    assert state == 4 * params  # a block's weights, gradients, AdamW moments: all fp32
    assert r["policy"]["diff"] <= 1e-5  # the cached past is what the uncached pass recomputes
    assert r["attention"]["diff"] < 1e-5  # FlexAttention runs eagerly on the CPU


def test_bench_memory_plan_follows_its_formula():
    import bench

    gb = 2**30
    m = bench.memory_plan(10 * gb, 13 * gb, (gb // 2, 2 * gb), (gb, 3 * gb), depth=30, shards=8)
    assert m["per_block"] == 3 * gb and m["fixed"] == 7 * gb
    assert m["unsharded"] == (7 + 30 * 3) * gb
    assert m["state"] == (3 + 30 * 2) * gb  # the other modules' and 30 blocks' state
    assert m["sharded"] == m["unsharded"] - m["state"] * 7 / 8
    assert m["gathered"] == gb + 30 * gb // 2

# ----------------------------------------------------------------------------- envs


def _rest_image(h=32, w=32):
    return envs.gel_image(np.zeros((envs.TAXELS, envs.TAXELS)), np.zeros(2), h, w)


def _cap(depth_m, radius_m=0.012):
    """Depth map of a sphere pressed depth_m into the pad centre (taxel grid)."""
    c = (np.arange(envs.TAXELS) + 0.5) / envs.TAXELS * 2 * envs.PAD_HALF_M - envs.PAD_HALF_M
    r2 = c[None, :] ** 2 + c[:, None] ** 2
    return np.clip(depth_m - (radius_m - np.sqrt(np.clip(radius_m ** 2 - r2, 0, None))), 0, None)


def test_background_without_contact():
    rest = _rest_image()
    marker = np.abs(rest.astype(int) - (envs.GEL_RGB * 255).round()).sum(-1) > 30
    assert 0.02 < marker.mean() < 0.3  # a marker grid on an otherwise uniform gel
    assert np.all(np.abs(rest[~marker].astype(int) - (envs.GEL_RGB * 255).round()) <= 12)
    env = tasks.make("peg")
    env.reset(seed=0)
    for _ in range(6):  # let go of the peg and rise away from everything
        obs, *_ , info = env.step(np.array([0, 0, 1, 0, 0, 0, -1], dtype=np.float32))
    assert np.all(info["normal_force"] == 0) and np.all(info["depth"] == 0)
    np.testing.assert_array_equal(obs["tactile"], np.concatenate([rest, rest], axis=1))


def test_deeper_press_larger_deeper_imprint():
    rest = _rest_image(64, 64).astype(int)
    dev = [np.abs(envs.gel_image(_cap(d), np.zeros(2), 64, 64).astype(int) - rest).sum(-1)
           for d in (0.0005, 0.0015)]
    assert (dev[1] > 20).sum() > (dev[0] > 20).sum() > 0  # larger
    assert dev[1].mean() > dev[0].mean()  # deeper
    # In the simulator: a harder grip on the peg presses deeper into the pads.
    env = tasks.make("peg")
    depth = []
    for grip in (0.7, 1.0):
        obs, _ = env.reset(seed=1)
        for _ in range(3):
            obs, *_, info = env.step(np.array([0, 0, 0, 0, 0, 0, grip], dtype=np.float32))
        depth.append(info["depth"].mean())
    assert depth[1] > depth[0] > 0


def _slide(env, dx):
    """Move the grasped peg dx metres along the pads (hand x) and re-read the sensors."""
    env.reset(seed=3)
    before = env.render_tactile()
    env.data.joint("plug").qpos[0] += dx
    env._physics(0)
    env._contact_info()
    return before, env.render_tactile(), env._shear.copy()


def test_slide_moves_markers_and_flips_phi():
    torch = pytest.importorskip("torch")
    from proxy import phi

    env = tasks.make("peg", tactile_size=(64, 128))
    signs = []
    for dx in (0.001, -0.001):
        before, after, shear = _slide(env, dx)
        assert np.all(np.sign(shear[:, 0]) == np.sign(dx))  # gel dragged along with the peg
        assert np.abs(after.astype(int) - before.astype(int)).max() > 50  # markers moved
        to_t = lambda x: torch.from_numpy(x).permute(2, 0, 1).float() / 255.0
        f = phi(to_t(before), to_t(after)).numpy()
        signs.append(np.sign(f[[0, 3]]))  # u_x of both pads
    assert np.all(signs[0] == -signs[1]) and np.all(signs[0] != 0)


def test_same_seed_bit_identical():
    def rollout(env):
        obs, _ = env.reset(seed=7)
        rng = np.random.default_rng(0)
        frames = [obs]
        for _ in range(5):
            frames.append(env.step(rng.uniform(-1, 1, 7))[0])
        return frames

    a, b = rollout(tasks.make("peg")), rollout(tasks.make("peg", dim=True))
    c = rollout(tasks.make("peg", dim=True))
    for fb, fc in zip(b, c):
        for k in fb:
            np.testing.assert_array_equal(fb[k], fc[k])
    assert not np.array_equal(a[0]["rgb"], b[0]["rgb"])  # dim changes the picture


def test_bad_actions_raise():
    env = tasks.make("peg")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([0, np.nan, 0, 0, 0, 0, 0]))
    env.step(np.full(7, 5.0))  # out of range is clipped, not an error
    assert env.action_mask.shape == (8,) and env.state_mask.shape == (8,)
    assert env.action_dim == 7 and env.max_steps > 0 and env.control_hz == envs.CONTROL_HZ


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError) as err:
        tasks.make("nope")
    for name in tasks.TASKS:
        assert name in str(err.value)


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_random_episodes(name):
    env = tasks.make(name)
    rng = np.random.default_rng(0)
    for seed in range(2):
        obs, info = env.reset(seed=seed)
        assert obs["rgb"].shape == (32, 64, 3) and obs["tactile"].shape == (32, 64, 3)
        assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
        assert isinstance(env.instruction, str) and env.instruction
        for _ in range(env.max_steps):
            obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 7))
            assert np.all(np.isfinite(obs["state"])) and np.all(np.isfinite(env.data.qpos))
            assert info["normal_force"].max() < 200
            if term or trunc:
                break
        assert sum(w.number for w in env.data.warning) == 0


def test_suite_declares_hidden_variables():
    needs = [name for name, task in tasks.TASKS.items() if task.needs_touch]
    assert len(needs) >= 5 and len(tasks.TASKS) > len(needs)  # and a control task
    for name in tasks.TASKS:
        env = tasks.make(name)
        env.reset(seed=0)
        hidden = env.hidden()
        assert hidden and all(type(v) in (int, float) for v in hidden.values()), name


@pytest.mark.parametrize("name", ["peg", "usb", "power"])
def test_insertion_succeeds_only_seated(name):
    """The plug put by hand (no physics step) in its turned socket: centred and upright at full
    depth, or off-centre by the clearance, is seated; further off than the clearance and the
    walls' give, tilted 15 deg (as a plug dropped in leans) or short of insert_depth_m is not."""
    import mujoco

    env = tasks.make(name)
    env.reset(seed=1)
    task, socket = env.task, env.data.body("socket")
    turn = socket.xmat.reshape(3, 3).copy()  # the socket's yaw
    full_m = task.socket_depth_m - task.insert_depth_m - 0.005  # tip height, 5 mm past the mark

    def seated(offset_m=0.0, tilt_deg=0.0, tip_m=full_m):
        c, s = np.cos(np.radians(tilt_deg)), np.sin(np.radians(tilt_deg))
        rot = turn @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # tilted about socket y
        tip = socket.xpos + turn @ [offset_m, offset_m, 0] + [0, 0, tip_m - socket.xpos[2]]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.ravel())
        env.set_free("plug", tip - rot @ [0, 0, task.tip_z], quat)
        mujoco.mj_forward(env.model, env.data)
        return task.success(env)

    assert seated() and seated(offset_m=task.clearance_m)
    assert not seated(offset_m=task.clearance_m + tasks.WALL_GIVE_M + 0.0005)
    assert not seated(tilt_deg=15.0)
    assert seated(tilt_deg=np.degrees(tasks.SEAT_TILT_RAD) - 0.5)
    assert not seated(tip_m=task.socket_depth_m - task.insert_depth_m + 0.002)


def _run_with_load(force_n, seed=0, steps=30):
    """Expert lift with a downward force_n pulling on the box; returns states and box heights."""
    env = tasks.make("lift")
    obs, _ = env.reset(seed=seed)
    env.data.xfrc_applied[env.model.body("obj").id, 2] = -force_n  # stays until the next reset
    policy = envs.expert_policy(env, blind=True)  # actions that ignore the load
    states, heights = [obs["state"]], []
    for _ in range(steps):
        obs, *_ = env.step(policy(obs))
        states.append(obs["state"])
        heights.append(env.data.body("obj").xpos[2] - env.data.joint("z").qpos[0])
    return np.stack(states), np.array(heights)


def test_state_ignores_the_load_on_the_grasped_object():
    """A position-controlled arm reports its commanded targets: a load on the held box moves
    the joints and the box, never the state."""
    (s0, h0), (s1, h1) = _run_with_load(0.0), _run_with_load(1.5)
    assert np.abs(h1 - h0).max() > 1e-4  # the load did act on the box and the hand
    np.testing.assert_array_equal(s0, s1)


def test_small_certificate():
    """40 tactile-blind peg episodes of 15 steps (the plug reaches the socket by step 10): the
    in-hand offset shows in touch, not in camera or state (the README's table has 200 full
    episodes; the margins here are for 40)."""
    import bench

    feats, hidden, names, categorical = bench.blind_rollouts("peg", 40, max_steps=15)
    table = bench.probe_table(feats, hidden, categorical)
    r2 = {m: max(table[m, p][names.index("offset")] for p in bench.PROBES)
          for m in bench.MODALITIES}
    assert r2["touch"] > 0.7 and r2["camera"] < 0.45 and r2["state"] < 0.45, r2


def test_sort_texture_shows_in_touch_alone():
    """The same episode with each rib class: cameras and state are bit-identical (the texture
    changes no mechanics and no pixel), the imprints differ, and the expert reads the class."""
    env = tasks.make("sort")
    seen = []
    for kind, name in enumerate(env.task.classes):
        obs, _ = env.reset(seed=3)
        env.state["kind"] = kind  # the same placement, another texture
        policy = envs.expert_policy(env, blind=True)
        for _ in range(30):  # grasped and lifted
            obs, *_ = env.step(policy(obs))
        assert env.task.feel_ribs(env) == name
        seen.append(obs)
    for obs in seen[1:]:
        assert np.array_equal(obs["rgb"], seen[0]["rgb"])
        assert np.array_equal(obs["state"], seen[0]["state"])
        assert not np.array_equal(obs["tactile"], seen[0]["tactile"])


def test_ridge_probe_recovers_a_linear_target_and_not_noise():
    import bench

    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 20))
    k = bench._kernels(x)["ridge"]
    signal = x[:, :3] @ [1.0, -2.0, 0.5] + 0.1 * rng.normal(size=100)
    assert bench.kernel_ridge_r2(k, signal[:, None])[0] > 0.9
    assert bench.kernel_ridge_r2(k, rng.normal(size=(100, 1)))[0] < 0.1


def test_parallel_collection_writes_the_serial_files(tmp_path):
    serial = tasks.collect("sort", 12, 5, str(tmp_path / "serial"))
    parallel = tasks.collect("sort", 12, 5, str(tmp_path / "parallel"), workers=2)
    assert [os.path.basename(p) for p in parallel] == [os.path.basename(p) for p in serial]
    for a, b in zip(serial, parallel):
        za, zb = np.load(a), np.load(b)
        assert sorted(za.files) == sorted(zb.files)
        for key in za.files:
            assert np.array_equal(za[key], zb[key]), key


def test_collection_removes_a_killed_writes_temporary_file_but_not_a_running_ones(tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    running = tmp_path / f"sort_00007.npz.tmp{os.getpid()}"  # another run's write in progress
    killed = tmp_path / f"sort_00008.npz.tmp{dead}"
    running.write_bytes(b"half")
    killed.write_bytes(b"half")
    tasks.collect("sort", 1, 5, str(tmp_path))
    assert running.exists() and not killed.exists()


def test_collect_writes_documented_keys(tmp_path):
    paths = tasks.collect("peg", 2, 0, str(tmp_path))
    again = tasks.collect("peg", 1, 0, str(tmp_path / "again"))
    z = np.load(paths[0])
    t = len(z["action"])
    assert z["rgb"].shape == (t + 1, 32, 64, 3) and z["tactile"].shape == (t + 1, 32, 64, 3)
    assert z["state"].shape == (t + 1, 8) and z["action"].shape == (t, 8)
    assert z["normal_force"].shape == (t + 1, 2) and z["slip"].shape == (t + 1, 2)
    assert not z["action"][:, ~z["action_mask"]].any()
    assert str(z["instruction"]) == tasks.TASKS["peg"].instruction
    np.testing.assert_array_equal(z["rgb"], np.load(again[0])["rgb"])  # reproducible


# ----------------------------------------------------------------------------- train and eval

TRAIN_SMALL = ["--tiny", "--episodes", "3", "--vae-steps", "3", "--batch-size", "4",
               "--log-every", "1", "--ckpt-every", "1000"]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """Each test trains under its own runs/ and data/ folders."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _params(path):
    import train

    return train.load_checkpoint(path)["model"]


def test_end_to_end_smoke(workdir):
    import eval as evaluate
    import train

    history = train.main(TRAIN_SMALL + ["--steps", "4", "--name", "smoke"])
    assert len(history) == 4 and all(np.isfinite(r["loss"]) for r in history)
    run = workdir / "runs" / "smoke"
    for name in ("ckpt.pt", "config.json", "log.jsonl", "loss.png"):
        assert (run / name).exists(), name
    assert evaluate.main(["--task", "peg", "--trials", "1", "--steps", "1"]) == 0
    result = json.loads((run / "eval-peg-raw.json").read_text())
    assert result["trials"] == 1 and (run / "rollout-peg-raw.mp4").stat().st_size > 0
    assert (run / "rollout-peg-raw-contact.png").stat().st_size > 0  # with Phi-hat and bias
    h, w = Config.preset("tiny").image_size
    assert _png(run / "rollout-peg-raw-frame.png").shape == (2 * 4 * h, 2 * 4 * w, 3)  # 2 rows


def test_resume_gives_the_same_losses(workdir):
    import train

    full = train.main(TRAIN_SMALL + ["--steps", "6", "--name", "a"])
    train.main(TRAIN_SMALL + ["--steps", "6", "--name", "b", "--stop-after", "3"])
    with open("runs/b/log.jsonl", "a") as f:  # a run killed after logging past its checkpoint
        f.write(json.dumps({"step": 4, "loss": 0.0, "ms_per_step": 1.0}) + "\n")
    resumed = train.main(TRAIN_SMALL + ["--steps", "6", "--name", "b", "--resume"])
    assert [r["loss"] for r in resumed] == [r["loss"] for r in full]
    logged = [json.loads(line) for line in open("runs/b/log.jsonl")]
    assert [r["step"] for r in logged] == list(range(1, 7))  # what the checkpoint had, then on
    assert [r["loss"] for r in logged] == [r["loss"] for r in full]
    a, b = _params("runs/a/ckpt.pt"), _params("runs/b/ckpt.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_errors_are_clear(workdir):
    import train

    train.main(TRAIN_SMALL + ["--steps", "1", "--name", "c"])
    with pytest.raises(ValueError, match="does not match the config.*variant"):
        train.load_checkpoint("runs/c/ckpt.pt", Config.preset("tiny", variant="rgb"))
    data = (workdir / "runs" / "c" / "ckpt.pt").read_bytes()
    (workdir / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        train.load_checkpoint("cut.pt")


def test_eval_without_checkpoint_says_what_to_run(workdir, capsys):
    import eval as evaluate

    assert evaluate.main(["--task", "peg"]) == 1
    assert "python train.py --tiny --tasks peg" in capsys.readouterr().err


def test_eval_and_model_from_checkpoint_default_to_the_same_weights():
    """One default, the raw weights every recorded result was evaluated with (README)."""
    import inspect

    import eval as evaluate
    import train

    default = inspect.signature(train.model_from_checkpoint).parameters["weights"].default
    assert evaluate.parser().parse_args([]).weights == default == train.DEFAULT_WEIGHTS == "raw"


def test_paired_ablations_draw_the_same_batches_and_noise():
    import train

    from train import draw_streams

    draws = {}
    for variant in ("rgb", "full"):
        model, streams = TactileWAM(Config.preset("tiny", variant=variant)), draw_streams(42)
        draws[variant] = [train.draw_step(streams, model, 1000, 8) for _ in range(4)]
    for (idx_rgb, n_rgb), (idx_full, n_full) in zip(draws["rgb"], draws["full"]):
        assert idx_rgb == idx_full
        for key in ("level", "video", "action"):
            assert torch.equal(n_rgb[key], n_full[key]), key
        assert "tactile" in n_full and "tactile" not in n_rgb


def test_full_preset_refuses_a_random_vae(capsys):
    import train

    assert "--vae PATH" in _refused(train.setup, ["--full"], capsys)
    assert train.setup(["--full", "--vae-steps", "10"])[0].batch_size == 8  # App. B


def test_the_default_tiny_vae_keeps_its_cache_name():
    import train

    args, cfg, _, _ = train.setup(["--tiny"])
    # The name of the cache before vae_phi joined every key (envs.VERSION 5): it is kept.
    assert train.vae_path(args, cfg) == os.path.join("data", "vae-tiny-ea69118178.pt")


def _wan_ti2v_5b_shapes() -> dict:
    """Wan2.2-TI2V-5B's WanModel state dict, key -> shape, written out from its config."""
    d, f, z, t = 3072, 14336, 48, 4096
    shapes = {"patch_embedding.weight": (d, z, 1, 2, 2), "patch_embedding.bias": (d,),
              "text_embedding.0.weight": (d, t), "text_embedding.0.bias": (d,),
              "text_embedding.2.weight": (d, d), "text_embedding.2.bias": (d,),
              "time_embedding.0.weight": (d, 256), "time_embedding.0.bias": (d,),
              "time_embedding.2.weight": (d, d), "time_embedding.2.bias": (d,),
              "time_projection.1.weight": (6 * d, d), "time_projection.1.bias": (6 * d,),
              "head.modulation": (1, 2, d), "head.head.weight": (4 * z, d),
              "head.head.bias": (4 * z,)}
    for i in range(30):
        b = f"blocks.{i}."
        shapes.update({b + "modulation": (1, 6, d), b + "norm3.weight": (d,),
                       b + "norm3.bias": (d,), b + "ffn.0.weight": (f, d), b + "ffn.0.bias": (f,),
                       b + "ffn.2.weight": (d, f), b + "ffn.2.bias": (d,)})
        for a in ("self_attn", "cross_attn"):
            for p in "qkvo":
                shapes.update({f"{b}{a}.{p}.weight": (d, d), f"{b}{a}.{p}.bias": (d,)})
            shapes.update({f"{b}{a}.norm_q.weight": (d,), f"{b}{a}.norm_k.weight": (d,)})
    return shapes


def test_init_from_matches_wan_keys_on_the_full_preset():
    from train import load_wan_backbone

    shapes = _wan_ti2v_5b_shapes()
    assert sum(math.prod(s) for s in shapes.values()) == 4_999_787_712
    with torch.device("meta"):
        model = TactileWAM(Config.preset("full"))
        sd = {k: torch.empty(s) for k, s in shapes.items()}
    assert load_wan_backbone(model, sd) == ([], [])
    sd["blocks.0.ffn.0.weight"] = torch.empty(10, 3072, device="meta")
    with pytest.raises(ValueError, match="blocks.0.ffn.0.weight"):
        load_wan_backbone(model, sd)


def test_init_from_loads_the_backbone_only(workdir, capsys):
    import train

    from tactile_wam import WAN_BACKBONE
    from train import load_wan_backbone

    source = _perturb(TactileWAM(Config.preset("tiny")), seed=5)
    sd = {k: v for k, v in source.state_dict().items() if k.split(".")[0] in WAN_BACKBONE}
    del sd["head.head.bias"]
    sd["img_emb.proj.weight"] = torch.zeros(2, 2)  # a key our model lacks
    model = TactileWAM(Config.preset("tiny"))
    before = model.action_head[0].weight.clone()
    missing, unexpected = load_wan_backbone(model, sd)
    assert (missing, unexpected) == (["head.head.bias"], ["img_emb.proj.weight"])
    assert torch.equal(model.blocks[2].ffn[0].weight, source.blocks[2].ffn[0].weight)
    assert torch.equal(model.action_head[0].weight, before)  # new modules keep their init
    torch.save(sd, "wan.pt")
    capsys.readouterr()
    train.main(TRAIN_SMALL + ["--steps", "1", "--lr", "1e-12", "--name", "init",
                              "--init-from", "wan.pt"])
    # A Wan file's backbone learned Wan2.2's VAE latents, not the stand-in's: said once.
    assert capsys.readouterr().out.count("latents come from the stand-in VAE, not from Wan2.2") == 1
    trained = _params("runs/init/ckpt.pt")
    torch.testing.assert_close(trained["blocks.2.ffn.0.weight"], sd["blocks.2.ffn.0.weight"])


def test_init_from_a_run_starts_from_its_backbone_and_its_vae_only(workdir, capsys):
    import train

    train.main(TRAIN_SMALL + ["--steps", "2", "--variant", "rgb", "--name", "video"])
    source = _params("runs/video/ckpt.pt")
    train.main(TRAIN_SMALL + ["--steps", "1", "--lr", "1e-12", "--variant", "naive",
                              "--name", "touch", "--init-from", "runs/video/ckpt.pt"])
    assert "stand-in VAE" not in capsys.readouterr().out  # a run's VAE is this run's
    train.main(TRAIN_SMALL + ["--steps", "1", "--lr", "1e-12", "--variant", "naive",
                              "--name", "scratch"])
    fresh, tuned = _params("runs/scratch/ckpt.pt"), _params("runs/touch/ckpt.pt")
    for key in ("blocks.1.self_attn.q.weight", "patch_embedding.weight", "head.head.weight"):
        torch.testing.assert_close(tuned[key], source[key])
    # The action and touch modules are not the backbone's: they keep this run's own init.
    torch.testing.assert_close(tuned["tactile_embedding.weight"], fresh["tactile_embedding.weight"])
    assert not torch.allclose(tuned["action_head.0.weight"], source["action_head.0.weight"])
    torch.testing.assert_close(tuned["action_head.0.weight"], fresh["action_head.0.weight"])

    ckpt = torch.load("runs/video/ckpt.pt", weights_only=False)
    key = next(k for k in ckpt["model"] if k.startswith("vae."))
    ckpt["model"][key] = ckpt["model"][key] + 1
    torch.save(ckpt, "other-vae.pt")
    err = _refused(train.main, TRAIN_SMALL + ["--steps", "1", "--variant", "naive", "--name",
                                              "refused", "--init-from", "other-vae.pt"], capsys)
    assert "--init-from other-vae.pt: its VAE is not this run's" in err
    assert not os.path.exists("runs/refused")


def test_policy_window_ends_now_and_keeps_the_past():
    from eval import WAMPolicy

    cfg = Config.preset("tiny")
    policy = WAMPolicy(TactileWAM(cfg).eval(), "insert the peg", execute=2)
    policy.reset(0)
    span = cfg.frames_per_block  # tiny: one frame per control step
    for now in range(12):
        frame = np.full((32, 64, 3), now, np.uint8)
        policy.obs.append({"rgb": frame, "tactile": frame, "state": np.zeros(8, np.float32)})
        block, ctx = policy.context()
        past = min(cfg.blocks - 1, now // span)
        assert block == past + 1
        assert ctx["video"].shape[1] == 1 + past * span
        steps = ctx["video"][0, :, 0, 0, 0].tolist()
        assert steps == list(range(now - past * span, now + 1))  # ends at the current frame
        assert ctx["tactile_prev"][0, 0, 0, 0] == max(steps[0] - span, 0)
    calls = []
    policy.reset(0)
    real = policy.take
    policy.take = lambda out, row, ctx: (calls.append(len(policy.obs) - 1),
                                         real(out, row, ctx))
    for now in range(8):
        policy({"rgb": frame, "tactile": frame, "state": np.zeros(8, np.float32)})
    assert calls == [0, 2, 4, 6]  # replans after each executed prefix of 2


def test_touch_ablations_show_the_model_the_first_touch_or_the_resting_gel():
    import envs
    from eval import WAMPolicy

    for task, holds in (("peg", True), ("lift", False)):  # the plug starts in hand, the box not
        obs, _ = tasks.make(task, rgb_size=(32, 64), tactile_size=(32, 64)).reset(seed=0)
        assert np.array_equal(obs["tactile"], envs.resting_tactile(32, 64)) != holds
    model = TactileWAM(Config.preset("tiny")).eval()
    frames = [np.full((32, 64, 3), t, np.uint8) for t in range(6)]
    seen, donor = {}, np.full((32, 64, 3), 9, np.uint8)
    for touch in ("observed", "frozen", "swapped", "rest"):
        policy = WAMPolicy(model, "insert the peg", touch=touch)
        policy.reset(0, donor if touch == "swapped" else None)
        for t, frame in enumerate(frames):
            policy.observe({"rgb": frames[0], "tactile": frame, "state": np.zeros(8, np.float32)})
        block, ctx = policy.context()
        seen[touch] = ctx["tactile"][0, :, :, 0, 0].tolist()  # (frames, channels)
    n = len(seen["observed"])
    assert seen["observed"] == [[t] * 3 for t in range(6 - n, 6)]  # the window ends now
    assert seen["frozen"] == [[0] * 3] * n
    assert seen["swapped"] == [[9] * 3] * n
    assert seen["rest"] == [envs.resting_tactile(32, 64)[0, 0].tolist()] * n
    with pytest.raises(ValueError, match="touch must be one of"):
        WAMPolicy(model, "insert the peg", touch="held")
    with pytest.raises(ValueError, match="held_touch"):
        WAMPolicy(model, "insert the peg", touch="swapped").reset(0)


def test_lockstep_evaluation_matches_one_trial_at_a_time():
    from eval import run_trials

    model = _perturb(TactileWAM(Config.preset("tiny")), scale=0.05).eval()
    one = run_trials("peg", "model", 4, False, model, execute=2, steps=2, parallel=1)
    many = run_trials("peg", "model", 4, False, model, execute=2, steps=2, parallel=3)
    assert one == many  # every field: outcome, steps, peak force, where the plug ended
    assert len({r["peak_force_n"] for r in one}) > 1 and any(abs(r["last_grip"]) < 1 for r in one)
    assert [r["seed"] for r in one] == [7_000_000 + i for i in range(4)]
    expert = [run_trials("peg", "expert", 5, False, parallel=n) for n in (1, 3)]
    assert expert[0] == expert[1] and len({r["steps"] for r in expert[0]}) > 1


def test_evaluation_workers_get_what_one_process_gets(tmp_path):
    """Trials dealt out to worker processes end as in one process: spawned workers here (this
    process has rendered, and a GL context does not survive a fork), forked ones from a fresh
    process, as in eval.py."""
    import subprocess
    import sys

    from eval import run_trials

    torch.manual_seed(0)
    model = _perturb(TactileWAM(Config.preset("tiny")), scale=0.05).eval()
    kwargs = {"execute": 2, "steps": 2, "parallel": 3}
    one = run_trials("peg", "model", 5, False, model, **kwargs)
    assert len({r["peak_force_n"] for r in one}) > 1 and any(abs(r["last_grip"]) < 1 for r in one)
    assert envs.Views._gl is not None
    video = str(tmp_path / "first.mp4")
    assert run_trials("peg", "model", 5, False, model, workers=2, video_path=video,
                      **kwargs) == one
    assert os.path.getsize(video) > 0 and os.path.getsize(video[:-4] + "-contact.png") > 0
    with pytest.raises(RuntimeError, match=r"worker \d failed"):
        run_trials("peg", "model", 2, False, None, workers=2)  # no model to plan with
    torch.save(model, tmp_path / "model.pt")
    script = ("import json, sys, torch, envs, eval\n"
              f"model = torch.load({str(tmp_path / 'model.pt')!r}, weights_only=False)\n"
              f"out = eval.run_trials('peg', 'model', 5, False, model, workers=2, **{kwargs!r})\n"
              "assert envs.Views._gl is None  # this process never rendered: forked workers\n"
              "print(json.dumps(out))")
    root = os.path.dirname(os.path.abspath(__file__))
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, timeout=300, cwd=root)
    assert json.loads(out.stdout.splitlines()[-1]) == one


def test_ten_trials_planned_together_get_what_each_gets_alone():
    """Batched evaluation is exact: ten trials in one call, with one- and two-block windows,
    get bit for bit the chunk each gets alone (the CPU's small-row GEMM kernels and oneDNN's
    convolutions would otherwise round by batch size)."""
    from eval import WAMPolicy, plan_together

    cfg = Config.preset("tiny")
    model = _perturb(TactileWAM(cfg), scale=0.05).eval()  # 0.3 would clamp every action to +-1
    batch = example_batch(cfg, batch_size=10)

    def policies():
        out = []
        for i in range(10):
            p = WAMPolicy(model, "insert the peg", execute=4)
            p.reset(200 + i)
            for s in range(1 + 5 * (i % 2)):
                img = batch["video"][i, min(s, cfg.frames - 1)].permute(1, 2, 0).numpy()
                state = np.full(8, 0.1 * i, np.float32)
                p.observe({"rgb": img, "tactile": img[::-1].copy(), "state": state})
            out.append(p)
        return out

    together, alone = policies(), policies()
    plan_together(together)
    for p in alone:
        plan_together([p])
    chunks = np.array([p.queue for p in together])
    assert (np.abs(chunks) < 1).mean() > 0.5  # the comparison is not of clamped values
    for a, b in zip(together, alone):
        assert len(a.queue) == 4
        assert all(np.array_equal(x, y) for x, y in zip(a.queue, b.queue))
        assert a.bias == b.bias


@pytest.mark.parametrize("wrapper, port", [("ddp", 29533), ("fsdp", 29534)])
def test_two_processes_match_one(workdir, wrapper, port):
    import subprocess
    import sys

    import train

    args = TRAIN_SMALL + ["--steps", "3", "--lr", "1e-4"]
    train.main(args + ["--name", "one"])
    root = os.path.dirname(os.path.abspath(__file__))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           f"--master_port={port}", os.path.join(root, "train.py"), *args, "--name", "two"]
    cmd += ["--fsdp"] if wrapper == "fsdp" else []
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": root}
    subprocess.run(cmd, check=True, env=env, timeout=300, capture_output=True)
    one, two = _params("runs/one/ckpt.pt"), _params("runs/two/ckpt.pt")
    for k in one:
        torch.testing.assert_close(one[k], two[k], atol=2e-6, rtol=1e-4, msg=k)

# ------------------------------------------------------------------ gymnasium, bad input, plots

SMALL = {"rgb_size": (16, 32), "tactile_size": (16, 32)}  # fast: check_env resets many times


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_check_env_passes_without_warnings(name):
    import warnings

    import gymnasium
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Gymnasium's checks warn rather than fail
        env = gymnasium.make(f"TactileWAM/{name}-v0", **SMALL)
        check_env(env.unwrapped)
    assert type(env.unwrapped) is envs.TactileEnv and type(tasks.make(name)) is envs.TactileEnv
    assert env.observation_space["rgb"].shape == (16, 32, 3)
    assert env.action_space.shape == (7,) and env.action_space.dtype == np.float32
    assert env.metadata["render_fps"] == envs.CONTROL_HZ
    env.reset(seed=0)
    assert env.render().shape == (16 + 16, 32, 3)


def test_gymnasium_make_replays_a_seed_bit_for_bit():
    import gymnasium

    def episode(env, seed):
        env.action_space.seed(0)
        out = [env.reset(seed=seed)]
        for _ in range(5):
            out.append(env.step(env.action_space.sample())[::4])  # (obs, info)
        return out

    make = functools.partial(gymnasium.make, "TactileWAM/search-v0", **SMALL)  # camera noise
    a, b, bare = episode(make(), 3), episode(make(), 3), episode(tasks.make("search", **SMALL), 3)
    for (oa, ia), (ob, ib), (oc, ic) in zip(a, b, bare):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
            np.testing.assert_array_equal(oa[k], oc[k])
        np.testing.assert_array_equal(ia["normal_force"], ib["normal_force"])
    assert not np.array_equal(a[-1][0]["rgb"], episode(make(), 4)[-1][0]["rgb"])
    env = gymnasium.make("TactileWAM/peg-v0", dim=True, max_steps=3, **SMALL)
    assert env.unwrapped.dim and env.unwrapped.max_steps == 3


def test_shared_gl_context_renders_what_mujocos_renderer_renders():
    import mujoco

    # Two peg envs interleaved share a scene and context; search changes its lights per
    # episode; one env renders at another size.
    made = [tasks.make("peg"), tasks.make("sort"), tasks.make("peg", rgb_size=(48, 96)),
            tasks.make("search")]
    for i, env in enumerate(made):
        env.reset(seed=i)
    references = [mujoco.Renderer(env.model, env.rgb_size[0], env.rgb_size[1] // 2)
                  for env in made]  # each its own context, made current
    rng = np.random.default_rng(0)
    for _ in range(4):
        for env, reference in zip(made, references):
            env.step(rng.uniform(-1, 1, 7))
            views = []
            for cam in ("front", "wrist"):
                reference.update_scene(env.data, camera=cam)
                views.append(reference.render())
            np.testing.assert_array_equal(env.render_rgb(noise=False), np.concatenate(views, 1))
    for reference in references:
        reference.close()


def test_search_expert_reads_no_edge_when_its_grasp_touched_nothing():
    # Executed-action noise can make the first grasp miss the box (seed 43's demos hit it).
    env = tasks.make("search", **SMALL)
    env.reset(seed=0)
    assert not (env.depth_maps() > 0).any()  # open fingers above the line: nothing touched
    assert env.task.imprint_offset(env) == 0.0


def test_bad_actions_name_what_was_expected_and_change_nothing():
    import gymnasium

    for env in (tasks.make("peg", **SMALL), gymnasium.make("TactileWAM/peg-v0", **SMALL)):
        env.reset(seed=0)
        qpos = env.unwrapped.data.qpos.copy()
        for action, message in ((np.array(list("abcdefg")), "dtype <U1"),
                                (np.ones(7, dtype=bool), "dtype bool"),
                                (np.zeros((7, 1)), r"shape \(7,\).*got \(7, 1\)"),
                                (np.full(7, np.nan), "NaN"),
                                ([0, 0, np.inf, 0, 0, 0, 0], "NaN or inf")):
            with pytest.raises(ValueError, match=message):
                env.step(action)
        assert env.unwrapped.t == 0 and np.array_equal(env.unwrapped.data.qpos, qpos)
        env.step(np.zeros(7, dtype=np.int64))  # integers are numbers too


def _npz_arrays(path):
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_interrupted_collection_resumes_to_the_same_files(tmp_path, monkeypatch):
    whole = tasks.collect("peg", 3, 0, str(tmp_path / "whole"))
    out = tmp_path / "cut"
    savez, calls = np.savez_compressed, []

    def killed_on_the_second(file, **arrays):
        calls.append(file)
        if len(calls) == 2:
            file.write(b"PK\x03\x04 half an episode")
            raise KeyboardInterrupt
        savez(file, **arrays)

    monkeypatch.setattr(np, "savez_compressed", killed_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        tasks.collect("peg", 3, 0, str(out))
    monkeypatch.undo()
    assert sorted(os.listdir(out)) == ["peg_00000.npz"]  # no half-written episode
    (out / "peg_00001.npz.tmp999").write_bytes(b"left by a SIGKILL")
    first = (out / "peg_00000.npz").stat().st_mtime_ns
    resumed = tasks.collect("peg", 3, 0, str(out))
    assert sorted(os.listdir(out)) == ["peg_00000.npz", "peg_00001.npz", "peg_00002.npz"]
    assert (out / "peg_00000.npz").stat().st_mtime_ns == first  # skipped, not redone
    for p, q in zip(whole, resumed):
        a, b = _npz_arrays(p), _npz_arrays(q)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_corrupt_demo_names_the_file_and_recollects_after_deleting(workdir):
    from data import demos

    eps = demos("peg", 2, 0, (32, 64))
    path = workdir / "data" / f"peg-v{envs.VERSION}-2ep-seed0-32x64" / "peg_00001.npz"
    data = path.read_bytes()
    for broken in (data[: len(data) // 2], b"not a zip file"):
        path.write_bytes(broken)
        with pytest.raises(ValueError, match="peg_00001.npz is truncated or corrupt.*delete it"):
            demos("peg", 2, 0, (32, 64))
    path.unlink()
    again = demos("peg", 2, 0, (32, 64))
    np.testing.assert_array_equal(again[1]["tactile"], eps[1]["tactile"])


def test_demo_of_another_task_or_size_is_refused(workdir):
    import shutil

    from data import demos

    demos("peg", 1, 0, (32, 64))
    v = envs.VERSION
    shutil.copytree(f"data/peg-v{v}-1ep-seed0-32x64", f"data/lift-v{v}-1ep-seed0-32x64")
    with pytest.raises(ValueError, match="peg_00000.npz is not of task 'lift'"):
        demos("lift", 1, 0, (32, 64))
    shutil.copytree(f"data/peg-v{v}-1ep-seed0-32x64", f"data/peg-v{v}-1ep-seed0-64x128")
    with pytest.raises(ValueError, match=r"rgb frames of \(32, 64\).*asks for \(64, 128\)"):
        demos("peg", 1, 0, (64, 128))


def _bad_numbers(flags, values):
    return [([flag, value], flag) for flag in flags for value in values]


# (argv, what the error line names); each is refused before anything is collected or written.
TRAIN_BAD = [
    *_bad_numbers(("--steps", "--episodes", "--batch-size", "--stop-after", "--ckpt-every",
                   "--log-every", "--threads"), ("0", "-3", "x", "2.5")),
    *_bad_numbers(("--seed", "--vae-steps"), ("-1", "x")),
    *_bad_numbers(("--lr",), ("0", "-1e-3", "x", "nan")),
    *_bad_numbers(("--vae-phi",), ("-1", "x")),
    (["--vae-steps", "0"], "--vae-steps N"),  # a random VAE, frozen
    (["--tasks", "peg,pge"], "unknown task 'pge'"), (["--tasks", "peg,"], "--tasks"),
    (["--variant", "nope"], "unknown variant 'nope'"), (["--dtype", "half"], "--dtype"),
    (["--device", "tpu"], "--device"), (["--tiny", "--full"], "--full"),
    (["--vae", "missing.pt"], "--vae"), (["--init-from", "missing.pt"], "--init-from"),
    (["--set", "nope=1"], "--set"), (["--set", "dim"], "--set"),
    (["--set", "lambda_tactile=abc"], "lambda_tactile=abc: expected float"),
    (["--set", "dim=abc"], "dim=abc: expected int (the default is 3072), got 'abc'"),
    (["--set", "image_size=5"], "expected tuple of 2 ints"), (["--set", "heads=True"], "--set"),
    (["--set", "variant=rgb"], "set by --variant"),
    (["--set", "execute=99"], "--set: execute=99: execute must be in 1..4"),  # Config's check
    (["--name", "cut", "--resume"], "checkpoint runs/cut/ckpt.pt is truncated or corrupt"),
    (["--init-from", "cut.pt"], "cut.pt is truncated or corrupt"),
]


def _refused(command, argv, capsys) -> str:
    """command(argv) answers as argparse does a bad flag: exit status 2; returns its stderr's
    error line."""
    capsys.readouterr()  # what earlier commands wrote
    with pytest.raises(SystemExit) as exit:
        command(argv)
    err = capsys.readouterr().err
    assert exit.value.code == 2, (argv, err)
    assert err.startswith("usage:") and len(err.splitlines()[-1]) < 1000, (argv, err)
    return err.splitlines()[-1]


def test_train_refuses_bad_flags_before_any_work(workdir, capsys):
    import train

    os.makedirs("runs/cut")
    for path in ("runs/cut/ckpt.pt", "cut.pt"):
        with open(path, "wb") as f:
            f.write(b"half a checkpoint")
    for argv, names in TRAIN_BAD:
        assert names in _refused(train.setup, ["--tiny", *argv], capsys), argv
    assert sorted(os.listdir()) == ["cut.pt", "runs"] and os.listdir("runs") == ["cut"]
    assert train.config_overrides(["lambda_proxy=1", "image_size=(64, 128)", "attention=flex"]) \
        == {"lambda_proxy": 1.0, "image_size": (64, 128), "attention": "flex"}
    with pytest.raises(ValueError, match="execute must be in 1..4"):  # a library caller's
        Config.preset("tiny", **train.config_overrides(["execute=99"]))


def test_eval_refuses_bad_flags_before_any_trial(workdir, capsys):
    import eval as evaluate
    import train

    cfg = Config.preset("tiny")
    ckpt = {"model": TactileWAM(cfg).state_dict(), "config": dataclasses.asdict(cfg),
            "tasks": ["peg"], "train_seeds": [evaluate.EVAL_SEED_BASE + 3], "step": 1}
    train.save_atomic(ckpt, "runs/peg/ckpt.pt")
    with open("cut.pt", "wb") as f:
        f.write(b"half a checkpoint")
    peg = ["--ckpt", "runs/peg/ckpt.pt"]
    table = [
        *_bad_numbers(("--trials", "--execute", "--steps", "--parallel", "--workers"),
                      ("0", "-3", "x", "2.5")),
        *_bad_numbers(("--noise-scale",), ("-1", "x", "nan")),
        (["--task", "pge"], "unknown task 'pge'"), (["--policy", "nope"], "--policy"),
        (["--weights", "best"], "--weights"), (["--touch", "none"], "--touch"),
        (["--policy", "expert", "--touch", "rest"], "--touch"),
        (["--ckpt", "missing.pt"], "--ckpt: no such file or folder: 'missing.pt'"),
        (["--ckpt", "cut.pt"], "checkpoint cut.pt is truncated or corrupt"),
        ([*peg, "--validation", "--execute", "99"], "--execute: expected an integer in [1, 4]"),
        ([*peg, "--task", "lift"], "trained on ['peg'], not on 'lift'"),
        ([*peg, "--trials", "4"], f"seeds [{evaluate.EVAL_SEED_BASE + 3}] were used for"),
    ]
    for argv, names in table:
        assert names in _refused(evaluate.main, argv, capsys), argv
    assert sorted(os.listdir()) == ["cut.pt", "runs"] and os.listdir("runs") == ["peg"]
    assert os.listdir("runs/peg") == ["ckpt.pt"]


def test_plots_refuses_bad_flags(workdir, capsys):
    import plots

    for argv, names in (([], "figure"), (["bars"], "figure"), (["mask", "--preset", "huge"],
                        "unknown preset 'huge'"), (["mask", "--variant", "x"], "--variant")):
        assert names in _refused(plots.main, argv, capsys), argv
    assert not os.listdir()


def test_a_run_stopped_before_its_first_checkpoint_is_not_taken_for_one(workdir, monkeypatch):
    import eval as evaluate
    import train

    def stopped(*args):
        if args[-1] >= 0.5:  # the third of four steps
            raise KeyboardInterrupt
        return draw_step(*args)

    draw_step = train.draw_step
    monkeypatch.setattr(train, "draw_step", stopped)
    with pytest.raises(KeyboardInterrupt):
        train.main(TRAIN_SMALL + ["--steps", "4", "--name", "cut"])
    assert os.listdir("runs/cut") == ["log.jsonl"]  # two rows, no checkpoint
    assert evaluate.newest_checkpoint("peg") is None
    monkeypatch.setattr(train, "draw_step", draw_step)
    assert train.setup(TRAIN_SMALL + ["--name", "cut", "--resume"])[2] is None
    train.main(TRAIN_SMALL + ["--steps", "1", "--name", "cut", "--resume"])  # from step 0
    assert [json.loads(line)["step"] for line in open("runs/cut/log.jsonl")] == [1]
    assert evaluate.newest_checkpoint("peg") == os.path.join("runs", "cut", "ckpt.pt")


def test_eval_refuses_a_checkpoint_of_another_task(workdir, capsys):
    import eval as evaluate
    import train

    train.save_atomic({"model": {}, "config": {}, "tasks": ["peg", "sort"]}, "runs/x/ckpt.pt")
    err = _refused(evaluate.main, ["--task", "lift", "--ckpt", "runs/x/ckpt.pt"], capsys)
    assert "trained on ['peg', 'sort'], not on 'lift'" in err
    assert os.listdir("runs/x") == ["ckpt.pt"]


BENCH_BAD_FLAGS = [(flag, value) for flag in ("--repeats", "--threads", "--batch-size", "--steps",
                                                "--episodes", "--seeds")
                   for value in ("0", "-3", "x")] + [
    ("--tasks", "nope"), ("--tasks", "peg,nope"), ("--tasks", "peg,,lift"),
    ("--latents", "runs/missing-{task}/ckpt.pt")]


@pytest.mark.parametrize("flag, value", BENCH_BAD_FLAGS)
def test_bench_refuses_bad_flags_while_parsing(flag, value, capsys):
    import bench

    with pytest.raises(SystemExit) as stop:
        bench.main(["certificate", flag, value])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage:") and f"error: argument {flag}: " in err.splitlines()[-1], err


def test_bench_gpu_without_cuda_says_it_needs_one(monkeypatch, capsys):
    import bench

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(SystemExit) as stop:
        bench.main(["gpu"])
    assert stop.value.code == 2 and "needs a CUDA device" in capsys.readouterr().err


def _png(path):
    import cv2

    img = cv2.imread(str(path))
    assert img is not None and img.std() > 0, path  # a readable, non-blank PNG
    return img


def test_loss_curves_have_a_log_axis_and_a_line_per_term(tmp_path):
    import plots

    history = [{"step": s, "loss": 1 / s, "video": 0.5 / s, "tactile": 0.0, "action": 0.2 / s,
                "proxy": 1e-8, "lr": 1e-3} for s in range(10, 110, 10)]
    fig = plots.loss_curves(history, str(tmp_path / "a.png"))
    ax = fig.axes[0]
    assert ax.get_yscale() == "log" and ax.get_xlabel() == "step"
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"loss", "video", "action", "proxy"}  # an all-zero term has no line
    np.testing.assert_array_equal(lines["video"].get_xdata(), range(10, 110, 10))
    np.testing.assert_allclose(lines["video"].get_ydata(), [r["video"] for r in history])
    assert _png(tmp_path / "a.png").shape == (480, 800, 3)


def test_contact_timeline_draws_what_was_recorded(tmp_path):
    import plots

    records = [{"t": t, "normal_force": np.array([t, 2.0 * t]), "slip": np.array([0.0, 0.1]),
                "phi_obs": np.full(6, 0.5), "phi_pred": np.ones(6) if t % 2 else None,
                "bias": None} for t in range(6)]
    fig = plots.contact_timeline(records, str(tmp_path / "c.png"), "peg")
    force, slip, phi, bias = fig.axes
    np.testing.assert_array_equal(force.get_lines()[1].get_ydata(), 2.0 * np.arange(6))
    pred = {line.get_label(): line.get_ydata() for line in phi.get_lines()}["predicted"]
    np.testing.assert_allclose(pred[1::2], np.sqrt(6))
    assert np.isnan(pred[::2]).all()  # no prediction at these steps: a gap, not a zero
    assert not bias.get_lines() and "not recorded" in bias.texts[0].get_text()
    _png(tmp_path / "c.png")


def test_results_bars_show_wilson_intervals(tmp_path):
    import plots
    from plots import wilson

    rows = [{"label": "full", "successes": 18, "trials": 50, "group": "peg"},
            {"label": "rgb", "successes": 50, "trials": 50, "group": "peg"},
            {"label": "full", "successes": 0, "trials": 20, "group": "sort"}]
    fig = plots.results_bars(rows, str(tmp_path / "r.png"), "ablation")
    ax = fig.axes[0]
    from matplotlib.container import BarContainer, ErrorbarContainer

    bars = next(c for c in ax.containers if isinstance(c, BarContainer))
    errors = next(c for c in ax.containers if isinstance(c, ErrorbarContainer))
    assert [b.get_height() for b in bars] == [0.36, 1.0, 0.0]
    for segment, r in zip(errors.lines[2][0].get_segments(), rows):
        np.testing.assert_allclose(segment[:, 1], wilson(r["successes"], r["trials"]))
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["peg", "sort"]
    _png(tmp_path / "r.png")


def test_eval_of_the_expert_writes_a_contact_timeline(workdir):
    import eval as evaluate

    assert evaluate.main(["--task", "peg", "--policy", "expert", "--trials", "1"]) == 0
    _png(workdir / "runs" / "rollout-peg-expert-contact.png")
    assert _png(workdir / "runs" / "rollout-peg-expert-frame.png").shape == (128, 512, 3)  # 1 row


def test_attention_mask_figure_marks_the_cells_of_the_touch_bias(workdir):
    import plots

    with torch.device("meta"):
        model, naive = (TactileWAM(Config.preset("tiny", variant=v)) for v in ("full", "naive"))
    cells = plots.attention_cells(model)
    ones = torch.ones(1, model.cfg.blocks)
    bias = (attn.logit_mask(model.layout, model.allowed, ones) - attn.logit_mask(
        model.layout, model.allowed)).nan_to_num()[0, 0]  # -inf - -inf where masked
    assert cells["biased"].any() and np.array_equal(cells["biased"], (bias != 0).numpy())
    assert np.array_equal(cells["allowed"], model.allowed.numpy())
    assert (cells["allowed"] | ~cells["biased"]).all()  # the bias lands on readable logits
    runs = model.layout.runs
    assert [s for _, s in cells["runs"]] == [s for *_, s in runs]  # every token labelled
    assert all(label.endswith(attn.GROUP_NAMES[g]) for (label, _), (g, *_) in
               zip(cells["runs"], runs))
    assert not plots.attention_cells(naive)["biased"].any()  # a variant without the bias
    assert plots.main(["mask"]) == os.path.join("results", "attention-mask-tiny.png")
    _png(workdir / "results" / "attention-mask-tiny.png")


def test_the_blind_policy_is_the_expert_with_the_nominal_grasp():
    """`--policy blind` misses the socket on the first evaluation seed, where the expert, which
    knows where the plug sits on the pads, inserts it."""
    from eval import run_trials

    assert [[t["success"] for t in run_trials("peg", policy, 1, False)]
            for policy in ("expert", "blind")] == [[True], [False]]


def test_paired_bootstrap_resamples_training_seeds_then_their_trials():
    import reproduce

    rng = np.random.default_rng(0)
    a = {s: rng.random(50) < 0.6 for s in (1, 2, 3)}
    assert reproduce.paired_bootstrap(a, a) == {"diff": 0.0, "lo": 0.0, "hi": 0.0,
                                                "seeds": [1, 2, 3], "trials": 50}  # paired
    wins, losses = {s: np.ones(50, bool) for s in a}, {s: np.zeros(50, bool) for s in a}
    res = reproduce.paired_bootstrap(wins, losses)
    assert (res["diff"], res["lo"], res["hi"]) == (1.0, 1.0, 1.0)  # +100 points, no spread
    # Seed 1 wins every trial, seed 2 ties every one: no spread within a seed, so all of the
    # interval comes from drawing the seeds: both 2 (a quarter of draws), 1 and 2, or both 1.
    res = reproduce.paired_bootstrap({1: wins[1], 2: wins[2]}, {1: losses[1], 2: wins[2]})
    assert (res["diff"], res["lo"], res["hi"]) == (0.5, 0.0, 1.0)
    half = {1: np.arange(50) % 2 == 0}  # one seed: the interval comes from its trials
    res = reproduce.paired_bootstrap(half, {1: losses[1]})
    assert res["lo"] < res["diff"] == 0.5 < res["hi"]
    assert reproduce.paired_bootstrap(half, {1: losses[1]}) == res  # a fixed bootstrap seed
    assert reproduce.paired_bootstrap(a, {7: a[1]}) is None  # no common training seed


def test_reproduce_small_mode_runs_reports_and_resumes(workdir):
    """The sweep's CI mode: one task, rgb and full, a few steps; a rerun skips finished runs."""
    import reproduce
    import train

    args = ["--small", "--results", "res", "--report-to", "RESULTS.md"]
    assert reproduce.main(args) == 0
    records = {r["variant"]: r for r in reproduce.load_records("res")}
    assert sorted(records) == ["full", "rgb"]
    for r in records.values():
        assert len(r["eval"]) == 2 and len(r["validation"]) == 1 and r["steps"] == 3
    assert records["full"]["commit"] == reproduce.code_commit()
    text = (workdir / "RESULTS.md").read_text()
    assert "Left out (2): peg-full-s42 (" in text  # this commit is none of SAME_LOSSES
    default = {**train.TRAIN_DEFAULTS["tiny"], "set": []}
    for r in records.values():  # stand in for records of a commit and recipe that count
        with open(reproduce.record_path("peg", r["variant"], 42, "res"), "w") as f:
            json.dump(r | {"commit": reproduce.SAME_LOSSES[-1], "recipe": default}, f)
    text = reproduce.report("res", "RESULTS.md")
    j, k = sum(records["rgb"]["eval"]), sum(records["full"]["eval"])
    assert (f"| peg | {j} / - / - of 2 ({j} / 2) | - / - / - | - / - / - | "
            f"{k} / - / - of 2 ({k} / 2) |") in text
    assert "| full - rgb | peg | 42 | 2 |" in text and "Left out (0): none." in text
    assert "VideoClean agreement on `peg`" in text and "| full | rgb |" in text
    assert "Pixel-contact misalignment: 40 consecutive frame pairs" in text
    _png(workdir / "res" / "success.png")
    _png(workdir / "res" / "misalignment.png")
    stamp = os.path.getmtime("res/runs/peg-full-s42.json")
    assert reproduce.main(args) == 0
    assert os.path.getmtime("res/runs/peg-full-s42.json") == stamp

    # Closed-loop touch ablations of the touch run: one evaluation each, kept and reused.
    assert reproduce.main(["touch-ablation", *args, "--out", "ablation.md"]) == 0
    for touch in reproduce.TOUCH_ABLATIONS:
        with open(reproduce.ablation_path("peg", "full", 42, touch, "res")) as f:
            done = json.load(f)
        assert done["touch"] == touch and done["trials"] == 2
    (row,) = [x for x in (workdir / "ablation.md").read_text().splitlines() if "| peg |" in x]
    assert row.startswith(f"| peg | full | 42 | {k} of 2 | ")
    stamp = os.path.getmtime(reproduce.ablation_path("peg", "full", 42, "rest", "res"))
    assert reproduce.main(["touch-ablation", *args]) == 0
    assert os.path.getmtime(reproduce.ablation_path("peg", "full", 42, "rest", "res")) == stamp
    assert row in reproduce.report("res", "RESULTS.md").splitlines()  # the report has them too

    # The latent certificate on the small run's checkpoint.
    import bench

    ckpt = "runs/rep-peg-full-s42-small/ckpt.pt"
    feats, *_ = bench.blind_rollouts("peg", 2, max_steps=2)
    env = tasks.make("peg")
    latents = bench.latent_features(feats, ckpt, env)
    from train import load_checkpoint, model_from_checkpoint

    model = model_from_checkpoint(load_checkpoint(ckpt), "raw")
    frame = torch.from_numpy(env.reset(seed=bench.CERT_SEED + 1)[0]["tactile"])
    z, _ = model.encode(frame.permute(2, 0, 1)[None, None], model.cfg.tactile_size)
    assert latents["touch latent"].shape == (3, 2, z.numel())
    np.testing.assert_allclose(latents["touch latent"][0, 1], z.flatten(), rtol=1e-5, atol=1e-6)


def _record(root, task, variant, seed, ok, validation, commit="d446dc6", **recipe):
    """A run record of reproduce.py's format, as far as the report reads it."""
    import reproduce
    import train

    os.makedirs(os.path.join(root, "runs"), exist_ok=True)
    with open(reproduce.record_path(task, variant, seed, root), "w") as f:
        json.dump({"task": task, "variant": variant, "seed": seed, "commit": commit,
                   "recipe": {**train.TRAIN_DEFAULTS["tiny"], "set": [], **recipe},
                   "eval": [bool(x) for x in ok], "validation": [bool(x) for x in validation]}, f)


def test_report_keeps_the_control_task_out_of_the_suite(workdir):
    """The suite answers 'does touch help where it is needed': per training seed it sums the
    ladder's tasks that need touch; the control task (pick) keeps its own rows, marked."""
    import reproduce

    rng = np.random.default_rng(0)
    touch = [t for t in reproduce.LADDER if tasks.TASKS[t].needs_touch]
    for task in [*touch, "pick"]:
        for variant in ("rgb", "full"):
            for seed in (42, 43):
                _record("res", task, variant, seed, rng.random(20) < 0.5, [True])
    text = reproduce.report("res", "RESULTS.md")
    records = [r for r in reproduce.load_records("res") if r["task"] != "pick"]
    suite = next(line for line in text.splitlines() if line.startswith("| **suite** |"))
    for v in ("rgb", "full"):
        k = [sum(sum(r["eval"]) for r in records if (r["variant"], r["seed"]) == (v, s))
             for s in (42, 43)]
        assert f"| {k[0]} / {k[1]} / - of 80 ({sum(k)} / 160) |" in suite
    assert "| pick (control) | " in text and "| full - rgb | pick (control) | 42, 43 | 20 |" in text
    assert "| full - rgb | suite | 42, 43 | 80 |" in text  # the four tasks' trials, not pick's


def test_report_is_the_same_bytes_from_any_clone_and_counts_only_same_losses(workdir,
                                                                            monkeypatch):
    """Two copies of a results folder (two clones) write byte-identical reports. A cell shows
    each training seed's successes ('-': not trained), then their sum; a record of code whose
    losses differ from today's, or of uncommitted code, is left out and named."""
    import shutil

    import reproduce

    ok = lambda *wins: [i in wins for i in range(4)]
    _record("a/results", "peg", "rgb", 42, ok(0), ok(0, 1))
    _record("a/results", "peg", "rgb", 44, ok(0, 1, 2), ok())
    _record("a/results", "peg", "full", 42, ok(0, 1, 2, 3), ok(1))
    _record("a/results", "peg", "full", 44, ok(1, 2), ok(0, 1, 2))
    _record("a/results", "peg", "full", 43, ok(0), ok(), commit="50adc71")  # other losses
    _record("a/results", "lift", "rgb", 43, ok(0), ok(), commit="d446dc6+dirty")
    _record("a/results", "lift", "rgb", 44, ok(0), ok(), steps=12000)  # another recipe
    _record("a/results", "usb", "rgb", 42, ok(), np.arange(50) < 2)
    _record("a/results", "usb", "full", 42, ok(1), np.arange(50) < 3)
    shutil.copytree("a", "b")
    texts = []
    for clone in ("a", "b"):
        monkeypatch.chdir(workdir / clone)
        reproduce.report("results", "RESULTS.md")
        texts.append((workdir / clone / "RESULTS.md").read_bytes())
    assert texts[0] == texts[1]
    lines = texts[0].decode().splitlines()
    assert ("Left out (3): lift-rgb-s43 (d446dc6+dirty: uncommitted code), lift-rgb-s44 (not "
            "the default recipe), peg-full-s43 (50adc71: not in SAME_LOSSES).") in lines
    evaluation, validation = [line for line in lines if line.startswith("| peg |")][:2]
    assert evaluation.startswith("| peg | 1 / - / 3 of 4 (4 / 8) | - / - / - | - / - / - | "
                                 "4 / - / 2 of 4 (6 / 8) |")
    assert validation.startswith("| peg | 2 / - / 0 of 4 (2 / 8) | - / - / - | - / - / - | "
                                 "1 / - / 3 of 4 (4 / 8) |")
    assert all(line.startswith("| lift | - / - / - |") for line in lines if "| lift |" in line)
    # Paired trial by trial: (0 + 1 + 1 + 1) + (-1 + 0 + 0 + 0) = 2 of 8: +25 points.
    assert any(line.startswith("| full - rgb | peg | 42, 44 | 4 | +25.0 | ") for line in lines)
    assert "| usb | rgb | 2 of 50 | 0 of 4 | no |" in lines  # 4 % of 50
    assert "| usb | full | 3 of 50 | 1 of 4 | yes |" in lines  # 6 %
    assert "| power | full | - | - | - |" in lines


def test_touch_ablation_runs_only_rest_where_episodes_start_without_contact(workdir,
                                                                             monkeypatch):
    """On lift every episode starts with the gripper open above the box, so its first touch is
    the resting gel: frozen and swapped would show the rest frames again, and are not run."""
    import eval as evaluation
    import reproduce

    asked = []
    def fake_main(argv):
        touch, out = argv[argv.index("--touch") + 1], argv[argv.index("--out") + 1]
        asked.append(touch)
        with open(out, "w") as f:
            json.dump({"results": [{"success": touch == "rest"}] * 3}, f)
    monkeypatch.setattr(evaluation, "main", fake_main)
    os.makedirs("res/runs")
    open("ckpt.pt", "w").close()
    for variant in ("rgb", "naive"):  # rgb has no touch to ablate
        with open(reproduce.record_path("lift", variant, 42, root="res"), "w") as f:
            json.dump({"task": "lift", "variant": variant, "seed": 42, "ckpt": "ckpt.pt",
                       "eval": [False, True, False]}, f)
    opts = reproduce.options(["touch-ablation", "--results", "res", "--trials", "3"])
    res = reproduce.touch_ablation(opts)
    assert asked == ["rest"] and list(res) == [("lift", "naive")]
    (row,) = reproduce.touch_ablation_lines(res)[2:]
    assert row.startswith("| lift | naive | 42 | 1 of 3 | = rest | = rest | 3 (+66.7, ")
    res = reproduce.touch_ablation(opts)  # written already: paired with the record, not rerun
    assert res["lift", "naive"]["observed"][42].tolist() == [False, True, False]
    assert len(asked) == 1

    # Where the first touch is a grasp, --ablations picks which run; the rest show as not run.
    with open(reproduce.record_path("peg", "naive", 42, root="res"), "w") as f:
        json.dump({"task": "peg", "variant": "naive", "seed": 42, "ckpt": "ckpt.pt",
                   "eval": [True] * 3}, f)
    opts = reproduce.options(["touch-ablation", "--results", "res", "--trials", "3",
                              "--tasks", "peg", "--ablations", "swapped,frozen"])
    assert opts.ablations == ["frozen", "swapped"]
    row = reproduce.touch_ablation_lines(reproduce.touch_ablation(opts))[2]
    assert asked[1:] == ["frozen", "swapped"] and row.endswith(" | not run |")
    with pytest.raises(SystemExit):
        reproduce.options(["touch-ablation", "--ablations", "held"])


def test_report_from_the_tracked_records_alone_is_the_committed_one(workdir):
    """Every figure of a RESULTS.md comes from the records under results/: a copy of them alone
    (no runs/, as in a fresh clone) writes the committed report again, byte for byte."""
    import shutil

    import reproduce

    here = os.path.dirname(os.path.abspath(__file__))
    shutil.copytree(os.path.join(here, "results"), "results",
                    ignore=shutil.ignore_patterns("*.png"))
    with open(os.path.join(here, "RESULTS.md")) as f:
        assert reproduce.report("results", "RESULTS.md") == f.read()


def test_agreement_is_rewritten_when_the_ladder_grows(workdir, monkeypatch):
    """A later call that finishes naive and videoclean (say `--variants naive,videoclean`)
    rewrites an agreement that scored rgb and full only; a complete one is left alone."""
    import reproduce

    calls = []
    def fake_agreement(task, seed, windows, suffix="", variants=()):
        calls.append(tuple(variants))
        return {"task": task, "seed": seed, "scores": {f"{v} vs rgb": {} for v in variants
                                                       if v != "rgb"}}
    monkeypatch.setattr(reproduce, "agreement", fake_agreement)
    os.makedirs("res/runs")
    with open("res/agreement-peg-s42.json", "w") as f:
        json.dump({"scores": {"full vs rgb": {}, "full vs truth": {}}}, f)
    for v in ("rgb", "full", "naive", "videoclean"):
        open(reproduce.record_path("peg", v, 42, root="res"), "w").close()
        os.makedirs(f"runs/rep-peg-{v}-s42")
        open(f"runs/rep-peg-{v}-s42/ckpt.pt", "w").close()
    opts = reproduce.options(["--seeds", "42", "--variants", "naive,videoclean", "--results",
                              "res", "--windows", "3"])
    reproduce.agreements(["peg"], opts)
    assert calls == [("rgb", "naive", "videoclean", "full")]
    with open("res/agreement-peg-s42.json") as f:
        assert reproduce.agreement_models(json.load(f)) == {"rgb", "full", "naive", "videoclean"}
    reproduce.agreements(["peg"], opts)
    assert len(calls) == 1  # complete now: not recomputed


def test_reproduce_refuses_bad_flags_before_any_work(workdir, capsys):
    """Each bad value gets argparse's answer at parse time: the usage, one line naming the flag
    and the value, exit status 2."""
    import reproduce

    counts = ("--workers", "--trials", "--val-trials", "--frame-pairs", "--windows")
    bad = [(flag, value) for flag in counts for value in ("0", "-3", "two")]
    bad += [("--budget-min", "-1"), ("--budget-min", "soon"), ("--seeds", "-1"),
            ("--seeds", "x"), ("--seeds", "42,,43"), ("--tasks", "nope"),
            ("--variants", "camera_first"), ("--ablations", "held")]
    for flag, value in bad:
        with pytest.raises(SystemExit) as stop:
            reproduce.options([flag, value])
        err = capsys.readouterr().err
        assert stop.value.code == 2 and err.startswith("usage:"), (flag, value)
        (line,) = [x for x in err.splitlines() if "error:" in x]
        assert f"error: argument {flag}: " in line and repr(value) in line, line
    opts = reproduce.options(["--budget-min", "0", "--seeds", "0,43", "--tasks", "usb,peg",
                              "--variants", "rgb,full"])
    assert (opts.budget_min, opts.seeds, opts.tasks) == (0, [0, 43], ["usb", "peg"])
    assert opts.variants == ["rgb", "full"]


def test_reproduce_plan_puts_whole_ladders_first():
    """A training seed at a time, the headline pair first, a variant at a time over the tasks
    (insertion first), and only the ladder's cells."""
    import reproduce

    runs = reproduce.plan(["pick", "lift", "peg"], reproduce.VARIANT_ORDER, [42, 43])
    first = [("peg", "rgb", 42), ("lift", "rgb", 42), ("pick", "rgb", 42),
             ("peg", "full", 42), ("lift", "full", 42), ("pick", "full", 42)]
    assert len(runs) == 2 * 12 and runs[:6] == first
    assert runs[6:12] == [("peg", "naive", 42), ("lift", "naive", 42), ("peg", "videoclean", 42),
                          ("lift", "videoclean", 42), ("peg", "force_only", 42),
                          ("peg", "bias_only", 42)]
    assert runs[12:] == [(t, v, 43) for t, v, _ in runs[:12]]
    assert all(v in reproduce.LADDER[t] for t, v, _ in runs)


RUNAWAY_N = 200.0  # a pad force above this at a control step is a runaway contact


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_random_actions_give_no_nan_warning_runaway_or_stray_observation(name):
    """The soak that bench.py's `random` ran until dfa10b9: 20 episodes of random actions."""
    env, rng, peak = tasks.make(name), np.random.default_rng(0), 0.0
    for seed in range(20):
        env.reset(seed=seed)
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 7))
            peak = max(peak, float(info["normal_force"].max()))
            assert np.isfinite(env.data.qpos).all() and np.isfinite(obs["state"]).all(), seed
            assert obs in env.observation_space, seed
            done = term or trunc
        assert not sum(w.number for w in env.data.warning), seed  # reset clears the counters
    env.close()
    assert 0 < peak < RUNAWAY_N


@pytest.mark.parametrize("name", sorted(tasks.TASKS))
def test_episodes_leave_a_learned_policy_time(name):
    """The expert succeeds with a third of the time limit to spare: a learned policy is a few
    steps slower, and sort's first 60-step limit (the expert took 56-58) failed every model."""
    import bench

    env = tasks.make(name)
    for seed in range(3):
        success, steps, _ = bench.rollout(env, seed)
        assert success and steps <= env.max_steps / 1.3, (seed, steps, env.max_steps)


def test_windows_frame_valid_is_what_each_batch_says():
    from data import Windows, fit_normalization

    cfg = Config.preset("tiny")
    rng = np.random.default_rng(0)

    def episode(n):
        return {"rgb": rng.integers(0, 255, (n, 32, 64, 3), dtype=np.uint8),
                "tactile": rng.integers(0, 255, (n, 32, 64, 3), dtype=np.uint8),
                "action": rng.normal(size=(n, cfg.action_dim)).astype(np.float32),
                "action_mask": np.ones(cfg.action_dim, bool),
                "state_mask": np.ones(cfg.action_dim, bool),
                "state": rng.normal(size=(n, cfg.action_dim)).astype(np.float32),
                "instruction": "insert the peg"}
    episodes = [episode(5), episode(12)]
    stats = fit_normalization(episodes)
    data = Windows(episodes, cfg, stats, cfg.text_len)
    valid = data.frame_valid()
    assert valid.shape == (len(data), cfg.frames) and not valid.all() and valid.any()
    assert torch.equal(valid, data.batch(range(len(data)))["frame_valid"])
