"""Tactile-WAM: config presets, the causal-VAE stand-in, the Wan-style DiT, losses and sampler.

Read next to the paper (Sec. 4, App. B). Time convention, stated once: s = 1 is noise, s = 0 is
data; x_s = (1 - s) x0 + s eps and the model predicts the velocity v = eps - x0 (eq:flow_path).
"""

import math
from collections import defaultdict
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

import attention as attn
import proxy

# ----------------------------------------------------------------------------- config


@dataclass(frozen=True, kw_only=True)
class Variant:
    """Which parts of Tactile-WAM are on (the paper's tables)."""

    tactile: bool  # tactile history and future-tactile tokens at all
    videoclean: bool = False  # eq:videoclean: video queries never read tactile keys
    proxy_loss: bool = False  # eq:force_loss: SmoothL1 on Phi of decoded predicted touch
    touch_bias: bool = False  # eq:biased_attention: contact-change bias on action -> touch logits


VARIANTS = {
    "rgb": Variant(tactile=False),  # DreamZero-like, no touch tokens
    "naive": Variant(tactile=True),  # Naive VT-WAM
    "videoclean": Variant(tactile=True, videoclean=True),
    "full": Variant(tactile=True, videoclean=True, proxy_loss=True, touch_bias=True),
    "no_videoclean": Variant(tactile=True, proxy_loss=True, touch_bias=True),
    "force_only": Variant(tactile=True, videoclean=True, proxy_loss=True),
    "bias_only": Variant(tactile=True, videoclean=True, touch_bias=True),
}


