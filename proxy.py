"""The touch-aware proxy Phi (paper Sec. 4.4, App. B) and what is built from it.

Phi maps two tactile mosaics to a six-number summary of the deformation between them,
[ux_L, uy_L, div_L, ux_R, uy_R, div_R]. It has no parameters and is differentiable, so it serves
twice: on observed frames it drives the touch-aware attention bias (detached), and on frames
decoded from predicted tactile latents it is supervised against the ground truth (proxy loss).
"""

import torch
import torch.nn.functional as F


def grey(img: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) RGB in [0, 1] -> (..., H, W) luminance (App. B's weights)."""
    r, g, b = img.unbind(dim=-3)
    return 0.299 * r + 0.587 * g + 0.114 * b


def _ddx(img: torch.Tensor) -> torch.Tensor:
    """Centred difference 0.5 * (I[x+1] - I[x-1]) with one pixel of zero padding: (..., H, W)."""
    padded = F.pad(img, (1, 1))
    return 0.5 * (padded[..., 2:] - padded[..., :-2])


def _ddy(img: torch.Tensor) -> torch.Tensor:
    return _ddx(img.transpose(-1, -2)).transpose(-1, -2)


def _phi_sensor(prev: torch.Tensor, cur: torch.Tensor, eps: float) -> torch.Tensor:
    """One sensor, grey frames (..., H, W) -> (..., 3) = [<u_x>, <u_y>, <div u>]."""
    d_i = cur - prev
    g_x, g_y = _ddx(cur), _ddy(cur)
    norm = torch.sqrt(g_x**2 + g_y**2 + eps)
    u_x, u_y = d_i * g_x / norm, d_i * g_y / norm  # eq:appendix_deformation_field
    div = _ddx(u_x) + _ddy(u_y)
    # eq:appendix_single_sensor_proxy
    return torch.stack([u_x.mean((-2, -1)), u_y.mean((-2, -1)), div.mean((-2, -1))], dim=-1)


def phi(prev: torch.Tensor, cur: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Phi on tactile mosaics (..., 3, H, W) in [0, 1] -> (..., 6) in eq:appendix_proxy_order;
    each sensor is differentiated on its own half, so the seam between them adds nothing."""
    if prev.shape != cur.shape or cur.shape[-3] != 3:
        raise ValueError(f"phi expects two (..., 3, H, W) mosaics, got {prev.shape=} {cur.shape=}")
    half = cur.shape[-1] // 2
    i_prev, i_cur = grey(prev), grey(cur)
    left = _phi_sensor(i_prev[..., :half], i_cur[..., :half], eps)
    right = _phi_sensor(i_prev[..., half:], i_cur[..., half:], eps)
    return torch.cat([left, right], dim=-1)


def transition_proxy(frames: torch.Tensor, blocks: int) -> torch.Tensor:
    """eq:appendix_proxy_sequence: frames (B, 1 + C n, 3, H, W) -> F* (B, C, n, 6), column
    c - 1 holding block c's Phi(I_{u_c}, I_{u_c + 1}), ..., Phi(I_{u_c + n - 1}, I_{u_c + n})
    with u_c = (c - 1) n (the README's indexing)."""
    f = phi(frames[:, :-1], frames[:, 1:])  # (B, blocks * n, 6)
    return f.unflatten(1, (blocks, -1))


def predicted_proxy(vae, zt: torch.Tensor, x0_hat: torch.Tensor, blocks: int,
                    latents_per_block: int) -> torch.Tensor:
    """eq:predicted_proxy: Phi over touch decoded by the frozen `vae` -> (B, C, n, 6).

    zt: observed tactile latents (B, z, 1 + C L, h, w); x0_hat: the predicted clean future
    (B, z, C L, h, w). Block c is decoded after the observed latents of blocks < c, so its
    first transition starts at the (decoded) observed anchor I_{u_c}, as teacher forcing
    conditions it. The observed past is decoded once without gradient; every block's
    prediction then continues from its anchor's context in one batched call (rows (c - 1) B + b).
    """
    lpb, n, b = latents_per_block, 4 * latents_per_block, zt.shape[0]
    with torch.no_grad():
        observed, context = vae.decode_with_context(zt[:, :, :1 + (blocks - 1) * lpb])
    anchors = [(c - 1) * n for c in range(1, blocks + 1)]  # u_c, the last frame before block c
    # Each causal conv continues from its input frames u_c - 1 and u_c; decode_with_context's
    # inputs start with two zero frames, so frame f sits at index f + 2.
    context = [torch.cat([h[:, :, u + 1 : u + 3] for u in anchors]) for h in context]
    x0_blocks = x0_hat.unflatten(2, (blocks, lpb)).movedim(2, 0).flatten(0, 1)  # (C B, z, L, ..)
    predicted = vae.decode_next(x0_blocks, context).unflatten(0, (blocks, b))  # (C, B, 3, n, ..)
    anchor = torch.stack([observed[:, :, u] for u in anchors])[:, :, :, None]
    frames = (torch.cat([anchor, predicted], dim=3).transpose(2, 3) + 1) / 2  # (C, B, n + 1, ..)
    return phi(frames[:, :, :-1], frames[:, :, 1:]).transpose(0, 1)


def observed_proxy(frames: torch.Tensor, prev_frame: torch.Tensor, blocks: int,
                   frames_per_block: int) -> torch.Tensor:
    """eq:observed_force (eq:appendix_observed_proxy): F_obs (B, C, 6), column c - 1 holding
    block c's Phi(I_{u_c - n}, I_{u_c}), anchors u_c = (c - 1) n, n = frames_per_block, from
    frames (B, T, 3, H, W) (T >= 1 + (C - 1) n) and prev_frame (B, 3, H, W), the frame n frames
    before frame 0. The paper pairs "the previous and current policy-calling instants"; the
    policy replans every `execute` actions, but the cue spans a block (README, departures)."""
    n = frames_per_block
    anchors = frames[:, 0 : (blocks - 1) * n + 1 : n]  # (B, blocks, 3, H, W)
    earlier = torch.cat([prev_frame[:, None], anchors[:, :-1]], dim=1)
    return phi(earlier, anchors)


def touch_bias(f_obs: torch.Tensor, alpha: float, theta: float, temperature: float,
               b_max: float) -> torch.Tensor:
    """eq:appendix_touch_bias (eq:force_score, then eq:bias_map):
    b_c = clip(alpha * tanh(ReLU(||F_obs||_2 - theta) / T), 0, b_max), from detached F_obs."""
    score = torch.tanh(F.relu(f_obs.detach().norm(dim=-1) - theta) / temperature)
    return (alpha * score).clamp(0.0, b_max)


def proxy_loss(f_hat: torch.Tensor, f_star: torch.Tensor,
               valid: torch.Tensor | None = None) -> torch.Tensor:
    """L_proxy = SmoothL1(F_hat, F*) on (B, C, n, 6) proxies; eq:force_loss weighs it by 0.05.
    valid: None or bool (B, C, n), False for transitions into frames past an episode's end;
    each sample averages over its valid elements, then samples are averaged."""
    err = F.smooth_l1_loss(f_hat, f_star, reduction="none").mean(-1)  # (B, C, n)
    valid = torch.ones_like(err) if valid is None else valid.to(err.dtype)
    per_sample = (err * valid).sum((1, 2)) / valid.sum((1, 2)).clamp(min=1)
    return per_sample.mean()