@dataclass
class Config:
    # backbone (Wan2.2-TI2V-5B shapes in `full`)
    dim: int = 3072
    depth: int = 30
    heads: int = 24
    ffn_dim: int = 14336
    freq_dim: int = 256  # sinusoidal timestep features
    text_dim: int = 4096  # UMT5-XXL feature width
    text_len: int = 64  # instruction tokens (UTF-8 bytes) fed to the text stand-in
    eps: float = 1e-6
    action_hidden: int = 1024  # eq:appendix_action_head: Linear(D, 1024)-ReLU-Linear(1024, D_a)
    # VAE stand-in (causal 3-D conv; temporal factor 4, first frame alone)
    latent_channels: int = 48
    spatial_factor: int = 16
    vae_width: int = 128
    image_size: tuple = (160, 320)  # (H, W) the VAE input of RGB frames
    tactile_size: tuple = (160, 320)  # (H, W) the VAE input of the [left | right] mosaic
    # time layout: 1 + 4 * blocks * latents_per_block frames
    blocks: int = 4  # causal blocks C after the clean condition frame
    latents_per_block: int = 2
    actions_per_block: int = 24
    action_dim: int = 8  # D_a, shared width of actions and states (zero-padded)
    # flow matching and losses
    train_levels: int = 1000  # discrete training noise levels
    shift: float = 5.0  # Wan's sigma shift, s' = shift s / (1 + (shift - 1) s)
    sample_steps: int = 10  # Euler steps per block at inference (DreamZero: 16 UniPC, CFG 5)
    execute: int = 8  # actions executed from each predicted chunk before replanning
    # The training recipe, the same for every variant with touch (chosen on validation seeds).
    lambda_tactile: float = 0.1  # lambda_tau of eq:total_loss; the paper gives no value
    lambda_proxy: float = 0.05  # eq:force_loss
    touch_dropout: float = 0.1  # not in the paper: P(a sample's touch history is hidden), the
    # p = 0.1 of N0-TWAM's tactile dropout
    touch_warmup: float = 1.0  # not in the paper: the first fraction of training, over which
    # that P falls linearly from 1 to touch_dropout (the camera learns first)
    # touch-aware bias (eq:force_score, eq:bias_map): the paper gives no values; these suit the
    # tiny preset's Phi (64 x 32 mosaics, anchors 4 frames apart), not derived for the full one
    bias_alpha: float = 2.0
    bias_theta: float = 0.002
    bias_temperature: float = 0.01
    bias_max: float = 2.0
    # variant and numerics
    variant: str = "full"
    attention: str = "sdpa"  # or "flex" (CUDA)
    grad_checkpoint: bool = False

    def __post_init__(self):
        self.image_size, self.tactile_size = tuple(self.image_size), tuple(self.tactile_size)
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown {self.variant=}; valid: {sorted(VARIANTS)}")
        if self.dim % self.heads or (self.dim // self.heads) % 2:
            raise ValueError(f"dim must split into even heads, got {self.dim=} {self.heads=}")
        if self.spatial_factor & (self.spatial_factor - 1):
            raise ValueError(f"spatial_factor must be a power of two, got {self.spatial_factor=}")
        for name, size in (("image_size", self.image_size), ("tactile_size", self.tactile_size)):
            if any(s % (2 * self.spatial_factor) for s in size):
                raise ValueError(f"{name} must be divisible by 2 * spatial_factor, got {size}")
        if min(self.blocks, self.latents_per_block, self.actions_per_block) < 1:
            raise ValueError(f"need at least one block, latent and action: {self.blocks=}")
        if self.actions_per_block % self.frames_per_block:  # else actions drift from frames
            raise ValueError(f"actions_per_block must be a multiple of frames_per_block "
                             f"({self.frames_per_block}), got {self.actions_per_block=}")
        if not 1 <= self.execute <= self.actions_per_block:
            raise ValueError(f"execute must be in 1..{self.actions_per_block}, got {self.execute=}")
        if not 0 <= self.touch_dropout < 1:
            raise ValueError(f"touch_dropout must be in [0, 1), got {self.touch_dropout=}")
        if not 0 <= self.touch_warmup <= 1:
            raise ValueError(f"touch_warmup must be in [0, 1], got {self.touch_warmup=}")
        if self.attention not in ("sdpa", "flex"):
            raise ValueError(f"attention must be 'sdpa' or 'flex', got {self.attention=}")

    @classmethod
    def preset(cls, name: str, variant: str = "full", **overrides) -> "Config":
        """The preset's sizes, then the overrides (`--set`)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name=}; valid: {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], "variant": variant, **overrides})

    @property
    def parts(self) -> Variant:
        return VARIANTS[self.variant]

    @property
    def drops_touch(self) -> bool:
        """Whether training hides touch history at random (touch_dropout, touch_warmup)."""
        return self.parts.tactile and bool(self.touch_dropout or self.touch_warmup)

    def touch_hidden_at(self, progress: float) -> float:
        """P(a sample's touch history is hidden), `progress` of the way through training."""
        if progress >= self.touch_warmup:
            return self.touch_dropout
        return 1 - (1 - self.touch_dropout) * progress / self.touch_warmup

    @property
    def frames_per_block(self) -> int:
        return 4 * self.latents_per_block

    @property
    def stride(self) -> int:
        """Control steps per frame (full 3, tiny 1): a block's actions span its frames."""
        return self.actions_per_block // self.frames_per_block

    @property
    def frames(self) -> int:
        return 1 + self.blocks * self.frames_per_block

    @property
    def latent_frames(self) -> int:
        return 1 + self.blocks * self.latents_per_block

    @property
    def actions(self) -> int:
        return self.blocks * self.actions_per_block

    def latent_hw(self, size: tuple) -> tuple:
        return size[0] // self.spatial_factor, size[1] // self.spatial_factor


PRESETS = {
    # Wan2.2-TI2V-5B's 4,999,787,712-parameter backbone, 5.04 B in all (test_full_preset_on_meta)
    "full": {},
    # Every structural feature at widths that train on two CPU cores: 1.36 M parameters (tested)
    "tiny": dict(dim=128, depth=4, heads=4, ffn_dim=512, freq_dim=64, text_dim=32, text_len=32,
                 action_hidden=128, latent_channels=8, spatial_factor=8, vae_width=16,
                 image_size=(32, 64), tactile_size=(32, 64), blocks=2, latents_per_block=1,
                 actions_per_block=4, shift=1.0, sample_steps=8, execute=2),
}

# ----------------------------------------------------------------------------- inputs


def normalize(x: torch.Tensor, q01: torch.Tensor, q99: torch.Tensor) -> torch.Tensor:
    """eq:appendix_action_normalization; dims of zero percentile range keep their value."""
    span = q99 - q01
    scaled = (2 * (x - q01) / torch.where(span > 0, span, 1) - 1).clamp(-1, 1)
    return torch.where(span > 0, scaled, x)


def unnormalize(y: torch.Tensor, q01: torch.Tensor, q99: torch.Tensor) -> torch.Tensor:
    span = q99 - q01
    return torch.where(span > 0, (y + 1) / 2 * span + q01, y)


# ----------------------------------------------------------------------------- images and VAE


def to_unit(frames: torch.Tensor, size: tuple) -> torch.Tensor:
    """uint8 (..., 3, H, W) -> float (..., 3, *size) in [0, 1], resized bilinearly as a whole."""
    x = frames.float() / 255
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x.flatten(0, -4), size=size, mode="bilinear",
                          align_corners=False).unflatten(0, x.shape[:-3])
    return x


def mosaic(left: torch.Tensor, right: torch.Tensor, size: tuple) -> torch.Tensor:
    """eq:appendix_tactile_mosaic: [left | right], then the whole mosaic resized to `size`."""
    return to_unit(torch.cat([left, right], dim=-1), size)


def vae_input(unit: torch.Tensor) -> torch.Tensor:
    """(B, T, 3, H, W) in [0, 1] -> (B, 3, T, H, W) in [-1, 1] (mean and std 0.5)."""
    return ((unit - 0.5) / 0.5).transpose(1, 2)


class CausalConv3d(nn.Conv3d):
    """A 3x3x3 conv padded in time on the left only: output frame n sees input frames <= n."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__(cin, cout, 3, stride=(1, stride, stride), padding=(0, 1, 1))

    def forward(self, x):
        return super().forward(F.pad(x, (0, 0, 0, 0, 2, 0)))


class CausalVAE(nn.Module):
    """Stand-in for Wan2.2's causal VAE: 1 + 4k frames -> 1 + k latents, first frame alone
    (it is repeated three times in front). Deterministic: trained on reconstruction, frozen."""

    def __init__(self, latent_channels: int, spatial_factor: int, width: int):
        super().__init__()
        n_down = int(math.log2(spatial_factor))
        # The full-resolution layers are 2x2 patch (un)embeddings; the 3x3x3 causal convs run
        # from half resolution down, which keeps the stand-in cheap on a CPU.
        enc = [nn.Conv3d(3, width, (1, 2, 2), stride=(1, 2, 2))]
        for _ in range(n_down - 1):
            enc += [nn.SiLU(), CausalConv3d(width, width, stride=2)]
        self.encoder = nn.Sequential(*enc, nn.SiLU(), CausalConv3d(width, width))
        self.to_latent = nn.Conv3d(4 * width, latent_channels, 1)
        self.from_latent = nn.Conv3d(latent_channels, 4 * width, 1)
        dec = [CausalConv3d(width, width)]
        for _ in range(n_down - 1):
            dec += [nn.SiLU(), nn.Upsample(scale_factor=(1, 2, 2)), CausalConv3d(width, width)]
        dec += [nn.SiLU(), nn.ConvTranspose3d(width, 3, (1, 2, 2), stride=(1, 2, 2))]
        self.decoder = nn.Sequential(*dec)
        self.width = width

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, 1 + 4k, H, W) in [-1, 1] -> (B, z, 1 + k, H / f, W / f)."""
        if (x.shape[2] - 1) % 4:
            raise ValueError(f"the VAE takes 1 + 4k frames, got {x.shape[2]}")
        h = self.encoder(x)
        h = torch.cat([h[:, :, :1].expand(-1, -1, 3, -1, -1), h], dim=2)  # (B, w, 4 + 4k, h, w)
        b, w, t, hh, ww = h.shape
        h = h.view(b, w, t // 4, 4, hh, ww).transpose(2, 3).reshape(b, 4 * w, t // 4, hh, ww)
        return self.to_latent(h)

    def _frames(self, z: torch.Tensor) -> torch.Tensor:
        """(B, z, k, h, w) -> (B, width, 4k, h, w): each latent frame back to its 4 frames."""
        h = self.from_latent(z)
        b, _, n, hh, ww = h.shape
        h = h.view(b, 4, self.width, n, hh, ww).permute(0, 2, 3, 1, 4, 5)
        return h.reshape(b, self.width, 4 * n, hh, ww)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, z, 1 + k, h, w) -> (B, 3, 1 + 4k, H, W), roughly in [-1, 1]."""
        return self.decoder(self._frames(z)[:, :, 3:])  # drop the repeated first frame

    def decode_with_context(self, z: torch.Tensor) -> tuple:
        """decode(z), and each causal conv's input frames after its two zero frames: the left
        context from which decode_next() continues (Wan's VAE caches features the same way)."""
        h, context = self._frames(z)[:, :, 3:], []
        for layer in self.decoder:
            if isinstance(layer, CausalConv3d):
                context.append(F.pad(h, (0, 0, 0, 0, 2, 0)))
            h = layer(h)
        return h, context

    def decode_next(self, z: torch.Tensor, context: list) -> torch.Tensor:
        """The 4k frames of latents z (B, z, k, h, w) that follow a decoded past, as decoding
        past and z together gives them; context: per causal conv, its two input frames before."""
        h, convs = self._frames(z), iter(context)
        for layer in self.decoder:
            h = (nn.Conv3d.forward(layer, torch.cat([next(convs), h], dim=2))
                 if isinstance(layer, CausalConv3d) else layer(h))
        return h

    def freeze(self) -> "CausalVAE":
        """Eval mode, no gradient into the weights (inputs still get theirs); channels-last
        weights make the CPU's 3-D convolutions about 1.3x faster with the same results."""
        self.eval().requires_grad_(False).to(memory_format=torch.channels_last_3d)
        self.zero_grad(set_to_none=True)  # stale pretraining gradients must not reach a grad norm
        return self

    def train(self, mode: bool = True):
        # A frozen VAE stays in eval mode when its parent switches to train().
        frozen = not any(p.requires_grad for p in self.parameters())
        return super().train(mode and not frozen)


class TextStandIn(nn.Module):
    """Frozen stand-in for UMT5-XXL: a fixed random embedding of UTF-8 bytes (0 = padding)."""

    def __init__(self, text_dim: int):
        super().__init__()
        # Given an empty weight: nn.Embedding's own normal_ init is slow on the meta device.
        self.embed = nn.Embedding(256, text_dim, padding_idx=0, _weight=torch.empty(256, text_dim))
        self.requires_grad_(False)

    @torch.no_grad()
    def reset_parameters(self):
        self.embed.weight.uniform_(-3**0.5, 3**0.5)[0] = 0  # unit variance, padding at zero


# ----------------------------------------------------------------------------- flow matching


def interpolate(x0: torch.Tensor, eps: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """eq:flow_path: x_s = (1 - s) x0 + s eps."""
    return (1 - s) * x0 + s * eps


def velocity_target(x0: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """eq:flow_path: u = eps - x0."""
    return eps - x0


def predict_x0(xs: torch.Tensor, v: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """x0-hat = x_s - s v-hat (exact when v-hat = eps - x0)."""
    return xs - s * v


def shift_sigma(s: torch.Tensor, shift: float) -> torch.Tensor:
    return shift * s / (1 + (shift - 1) * s)


class FlowSchedule(nn.Module):
    """The 1000-level training scheduler, its unit-mean loss weights and the Euler sampler."""

    def __init__(self, levels: int, shift: float):
        super().__init__()
        s = torch.linspace(1, 0, levels + 1)[:-1]  # level 0 is pure noise, never exactly data
        sigma = shift_sigma(s, shift)
        # DreamZero's training weights: a bump over t = levels * sigma, minus its minimum (so
        # near-pure noise gets almost none), scaled to unit mean over the levels.
        y = torch.exp(-2 * ((sigma * levels - levels / 2) / levels) ** 2)
        w = y - y.min()
        self.register_buffer("sigmas", sigma, persistent=False)
        self.register_buffer("weights", w / w.mean(), persistent=False)
        self.shift = shift

    def inference_sigmas(self, steps: int) -> torch.Tensor:
        return shift_sigma(torch.linspace(1, 0, steps + 1), self.shift)


def euler_step(x: torch.Tensor, v: torch.Tensor, s: float, s_next: float) -> torch.Tensor:
    """One Euler step of dx/ds = v from s to s_next < s."""
    return x + (s_next - s) * v


def weighted_mse(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
                 valid: torch.Tensor | None, blocks: int) -> torch.Tensor:
    """eq:flow_matching with the scheduler's per-block weights (B, C): each sample averages over
    its valid elements (None, or bool broadcastable; latents as (B, C L, z, h, w)), then the
    samples are averaged, so the mean over equal data-parallel shards is the whole batch's."""
    if pred.ndim == 5:  # latents (B, z, C L, h, w) -> (B, C L, z, h, w)
        pred, target = pred.transpose(1, 2), target.transpose(1, 2)
    err = (pred - target).pow(2)
    valid = torch.ones_like(err) if valid is None else valid.expand_as(err).float()
    err, valid = (x.reshape(x.shape[0], blocks, -1) for x in (err, valid))  # (B, C, per block)
    per_sample = (err * weight[:, :, None] * valid).sum((1, 2)) / valid.sum((1, 2)).clamp(min=1)
    return per_sample.mean()


# ----------------------------------------------------------------------------- DiT


def sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(...,) -> (..., dim) timestep features, cos then sin, as Wan's sinusoidal_embedding_1d."""
    half = dim // 2
    freqs = torch.pow(10000, -torch.arange(half, device=t.device, dtype=torch.float64) / half)
    angles = t.double()[..., None] * freqs
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1).float()


def rope_angles(layout: attn.TokenLayout, cfg: Config) -> torch.Tensor:
    """(N, head_dim / 2) rotation angles: 3-D RoPE for video, 1-D RoPE for everything else.

    Clean and noisy copies of a frame share positions. The 1-D axis counts latent frames x P
    (P tactile patches a frame), so each block's touch, actions and state sit together: touch at
    frame * P + patch, a block's actions spread over its frames, its state at its anchor."""
    def freqs(d):
        return 1.0 / torch.pow(10000, torch.arange(0, d, 2, dtype=torch.float64) / d)

    head_dim = cfg.dim // cfg.heads  # Wan's split of the rotary channels over (t, h, w)
    d_hw = 2 * (head_dim // 6)
    f_t, f_h, f_w, f_1d = freqs(head_dim - 2 * d_hw), freqs(d_hw), freqs(d_hw), freqs(head_dim)
    g, frame, patch = layout.group, layout.frame.double(), layout.patch.double()
    grid_w = cfg.latent_hw(cfg.image_size)[1] // 2
    p, lpb = math.prod(cfg.latent_hw(cfg.tactile_size)) / 4, cfg.latents_per_block
    row, col = torch.div(patch, grid_w, rounding_mode="floor"), patch % grid_w
    video = torch.cat([frame[:, None] * f_t, row[:, None] * f_h, col[:, None] * f_w], dim=1)
    pos = frame * p + patch  # tactile
    pos = torch.where(g == attn.ACTION, p * (1 + frame * lpb / cfg.actions_per_block), pos)
    pos = torch.where(g == attn.STATE, p * (layout.block.double() - 1) * lpb, pos)
    return torch.where((g == attn.VIDEO)[:, None], video, pos[:, None] * f_1d).float()


def apply_rope(x: torch.Tensor, rope: torch.Tensor) -> torch.Tensor:
    """x: (B, H, N, d), channel pairs (2i, 2i + 1) rotated by rope = (cos, sin) (2, N, d / 2)."""
    cos, sin = rope.to(x.dtype)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).flatten(-2)


def patchify(lat: torch.Tensor) -> torch.Tensor:
    """(B, z, F, h, w) -> (B, F * h/2 * w/2, 4 z) 2x2 patches, channel last as in Wan's head."""
    b, z, f, h, w = lat.shape
    p = lat.view(b, z, f, h // 2, 2, w // 2, 2).permute(0, 2, 3, 5, 4, 6, 1)
    return p.reshape(b, -1, 4 * z)


def unpatchify(x: torch.Tensor, grid: tuple) -> torch.Tensor:
    """(B, F * gh * gw, 4 z) -> (B, z, F, 2 gh, 2 gw), the inverse of patchify, in the order
    of Wan's unpatchify ('fhwpqrc -> cfphqwr'), so a Wan head checkpoint decodes correctly."""
    b, frames = x.shape[0], x.shape[1] // (grid[0] * grid[1])
    x = x.view(b, frames, grid[0], grid[1], 2, 2, -1).permute(0, 6, 1, 2, 4, 3, 5)
    return x.reshape(b, -1, frames, 2 * grid[0], 2 * grid[1])


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class Attention(nn.Module):
    """Multi-head attention with q/k RMSNorm over the whole width (Wan); self or cross."""

    def __init__(self, dim: int, heads: int, eps: float):
        super().__init__()
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm_q, self.norm_k = nn.RMSNorm(dim, eps), nn.RMSNorm(dim, eps)
        self.heads = heads

    def split(self, x):
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (B, H, N, d)

    def keys_values(self, src):
        """(B, N, D) -> k, v (B, H, N, d): for cross-attention, once per text context."""
        return self.split(self.norm_k(self.k(src).float())), self.split(self.v(src))

    def forward(self, x, context_kv=None, rope=None, mask=None, cache=None, backend="sdpa"):
        """Self-attention with RoPE, or cross-attention on context_kv from keys_values();
        cache: (k, v) of earlier tokens to prepend. Returns (output, (k, v) of these tokens)."""
        q = self.split(self.norm_q(self.q(x).float()))  # q, k normed and rotated in float
        k, v = self.keys_values(x) if context_kv is None else context_kv
        if rope is not None:  # self-attention: q and k are the same tokens
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        kv = (k, v)
        if cache is not None:
            k, v = torch.cat([cache[0], k], dim=2), torch.cat([cache[1], v], dim=2)
        out = F.scaled_dot_product_attention(q, k, v) if mask is None else attn.attend(
            q, k, v, mask, backend)  # no mask: cross-attention to the text
        return self.o(out.transpose(1, 2).flatten(2)), kv


class WanBlock(nn.Module):
    """adaLN-zero DiT block with a per-token timestep: self-attn, cross-attn, GELU FFN."""

    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.self_attn = Attention(d, cfg.heads, cfg.eps)
        self.norm3 = nn.LayerNorm(d, eps=cfg.eps)
        self.cross_attn = Attention(d, cfg.heads, cfg.eps)
        self.norm2 = nn.LayerNorm(d, eps=cfg.eps, elementwise_affine=False)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_dim), nn.GELU(approximate="tanh"),
                                 nn.Linear(cfg.ffn_dim, d))
        self.modulation = nn.Parameter(torch.zeros(1, 6, d))
        self.backend = cfg.attention

    def forward(self, x, e, text, rope, mask, cache=None):
        """x: (B, N, D); e: (B, N, 6, D) per-token time; text: (B, L, D) or its (k, v)."""
        # Inside forward, so FSDP has gathered this block's weights.
        text_kv = self.cross_attn.keys_values(text) if torch.is_tensor(text) else text
        shift1, scale1, gate1, shift2, scale2, gate2 = (self.modulation[:, None] + e).unbind(2)
        y, kv = self.self_attn(modulate(self.norm1(x), shift1, scale1), rope=rope, mask=mask,
                               cache=cache, backend=self.backend)
        x = x + gate1 * y
        x = x + self.cross_attn(self.norm3(x), context_kv=text_kv)[0]
        x = x + gate2 * self.ffn(modulate(self.norm2(x), shift2, scale2))
        return x, kv


class Head(nn.Module):
    """Wan's output head: modulated LayerNorm, then Linear(D, z * 1 * 2 * 2) for video."""

    def __init__(self, dim: int, out: int, eps: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.head = nn.Linear(dim, out)
        self.modulation = nn.Parameter(torch.zeros(1, 2, dim))

    def forward(self, x, e0):
        shift, scale = (self.modulation[:, None] + e0[:, :, None]).unbind(2)
        return self.head(modulate(self.norm(x), shift, scale))


# ----------------------------------------------------------------------------- the model


WAN_BACKBONE = ("patch_embedding", "text_embedding", "time_embedding", "time_projection",
                "blocks", "head")
INPUT_KEYS = {(attn.VIDEO, True): "clean_video", (attn.VIDEO, False): "video",
              (attn.TACTILE_HISTORY, True): "clean_tactile",
              (attn.FUTURE_TACTILE, False): "tactile", (attn.ACTION, False): "action",
              (attn.STATE, False): "state"}  # the input that each run of tokens embeds


class WanDiT(nn.Module):
    """The Wan DiT over video, touch, action and state tokens (paper Sec. 4, App. B): its
    modules, the token sequence, the blocks and the heads; TactileWAM adds the method."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        d, z, parts = cfg.dim, cfg.latent_channels, cfg.parts
        # Wan2.2 backbone, named as its state dict so a real checkpoint loads without a key map.
        self.patch_embedding = nn.Conv3d(z, d, (1, 2, 2), stride=(1, 2, 2))
        self.text_embedding = nn.Sequential(nn.Linear(cfg.text_dim, d),
                                            nn.GELU(approximate="tanh"), nn.Linear(d, d))
        self.time_embedding = nn.Sequential(nn.Linear(cfg.freq_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), nn.Linear(d, 6 * d))
        self.blocks = nn.ModuleList(WanBlock(cfg) for _ in range(cfg.depth))
        self.head = Head(d, z * 4, cfg.eps)
        # New modules: touch, action and state tokenisers and heads (App. B).
        if parts.tactile:
            self.tactile_embedding = nn.Linear(4 * z, d)
            self.tactile_modality = nn.Parameter(torch.zeros(d))
            self.tactile_head = nn.Linear(d, 4 * z)
        if cfg.drops_touch:  # what hidden touch history is shown as
            self.no_contact = nn.Parameter(torch.zeros(d))
        if parts.proxy_loss:  # Phi's spread on the demos, fitted by train.py
            self.register_buffer("proxy_scale", torch.ones(6))
        self.action_embedding = nn.Linear(cfg.action_dim, d)
        self.action_time = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_head = nn.Sequential(nn.Linear(d, cfg.action_hidden), nn.ReLU(),
                                         nn.Linear(cfg.action_hidden, cfg.action_dim))
        self.state_embedding = nn.Sequential(nn.Linear(cfg.action_dim, d), nn.SiLU(),
                                             nn.Linear(d, d))
        # Frozen stand-ins for the Wan VAE and UMT5.
        self.vae = CausalVAE(z, cfg.spatial_factor, cfg.vae_width)
        self.text_encoder = TextStandIn(cfg.text_dim)
        for name in ("action", "state"):  # 1st / 99th percentiles, set from the data
            self.register_buffer(f"{name}_q01", torch.full((cfg.action_dim,), -1.0))
            self.register_buffer(f"{name}_q99", torch.ones(cfg.action_dim))
        self.video_grid = tuple(n // 2 for n in cfg.latent_hw(cfg.image_size))
        self.tactile_grid = tuple(n // 2 for n in cfg.latent_hw(cfg.tactile_size))
        with torch.device("cpu"):  # index tables stay real even when the weights are on meta
            self.schedule = FlowSchedule(cfg.train_levels, cfg.shift)
            self.layout, allowed, rope = self.sequence()
        self.register_buffer("allowed", allowed, persistent=False)
        self.register_buffer("rope", rope, persistent=False)
        self.sampling = {}  # block -> its sampling sequence(), built on first use
        self.initialize_weights()

    def initialize_weights(self):
        # Linear layers: Xavier; embeddings of latents as Linear layers (Wan, DiT).
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.xavier_uniform_(self.patch_embedding.weight.flatten(1))
        self.text_encoder.reset_parameters()
        # adaLN-zero: every block starts as the identity.
        nn.init.zeros_(self.time_projection[1].weight)
        # Output layers start at zero, so the first prediction is v = 0.
        for m in [self.head.head, self.action_head[2]] + (
                [self.tactile_head] if self.cfg.parts.tactile else []):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    @property
    def device(self):
        return self.action_q01.device

    def sequence(self, now: int | None = None) -> tuple:
        """Layout, allowed-matrix and RoPE (2, N, d / 2) of training, or of sampling block `now`."""
        cfg = self.cfg
        layout = attn.token_layout(cfg.blocks, cfg.latents_per_block, math.prod(self.video_grid),
                                   math.prod(self.tactile_grid), cfg.actions_per_block,
                                   cfg.parts.tactile, now)
        angles = rope_angles(layout, cfg)
        return layout, attn.build_mask(layout, cfg.parts.videoclean), torch.stack(
            [angles.cos(), angles.sin()])

    def embed_action(self, a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """eq:appendix_action_projection: actions (B, K, D_a), levels (B, K) -> (B, K, D)."""
        x = torch.cat([self.action_embedding(a), sinusoidal(t, self.cfg.dim)], dim=-1)
        return self.action_time(x)

    def embed_tokens(self, layout: attn.TokenLayout, inputs: dict, t: torch.Tensor):
        """The tokens (B, N, D) of `layout` from latents, actions and states named by INPUT_KEYS;
        t: (B, N) noise levels."""
        def tactile(lat):  # 2x2 patches of 4 z values, a linear layer, the modality embedding
            return self.tactile_embedding(patchify(lat)) + self.tactile_modality

        def history(lat):  # a sample whose `touch_keep` (B,) is False: the no-contact token
            x, keep = tactile(lat), inputs.get("touch_keep")
            if keep is None:
                return x
            return torch.where(keep[:, None, None], x, self.no_contact.to(x.dtype))

        embed = {attn.VIDEO: lambda lat: self.patch_embedding(lat).flatten(2).transpose(1, 2),
                 attn.TACTILE_HISTORY: history, attn.FUTURE_TACTILE: tactile,
                 attn.STATE: self.state_embedding}
        return torch.cat([self.embed_action(inputs["action"], t[:, span]) if g == attn.ACTION
                          else embed[g](inputs[INPUT_KEYS[g, clean]])
                          for g, clean, span in layout.runs], dim=1)

    def run_blocks(self, x, t, text, rope, mask, caches=None):
        """x: (B, N, D), t: (B, N) levels; text: text_context() or text_keys_values().
        Returns the output, e0 (B, N, D) and each layer's (k, v)."""
        e0 = self.time_embedding(sinusoidal(t, self.cfg.freq_dim))  # (B, N, D)
        e = self.time_projection(e0).unflatten(-1, (6, self.cfg.dim))  # (B, N, 6, D)
        kvs = []
        for i, block in enumerate(self.blocks):
            args = (x, e, text[i] if isinstance(text, list) else text, rope, mask,
                    None if caches is None else caches[i])
            if self.cfg.grad_checkpoint and self.training:
                x, kv = checkpoint(block, *args, use_reentrant=False)
            else:
                x, kv = block(*args)
            kvs.append(kv)
        return x, e0, kvs

    def velocities(self, x: torch.Tensor, e0: torch.Tensor, layout: attn.TokenLayout) -> dict:
        """Heads on the noisy tokens -> video, touch latents (B, z, F, h, w), actions (B, K, D_a).
        Touch and action heads are plain layers on the block output (App. B), as DreamZero's."""
        video = layout.span(attn.VIDEO, False)
        out = {"video": unpatchify(self.head(x[:, video], e0[:, video]), self.video_grid),
               "action": self.action_head(x[:, layout.span(attn.ACTION, False)])}
        if self.cfg.parts.tactile:
            touch = self.tactile_head(x[:, layout.span(attn.FUTURE_TACTILE, False)])
            out["tactile"] = unpatchify(touch, self.tactile_grid)
        return out

    def denoise(self, layout, inputs, t, text, rope, mask, caches=None) -> dict:
        """The one denoiser path of training and sampling: tokens -> blocks -> velocities."""
        x, e0, _ = self.run_blocks(self.embed_tokens(layout, inputs, t), t, text, rope, mask,
                                   caches)
        return self.velocities(x, e0, layout)

    def text_context(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.text_embedding(self.text_encoder.embed(tokens))  # (B, L, D)

    def text_keys_values(self, tokens: torch.Tensor) -> list:
        """Each layer's cross-attention (k, v) of the text, computed once for all Euler steps."""
        context = self.text_context(tokens)
        return [block.cross_attn.keys_values(context) for block in self.blocks]

    @torch.no_grad()
    def encode(self, frames: torch.Tensor, size: tuple) -> tuple:
        """E_Wan of eq:tactile_enc, for video and touch mosaics alike: uint8 (B, T, 3, H, W) ->
        latents (B, z, 1 + (T - 1) / 4, h, w) and the frames in [0, 1]."""
        unit = to_unit(frames.to(self.device), size)
        return self.vae.encode(vae_input(unit)), unit

    def latents(self, batch: dict, key: str) -> torch.Tensor:
        """batch[key + '_latents'], or the frozen VAE's encoding of batch[key]."""
        z = batch.get(f"{key}_latents")
        if z is None:
            z = self.encode(batch[key], self.cfg.image_size if key == "video"
                            else self.cfg.tactile_size)[0]
        return z.to(self.device)


class TactileWAM(WanDiT):
    """Tactile-WAM on the DiT: the training objective (eq:total_loss) and the policy's sampler."""

    def block_bias(self, tactile_unit, tactile_prev, blocks):
        """b_c for blocks 1..blocks from observed frames only, (B, blocks)."""
        cfg = self.cfg
        prev = to_unit(tactile_prev.to(self.device), cfg.tactile_size)
        f_obs = proxy.observed_proxy(tactile_unit, prev, blocks, cfg.frames_per_block)
        return proxy.touch_bias(f_obs, cfg.bias_alpha, cfg.bias_theta, cfg.bias_temperature,
                                cfg.bias_max)

    @torch.no_grad()
    def touch_targets(self, tactile: torch.Tensor, tactile_prev: torch.Tensor) -> dict:
        """From observed touch alone: F* `tactile_proxy` (B, C, 4 L, 6), b_c `touch_bias`."""
        unit, c = to_unit(tactile.to(self.device), self.cfg.tactile_size), self.cfg.blocks
        return {"tactile_proxy": proxy.transition_proxy(unit, c),
                "touch_bias": self.block_bias(unit, tactile_prev, c)}

    def forward(self, batch: dict, generator=None, draws: dict | None = None) -> tuple:
        """forward(batch) -> (loss, logs), so DDP and FSDP wrappers see the training call."""
        return self.loss(batch, generator, draws)

    def draws(self, batch_size: int, generator=None, progress: float = 1.0) -> dict:
        """eq:appendix_flow_training's random draws of a training batch (CPU): a level per
        block (B, C), the noises of video, action and touch, and touch dropout's `touch_keep`
        (B,) at `progress`, the fraction of training done. generator: one, or
        train.draw_streams(); drawn apart from loss(), so data-parallel ranks slice them."""
        streams = generator if isinstance(generator, dict) else defaultdict(lambda: generator)
        cfg = self.cfg
        draws = {"level": torch.randint(0, cfg.train_levels, (batch_size, cfg.blocks),
                                        generator=streams["level"]),
                 **self.noise(batch_size, cfg.blocks, streams)}
        if cfg.drops_touch:  # its own stream keeps the other draws put, the same at any P
            u = torch.rand(batch_size, generator=streams["touch"])
            draws["touch_keep"] = u >= cfg.touch_hidden_at(progress)
        return draws

    def noise(self, batch_size: int, blocks: int = 1, generator=None) -> dict:
        """Gaussian noise of `blocks` blocks' video, action and touch: a sampled block's start."""
        streams = generator if isinstance(generator, dict) else defaultdict(lambda: generator)
        cfg = self.cfg
        lat = (batch_size, cfg.latent_channels, blocks * cfg.latents_per_block)
        shapes = {"video": (*lat, *cfg.latent_hw(cfg.image_size)),
                  "action": (batch_size, blocks * cfg.actions_per_block, cfg.action_dim),
                  "tactile": (*lat, *cfg.latent_hw(cfg.tactile_size))}
        return {key: torch.randn(shapes[key], generator=streams[key])
                for key in (shapes if cfg.parts.tactile else ("video", "action"))}

    def loss(self, batch: dict, generator=None, draws: dict | None = None) -> tuple:
        """eq:total_loss (eq:appendix_model_objective) on a batch, keys as data.batch_spec ->
        (loss, logs of each term), in the paper's steps: the noisy inputs, one pass of the
        denoiser, the flow-matching losses, the proxy loss."""
        b = batch["video"].shape[0]
        draws = {k: v.to(self.device) for k, v in (draws or self.draws(b, generator)).items()}
        sigma = self.schedule.sigmas[draws["level"]]  # (B, C)
        inputs, targets, touch = self.noisy_inputs(batch, draws, sigma)
        bias = touch.get("touch_bias") if self.cfg.parts.touch_bias else None
        v = self.denoise(self.layout, inputs, self.layout.levels(sigma * self.cfg.train_levels),
                         self.text_context(batch["text_tokens"].to(self.device)), self.rope,
                         attn.logit_mask(self.layout, self.allowed, bias))
        weight = self.schedule.weights[draws["level"]]  # (B, C)
        losses = {k: weighted_mse(v[k], velocity_target(x0, draws[k]), weight, valid,
                                  self.cfg.blocks) for k, (x0, valid) in targets.items()}
        if self.cfg.parts.proxy_loss:
            losses["proxy"] = self.proxy_term(inputs["tactile"], v["tactile"], sigma, touch)
        return total_loss(losses, self.cfg)

    def noisy_inputs(self, batch: dict, draws: dict, sigma: torch.Tensor) -> tuple:
        """eq:flow_path with one level per causal block, sigma (B, C), shared by its video,
        touch and actions. Returns the denoiser's inputs, the targets {name: (x0, valid)} and the observed touch
        (F* `tactile_proxy`, b_c `touch_bias`, the latents `zt`, `frame_valid`)."""
        cfg, dev, b = self.cfg, self.device, batch["video"].shape[0]
        c, lpb, s_lat = cfg.blocks, cfg.latents_per_block, self.latent_sigma(sigma)
        s_act = sigma.repeat_interleave(cfg.actions_per_block, dim=1)[..., None]  # (B, K, 1)
        frame_valid = batch.get("frame_valid", torch.ones(b, cfg.frames, dtype=torch.bool)).to(dev)
        # A future latent is valid when all 4 frames it encodes are: (B, C L, 1, 1, 1).
        latent_valid = frame_valid[:, 1:].unflatten(1, (c * lpb, 4)).all(-1)[..., None, None, None]
        n_past = 1 + (c - 1) * lpb  # latent frames of the clean blocks 0..C-1
        zv, action = self.latents(batch, "video"), batch["action"].to(dev)
        inputs = {"clean_video": zv[:, :, :n_past],
                  "video": interpolate(zv[:, :, 1:], draws["video"], s_lat),
                  "action": interpolate(action, draws["action"], s_act),
                  "state": batch["state"].to(dev)}
        targets = {"video": (zv[:, :, 1:], latent_valid),
                   "action": (action, batch["action_mask"].to(dev))}
        if not cfg.parts.tactile:
            return inputs, targets, {}
        zt = self.latents(batch, "tactile")
        inputs.update(clean_tactile=zt[:, :, :n_past],
                      tactile=interpolate(zt[:, :, 1:], draws["tactile"], s_lat))
        targets["tactile"] = (zt[:, :, 1:], latent_valid)
        touch = ({k: batch[k].to(dev) for k in ("tactile_proxy", "touch_bias")} if "touch_bias"
                 in batch else self.touch_targets(batch["tactile"], batch["tactile_prev"]))
        if self.training and "touch_keep" in draws:  # touch dropout trains only
            inputs["touch_keep"] = draws["touch_keep"]
        return inputs, targets, {**touch, "zt": zt, "frame_valid": frame_valid}

    def latent_sigma(self, sigma: torch.Tensor) -> torch.Tensor:
        """Block levels (B, C) -> each future latent's (B, 1, C L, 1, 1)."""
        return sigma.repeat_interleave(self.cfg.latents_per_block, dim=1)[:, None, :, None, None]

    def proxy_term(self, x_s: torch.Tensor, v: torch.Tensor, sigma: torch.Tensor,
                   touch: dict) -> torch.Tensor:
        """eq:force_loss on eq:predicted_proxy: Phi of the decoded x0-hat against F*, each of
        Phi's six numbers over its spread on the demos (the paper is silent on Phi's scale; raw,
        it is about 1e-7 of the loss). Transition k (frame k - 1 -> k) counts if frame k does."""
        c, lpb = self.cfg.blocks, self.cfg.latents_per_block
        x0_hat = predict_x0(x_s, v, self.latent_sigma(sigma))
        f_hat = proxy.predicted_proxy(self.vae, touch["zt"], x0_hat, c, lpb)
        valid = touch["frame_valid"][:, 1:].unflatten(1, (c, -1))  # (B, C, n)
        return proxy.proxy_loss(f_hat / self.proxy_scale,
                                touch["tactile_proxy"] / self.proxy_scale, valid)

    @torch.no_grad()
    def sample(self, obs: dict, block: int = 1, steps: int | None = None,
               generator: torch.Generator | None = None, noise: dict | None = None) -> dict:
        """Predict block `block` (1..C) from the clean past: the prefill of the past's cache,
        then Euler steps on the flow ODE.

        obs: video, tactile uint8 (B, 1 + (block - 1) 4 L, 3, H, W) observed in this window,
        tactile_prev (B, 3, Ht, Wt), state (B, D_a) normalised, text_tokens (B, text_len).
        Returns latents video, tactile (B, z, L, h, w), actions action_normalized and action
        (B, K, D_a), and the block's touch bias (B,)."""
        layout, allowed, rope = self.sampling_sequence(block)
        past, bias = self.observed_past(obs, block)
        mask = attn.logit_mask(layout, allowed, bias if self.cfg.parts.touch_bias else None)
        b, n = bias.shape[0], int(layout.clean.sum())  # the first n tokens are the clean past
        text_kv = self.text_keys_values(obs["text_tokens"].to(self.device))
        caches = self.prefill(layout.select(slice(None, n)), past, text_kv, rope[:, :n],
                              mask[:, :, :n, :n])
        x = {k: v.to(self.device) for k, v in
             (noise or self.noise(b, 1, generator)).items()}
        x = self.euler_loop(layout.select(slice(n, None)), x, obs["state"].to(self.device),
                            text_kv, rope[:, n:], mask[:, :, n:], steps, caches)
        return {"video": x["video"], "tactile": x.get("tactile"),
                "action_normalized": x["action"], "bias": bias[:, block - 1],
                "action": unnormalize(x["action"], self.action_q01, self.action_q99)}

    def sampling_sequence(self, block: int) -> tuple:
        """sequence(now=block) on the model's device, built once per block."""
        if not 1 <= block <= self.cfg.blocks:
            raise ValueError(f"block must be in 1..{self.cfg.blocks}, got {block=}")
        if block not in self.sampling:  # kept on the CPU, so the model may move later
            self.sampling[block] = self.sequence(now=block)
        layout, allowed, rope = self.sampling[block]
        return layout, allowed.to(self.device), rope.to(self.device)

    def observed_past(self, obs: dict, block: int) -> tuple:
        """The clean past's latents {clean_video, clean_tactile}, and b_c (B, C) of blocks
        1..block from observed touch alone (zero beyond)."""
        cfg, need = self.cfg, 1 + (block - 1) * self.cfg.frames_per_block
        for key in ["video", "tactile"] if cfg.parts.tactile else ["video"]:
            if obs[key].ndim != 5 or obs[key].shape[1] != need:
                raise ValueError(f"obs[{key!r}] must be (B, {need}, 3, H, W) for {block=}, "
                                 f"got {tuple(obs[key].shape)}")
        past = {"clean_video": self.encode(obs["video"], cfg.image_size)[0]}
        bias = torch.zeros(past["clean_video"].shape[0], cfg.blocks, device=self.device)
        if cfg.parts.tactile:
            past["clean_tactile"], unit = self.encode(obs["tactile"], cfg.tactile_size)
            bias[:, :block] = self.block_bias(unit, obs["tactile_prev"], block)
        return past, bias

    def prefill(self, layout, past: dict, text_kv, rope, mask) -> list:
        """Each layer's (k, v) of the clean past: clean tokens read only clean tokens, so they
        never change over the Euler steps (DreamZero's KV cache)."""
        b = past["clean_video"].shape[0]
        zeros = torch.zeros(b, len(layout), device=self.device)  # clean tokens: level 0
        return self.run_blocks(self.embed_tokens(layout, past, zeros), zeros, text_kv, rope,
                               mask)[2]

    def euler_loop(self, layout, x: dict, state, text_kv, rope, mask, steps, caches) -> dict:
        """Euler steps of dx/ds = v from s = 1 to 0 on the noisy block (video, touch, actions
        at one level), its state (B, D_a) as conditioning, the past read from `caches`."""
        sigmas = self.schedule.inference_sigmas(steps or self.cfg.sample_steps).tolist()
        for s, s_next in zip(sigmas[:-1], sigmas[1:]):
            level = torch.full((state.shape[0], self.cfg.blocks), s * self.cfg.train_levels,
                               device=self.device)
            v = self.denoise(layout, {**x, "state": state[:, None]}, layout.levels(level),
                             text_kv, rope, mask, caches)
            x = {k: euler_step(x[k], v[k], s, s_next) for k in x}
        return x


def total_loss(losses: dict, cfg: Config) -> tuple:
    """eq:total_loss: L_video + L_action + lambda_tau L_tau + lambda_proxy L_proxy -> (the loss,
    logs of it and of each term)."""
    lambdas = {"video": 1, "action": 1, "tactile": cfg.lambda_tactile, "proxy": cfg.lambda_proxy}
    total = sum(lambdas[k] * x for k, x in losses.items())
    return total, {"loss": total.item(), **{k: x.item() for k, x in losses.items()}}
