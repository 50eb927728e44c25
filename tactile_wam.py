"""Tactile-WAM: config presets, the causal-VAE stand-in, the Wan-style DiT, losses and sampler.

Read next to the paper (Sec. 4, App. B). Time convention, stated once: s = 1 is noise, s = 0 is
data; x_s = (1 - s) x0 + s eps and the model predicts the velocity v = eps - x0 (Eq. 2-4).
"""

import math
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

import attention as attn
import proxy

# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class Variant:
    """Which parts of Tactile-WAM are on (paper Tables 2 and 5)."""

    tactile: bool  # tactile history and future-tactile tokens at all
    videoclean: bool  # Eq. 10: video queries never read tactile keys
    proxy_loss: bool  # Eq. 15: SmoothL1 on Phi of decoded predicted touch
    touch_bias: bool  # Eq. 13: contact-change bias on action -> touch logits


VARIANTS = {
    "rgb": Variant(False, False, False, False),  # DreamZero-like, no touch tokens
    "naive": Variant(True, False, False, False),  # Naive VT-WAM
    "videoclean": Variant(True, True, False, False),
    "full": Variant(True, True, True, True),
    "no_videoclean": Variant(True, False, True, True),
    "force_only": Variant(True, True, True, False),
    "bias_only": Variant(True, True, False, True),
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
    action_hidden: int = 1024  # action head Linear(D, 1024)-ReLU-Linear(1024, D_a)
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
    execute: int = 8  # actions executed from each predicted chunk before replanning (Sec. 5)
    lambda_tactile: float = 1.0  # lambda_tau; the paper does not give its value
    lambda_proxy: float = 0.05  # Eq. 15
    # touch-aware bias (Eq. 11-12); the paper gives no values, these suit our Phi scale
    bias_alpha: float = 2.0
    bias_theta: float = 0.002
    bias_temperature: float = 0.01
    bias_max: float = 2.0
    # readings where the paper leaves a choice (README, "Choices")
    videoclean_rule: str = "literal"  # Eq. 10 as written; "closed" also blocks video -> action
    bias_keys: str = "future"  # Eq. 13: the key's block; "future+anchor" adds the anchor latent
    proxy_anchor: str = "observed"  # Eq. S9's I_{u_c}: decoded from observed latents, or
    #                                 "predicted" (decoded from block c - 1's prediction)
    # variant and numerics
    state_in_actions: bool = False  # tried, not the paper: each action token also adds its
    #                                  block's state through a zero-initialised Linear (README)
    action_change_weight: float = 0.0  # tried, not the paper: an action element whose label
    #                                    jumps from the step before (a grip closing or opening)
    #                                    weighs 1 + this in the action loss (README)
    actions_read_future_touch: bool = True  # the paper; False (tried): action queries do not
    #                                         read their block's noisy touch (attention.py)
    variant: str = "full"
    attention: str = "sdpa"  # or "flex" (CUDA)
    grad_checkpoint: bool = False

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown {self.variant=}; valid: {sorted(VARIANTS)}")
        if self.dim % self.heads or (self.dim // self.heads) % 2:
            raise ValueError(f"dim must split into even heads, got {self.dim=} {self.heads=}")
        if self.spatial_factor & (self.spatial_factor - 1):
            raise ValueError(f"spatial_factor must be a power of two, got {self.spatial_factor=}")
        for name in ("image_size", "tactile_size"):
            size = tuple(getattr(self, name))
            object.__setattr__(self, name, size)
            if any(s % (2 * self.spatial_factor) for s in size):
                raise ValueError(f"{name} must be divisible by 2 * spatial_factor, got {size}")
        if self.blocks < 1 or self.latents_per_block < 1 or self.actions_per_block < 1:
            raise ValueError(f"need at least one block, latent and action: {self.blocks=}")
        if not 1 <= self.execute <= self.actions_per_block:
            raise ValueError(f"execute must be in 1..{self.actions_per_block}, got {self.execute=}")
        choices = {"videoclean_rule": attn.VIDEOCLEAN_RULES, "bias_keys": attn.BIAS_KEYS,
                   "proxy_anchor": ("observed", "predicted"), "attention": ("sdpa", "flex")}
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ValueError(f"{name} must be one of {valid}, got {getattr(self, name)!r}")

    @classmethod
    def preset(cls, name: str, variant: str = "full", **overrides) -> "Config":
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name=}; valid: {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], "variant": variant, **overrides})

    @property
    def parts(self) -> Variant:
        return VARIANTS[self.variant]

    @property
    def frames_per_block(self) -> int:
        return 4 * self.latents_per_block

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

    def to_dict(self) -> dict:
        return asdict(self)


CHANGE_EVENT = 0.5  # normalised label jump that Config.action_change_weight emphasises

PRESETS = {
    # 30 x 3072 Wan2.2-TI2V-5B backbone: 4,999,787,712 parameters, about 5.04 B with our
    # tactile/action/state modules (test_full_preset_on_meta pins 4.8-5.3 B).
    "full": {},
    # Every structural feature at widths that train on two CPU cores: 1.36 M parameters
    # (test_tiny_preset_parameter_count).
    "tiny": dict(dim=128, depth=4, heads=4, ffn_dim=512, freq_dim=64, text_dim=32, text_len=32,
                 action_hidden=128, latent_channels=8, spatial_factor=8, vae_width=16,
                 image_size=(32, 64), tactile_size=(32, 64), blocks=2, latents_per_block=1,
                 actions_per_block=4, shift=1.0, sample_steps=8, execute=2),
}

# ----------------------------------------------------------------------------- batch contract


def batch_spec(cfg: Config) -> dict:
    """key -> (shape with None for free sizes, dtype, (low, high) or None)."""
    t, c, k, d = cfg.frames, cfg.blocks, cfg.actions, cfg.action_dim
    spec = {
        "video": ((None, t, 3, None, None), torch.uint8, None),
        "state": ((None, c, d), torch.float32, (-1.0, 1.0)),
        "action": ((None, k, d), torch.float32, (-1.0, 1.0)),
        "action_mask": ((None, k, d), torch.bool, None),
        "text_tokens": ((None, cfg.text_len), torch.int64, (0, 255)),
    }
    if cfg.parts.tactile:
        spec["tactile"] = ((None, t, 3, None, None), torch.uint8, None)
        spec["tactile_prev"] = ((None, 3, None, None), torch.uint8, None)
    return spec


def check_batch(cfg: Config, batch: dict) -> int:
    """Raise ValueError naming the first bad key; return the batch size."""
    spec = batch_spec(cfg)
    latent = (None, cfg.latent_channels, cfg.latent_frames)
    optional = {"video_latents": (latent + cfg.latent_hw(cfg.image_size), torch.float32, None),
                "tactile_latents": (latent + cfg.latent_hw(cfg.tactile_size), torch.float32, None),
                "frame_valid": ((None, cfg.frames), torch.bool, None),
                "tactile_proxy": ((None, cfg.blocks, cfg.frames_per_block, 6), torch.float32, None),
                "touch_bias": ((None, cfg.blocks), torch.float32, None)}
    spec.update({k: v for k, v in optional.items() if k in batch})
    size = None
    for key, (shape, dtype, bounds) in spec.items():
        if key not in batch:
            raise ValueError(f"batch is missing {key!r}: expected {dtype} of shape {shape}")
        x = batch[key]
        want = ("B",) + tuple(shape[1:])
        if not isinstance(x, torch.Tensor) or x.dtype != dtype or x.ndim != len(shape) or any(
                s is not None and s != n for s, n in zip(shape, x.shape)):
            got = (x.dtype, tuple(x.shape)) if isinstance(x, torch.Tensor) else type(x)
            raise ValueError(f"batch[{key!r}]: expected {dtype} of shape {want}, got {got}")
        size = size or x.shape[0]
        if x.shape[0] != size:
            raise ValueError(f"batch[{key!r}] has batch size {x.shape[0]}, expected {size}")
        if x.is_floating_point() and not torch.isfinite(x).all():
            raise ValueError(f"batch[{key!r}] contains NaN or inf")
        if bounds and x.numel() and (x.min() < bounds[0] or x.max() > bounds[1]):
            raise ValueError(f"batch[{key!r}] must lie in [{bounds[0]}, {bounds[1]}], "
                             f"got [{x.min().item()}, {x.max().item()}]")
    return size


def tokenize(texts: list, length: int) -> torch.Tensor:
    """Instructions -> (B, length) int64 UTF-8 bytes, 0-padded; the text stand-in's tokens."""
    out = torch.zeros(len(texts), length, dtype=torch.int64)
    for i, text in enumerate(texts):
        codes = list(text.encode("utf-8"))[:length]
        out[i, : len(codes)] = torch.tensor(codes, dtype=torch.int64)
    return out


def example_batch(cfg: Config, batch_size: int = 2, seed: int = 0) -> dict:
    """A valid random batch for any preset and variant (smooth images, so Phi is not noise)."""
    g = torch.Generator().manual_seed(seed)

    def frames(lead, size):
        coarse = torch.rand(*lead, 3, size[0] // 4, size[1] // 4, generator=g)
        up = F.interpolate(coarse.flatten(0, -4), size=size, mode="bilinear")
        return (255 * up).round().to(torch.uint8).unflatten(0, lead)

    b, k, d = batch_size, cfg.actions, cfg.action_dim
    mask = torch.ones(b, k, d, dtype=torch.bool)
    mask[..., -1] = False  # the 7-D action is zero-padded to D_a = 8
    return {
        "video": frames((b, cfg.frames), cfg.image_size),
        "tactile": frames((b, cfg.frames), cfg.tactile_size),
        "tactile_prev": frames((b,), cfg.tactile_size),
        "state": torch.rand(b, cfg.blocks, d, generator=g) * 2 - 1,
        "action": (torch.rand(b, k, d, generator=g) * 2 - 1) * mask,
        "action_mask": mask,
        "text_tokens": tokenize(["insert the peg into the hole"] * b, cfg.text_len),
    }


def normalize(x: torch.Tensor, q01: torch.Tensor, q99: torch.Tensor) -> torch.Tensor:
    """Eq. S6: clip(2 (x - q01) / (q99 - q01) - 1, -1, 1); zero-range dims keep their value."""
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
    """Eq. S1: [left | right] along the width, then the whole mosaic resized to `size`."""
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
    """Stand-in for Wan2.2's causal VAE: 1 + 4k frames -> 1 + k latents, first frame alone.

    The first frame is repeated three times in front, so every latent frame is one group of 4
    and latent 0 depends on frame 0 only. A deterministic autoencoder is enough here: it is
    trained on reconstruction, then frozen.
    """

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
        """decode(z) and, for each causal conv of the decoder, its input frames (B, w, T, ..)
        after two zero frames: the left context that decode_next() continues from."""
        h, context = self._frames(z)[:, :, 3:], []
        for layer in self.decoder:
            if isinstance(layer, CausalConv3d):
                context.append(F.pad(h, (0, 0, 0, 0, 2, 0)))
            h = layer(h)
        return h, context

    def decode_next(self, z: torch.Tensor, context: list) -> torch.Tensor:
        """The frames (B, 3, 4k, H, W) of latents z (B, z, k, h, w) that follow a decoded past,
        equal to the last 4k frames of decoding past and z together. context: per causal conv,
        the two input frames before z's, as sliced from decode_with_context(). Wan's VAE
        decodes chunk by chunk with such a feature cache."""
        h, convs = self._frames(z), iter(context)
        for layer in self.decoder:
            if isinstance(layer, CausalConv3d):
                h = nn.Conv3d.forward(layer, torch.cat([next(convs), h], dim=2))
            else:
                h = layer(h)
        return h

    def loss(self, x: torch.Tensor) -> torch.Tensor:
        """Reconstruction loss used to pretrain the stand-in: MSE + L1 on [-1, 1] frames."""
        rec = self.decode(self.encode(x))
        return F.mse_loss(rec, x) + F.l1_loss(rec, x)

    def freeze(self) -> "CausalVAE":
        """Eval mode and no gradient into the weights; gradients still reach the inputs.

        The weights go channels-last, which makes the CPU's 3-D convolutions about 1.3x faster
        with the same results (the convolutions' outputs follow the weights' layout)."""
        self.eval().requires_grad_(False).to(memory_format=torch.channels_last_3d)
        for p in self.parameters():
            p.grad = None  # stale pretraining gradients must not reach a global grad norm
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

    def reset_parameters(self):
        nn.init.uniform_(self.embed.weight, -3**0.5, 3**0.5)  # unit variance
        with torch.no_grad():
            self.embed.weight[0] = 0

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.embed(tokens)  # (B, L, text_dim)


# ----------------------------------------------------------------------------- flow matching


def interpolate(x0: torch.Tensor, eps: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Eq. 2: x_s = (1 - s) x0 + s eps."""
    return (1 - s) * x0 + s * eps


def velocity_target(x0: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """Eq. 2: u = eps - x0."""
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


# ----------------------------------------------------------------------------- DiT


def sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    """(...,) -> (..., dim) timestep features, cos then sin, as Wan's sinusoidal_embedding_1d."""
    half = dim // 2
    freqs = torch.pow(10000, -torch.arange(half, device=t.device, dtype=torch.float64) / half)
    angles = t.double()[..., None] * freqs
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1).float()


def rope_frequencies(head_dim: int) -> tuple:
    """Wan's 3-D split of the rotary channels (t, h, w) and the 1-D set over all channels."""
    def freqs(d):
        return 1.0 / torch.pow(10000, torch.arange(0, d, 2, dtype=torch.float64) / d)
    d_hw = 2 * (head_dim // 6)
    return (freqs(head_dim - 2 * d_hw), freqs(d_hw), freqs(d_hw)), freqs(head_dim)


def rope_angles(layout: attn.TokenLayout, head_dim: int, video_hw: tuple, tactile_tokens: int,
                latents_per_block: int, actions_per_block: int) -> torch.Tensor:
    """(N, head_dim / 2) rotation angles: 3-D RoPE for video, 1-D RoPE for everything else.

    Clean and noisy copies of a frame share their positions (teacher forcing). The 1-D positions
    share one time axis in units of latent frames x P, P = tactile patches per frame, so that
    each block's touch, actions and state sit together: a tactile token at frame * P + patch,
    the actions of a block spread over its frames, a block's state at its anchor frame.
    """
    (f_t, f_h, f_w), f_1d = rope_frequencies(head_dim)
    g, frame, block = layout.group, layout.frame.double(), layout.block.double()
    # Position of each token inside its frame, from its order within the group.
    order = torch.zeros(len(layout), dtype=torch.float64)
    for gid in (attn.VIDEO, attn.TACTILE_HISTORY, attn.FUTURE_TACTILE):
        hit = g == gid
        per = video_hw[0] * video_hw[1] if gid == attn.VIDEO else tactile_tokens
        order[hit] = torch.arange(int(hit.sum()), dtype=torch.float64) % max(per, 1)
    row, col = torch.div(order, video_hw[1], rounding_mode="floor"), order % video_hw[1]
    video = torch.cat([frame[:, None] * f_t, row[:, None] * f_h, col[:, None] * f_w], dim=1)
    p = float(tactile_tokens)
    pos = frame * p + order  # tactile
    pos = torch.where(g == attn.ACTION, p * (1 + frame * latents_per_block / actions_per_block),
                      pos)
    pos = torch.where(g == attn.STATE, p * (block - 1) * latents_per_block, pos)
    return torch.where((g == attn.VIDEO)[:, None], video, pos[:, None] * f_1d).float()


def apply_rope(x: torch.Tensor, rope: torch.Tensor) -> torch.Tensor:
    """x: (B, H, N, d) with channel pairs (2i, 2i + 1) rotated by the angles whose cos and sin
    are rope (2, N, d / 2), computed once per layout (TactileWAM.rope)."""
    cos, sin = rope.to(x.dtype)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).flatten(-2)


def patchify(lat: torch.Tensor) -> torch.Tensor:
    """(B, z, F, h, w) -> (B, F * h/2 * w/2, 4 z) 2x2 patches, channel last as in Wan's head."""
    b, z, f, h, w = lat.shape
    p = lat.view(b, z, f, h // 2, 2, w // 2, 2).permute(0, 2, 3, 5, 4, 6, 1)
    return p.reshape(b, -1, 4 * z)


def unpatchify(x: torch.Tensor, frames: int, grid: tuple) -> torch.Tensor:
    """(B, F * gh * gw, 4 z) -> (B, z, F, 2 gh, 2 gw), the inverse of patchify.

    Output index (q * 2 + r) * z + c is channel c at pixel offset (q, r) of its patch, the order
    of Wan's unpatchify ('fhwpqrc -> cfphqwr'), so a Wan head checkpoint decodes correctly.
    """
    b = x.shape[0]
    x = x.view(b, frames, grid[0], grid[1], 2, 2, -1).permute(0, 6, 1, 2, 4, 3, 5)
    return x.reshape(b, -1, frames, 2 * grid[0], 2 * grid[1])


GEMM_MIN_ROWS = 16  # below this many rows the CPU's GEMM takes kernels that round otherwise


class Linear(nn.Linear):
    """nn.Linear whose every row comes out the same however many rows come with it.

    Below about 16 rows the CPU's GEMM switches to kernels that round differently, so one
    trial's 4 action and 1 state rows would not give what they give inside a batched
    evaluation call. Fewer rows are padded with zeros; training batches never are that few.
    """

    def forward(self, x):
        rows = math.prod(x.shape[:-1])
        if x.device.type != "cpu" or rows >= GEMM_MIN_ROWS or rows == 0:
            return super().forward(x)
        padded = F.pad(x.reshape(rows, x.shape[-1]), (0, 0, 0, GEMM_MIN_ROWS - rows))
        return super().forward(padded)[:rows].reshape(*x.shape[:-1], self.out_features)


@contextmanager
def without_onednn():
    """CPU convolutions through ATen's own kernels, which compute each sample on its own;
    oneDNN's pick their blocking by batch size, so a batched evaluation call would round
    otherwise than a trial alone. Training keeps oneDNN (its batch size never changes)."""
    was = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = was


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x):
        return x * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + self.eps).to(x.dtype) \
            * self.weight


class Attention(nn.Module):
    """Multi-head attention with q/k RMSNorm over the whole width (Wan); self or cross."""

    def __init__(self, dim: int, heads: int, eps: float):
        super().__init__()
        self.q, self.k, self.v, self.o = (Linear(dim, dim) for _ in range(4))
        self.norm_q, self.norm_k = RMSNorm(dim, eps), RMSNorm(dim, eps)
        self.heads = heads

    def split(self, x):
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (B, H, N, d)

    def keys_values(self, src):
        """(B, N, D) -> k, v (B, H, N, d): for cross-attention, once per text context."""
        return self.split(self.norm_k(self.k(src))), self.split(self.v(src))

    def forward(self, x, context_kv=None, rope=None, mask=None, cache=None, backend="sdpa"):
        """Self-attention with RoPE, or cross-attention on context_kv from keys_values().

        cache: (k, v) of earlier tokens to prepend; returns (output, (k, v) of these tokens).
        """
        q = self.split(self.norm_q(self.q(x)))
        k, v = self.keys_values(x) if context_kv is None else context_kv
        if rope is not None:  # self-attention: q and k are the same tokens
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        kv = (k, v)
        if cache is not None:
            k, v = torch.cat([cache[0], k], dim=2), torch.cat([cache[1], v], dim=2)
        if mask is None:
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            out = attn.attend(q, k, v, mask, backend)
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
        self.ffn = nn.Sequential(Linear(d, cfg.ffn_dim), nn.GELU(approximate="tanh"),
                                 Linear(cfg.ffn_dim, d))
        self.modulation = nn.Parameter(torch.zeros(1, 6, d))
        self.backend = cfg.attention

    def forward(self, x, e, text, rope, mask, cache=None):
        """x: (B, N, D); e: (B, N, 6, D) projected per-token time; text: the text context
        (B, L, D), or this layer's cross-attention (k, v) of it; returns (x, (k, v))."""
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
        self.head = Linear(dim, out)
        self.modulation = nn.Parameter(torch.zeros(1, 2, dim))

    def features(self, x, e0):
        shift, scale = (self.modulation[:, None] + e0[:, :, None]).unbind(2)
        return modulate(self.norm(x), shift, scale)


# ----------------------------------------------------------------------------- the model


WAN_BACKBONE = ("patch_embedding", "text_embedding", "time_embedding", "time_projection",
                "blocks", "head")


class TactileWAM(nn.Module):
    """Wan-style DiT over [video | tactile history | future tactile | action | state] tokens."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        d, z, parts = cfg.dim, cfg.latent_channels, cfg.parts
        # Wan2.2 backbone, named as its state dict so a real checkpoint loads without a key map.
        self.patch_embedding = nn.Conv3d(z, d, (1, 2, 2), stride=(1, 2, 2))
        self.text_embedding = nn.Sequential(Linear(cfg.text_dim, d),
                                            nn.GELU(approximate="tanh"), Linear(d, d))
        self.time_embedding = nn.Sequential(Linear(cfg.freq_dim, d), nn.SiLU(),
                                            Linear(d, d))
        self.time_projection = nn.Sequential(nn.SiLU(), Linear(d, 6 * d))
        self.blocks = nn.ModuleList(WanBlock(cfg) for _ in range(cfg.depth))
        self.head = Head(d, z * 4, cfg.eps)
        # New modules: touch, action and state tokenisers and heads (App. B).
        if parts.tactile:
            self.tactile_embedding = Linear(4 * z, d)
            self.tactile_modality = nn.Parameter(torch.zeros(d))
            self.tactile_head = Linear(d, 4 * z)
        self.action_embedding = Linear(cfg.action_dim, d)
        self.action_time = nn.Sequential(Linear(2 * d, d), nn.SiLU(), Linear(d, d))
        self.action_head = nn.Sequential(Linear(d, cfg.action_hidden), nn.ReLU(),
                                         Linear(cfg.action_hidden, cfg.action_dim))
        self.state_embedding = nn.Sequential(Linear(cfg.action_dim, d), nn.SiLU(),
                                             Linear(d, d))
        # Frozen stand-ins for the Wan VAE and UMT5.
        self.vae = CausalVAE(z, cfg.spatial_factor, cfg.vae_width)
        self.text_encoder = TextStandIn(cfg.text_dim)
        if cfg.state_in_actions:
            self.action_state = Linear(cfg.action_dim, d)
        for name in ("action", "state"):  # 1st / 99th percentiles, set from the data
            self.register_buffer(f"{name}_q01", torch.full((cfg.action_dim,), -1.0))
            self.register_buffer(f"{name}_q99", torch.ones(cfg.action_dim))

        vh, vw = cfg.latent_hw(cfg.image_size)
        th, tw = cfg.latent_hw(cfg.tactile_size)
        self.video_grid, self.tactile_grid = (vh // 2, vw // 2), (th // 2, tw // 2)
        with torch.device("cpu"):  # index tables stay real even when the weights are on meta
            self.schedule = FlowSchedule(cfg.train_levels, cfg.shift)
            layout = attn.token_layout(cfg.blocks, cfg.latents_per_block, vh * vw // 4,
                                       th * tw // 4, cfg.actions_per_block, parts.tactile)
            allowed = attn.build_mask(layout, parts.videoclean, cfg.videoclean_rule,
                                      cfg.actions_read_future_touch)
            angles = rope_angles(layout, d // cfg.heads, self.video_grid, th * tw // 4,
                                 cfg.latents_per_block, cfg.actions_per_block)
        self.layout = layout
        self.register_buffer("allowed", allowed, persistent=False)
        self.register_buffer("angles", angles, persistent=False)
        # Constant per layout, so built here rather than at every step or layer.
        self.register_buffer("rope", torch.stack([angles.cos(), angles.sin()]), persistent=False)
        self.register_buffer("mask", attn.additive_mask(allowed), persistent=False)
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
        outputs = [self.head.head, self.action_head[2]]
        if self.cfg.state_in_actions:  # starts as the paper's model
            outputs.append(self.action_state)
        if self.cfg.parts.tactile:
            outputs.append(self.tactile_head)
        for m in outputs:
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    @property
    def device(self):
        return self.action_q01.device

    # ------------------------------------------------------------------ tokens

    def embed_video(self, lat: torch.Tensor) -> torch.Tensor:
        """(B, z, F, h, w) -> (B, F * h/2 * w/2, D)."""
        return self.patch_embedding(lat).flatten(2).transpose(1, 2)

    def embed_tactile(self, lat: torch.Tensor) -> torch.Tensor:
        """(B, z, F, h, w) -> (B, F * h/2 * w/2, D) via 2x2 patches of 4z values."""
        return self.tactile_embedding(patchify(lat)) + self.tactile_modality

    def embed_action(self, a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Eq. S3: actions (B, K, D_a) and noise levels (B, K) -> (B, K, D)."""
        x = torch.cat([self.action_embedding(a), sinusoidal(t, self.cfg.dim)], dim=-1)
        return self.action_time(x)

    # ------------------------------------------------------------------ backbone

    def run_blocks(self, x, t, text, rope, mask, caches=None):
        """x: (B, N, D), t: (B, N) noise levels in [0, 1000); text: the context (B, L, D) from
        text_context(), or its per-layer keys and values from text_keys_values().

        Returns the last block's output (B, N, D), the time embedding e0 (B, N, D) and each
        layer's (k, v) of these tokens.
        """
        e0 = self.time_embedding(sinusoidal(t, self.cfg.freq_dim))  # (B, N, D)
        e = self.time_projection(e0).unflatten(-1, (6, self.cfg.dim))  # (B, N, 6, D)
        kvs = []
        for i, block in enumerate(self.blocks):
            cache = None if caches is None else caches[i]
            text_i = text[i] if isinstance(text, list) else text
            if self.cfg.grad_checkpoint and self.training:
                x, kv = checkpoint(block, x, e, text_i, rope, mask, cache, use_reentrant=False)
            else:
                x, kv = block(x, e, text_i, rope, mask, cache)
            kvs.append(kv)
        return x, e0, kvs

    def embed_tokens(self, layout: attn.TokenLayout, inputs: dict, t: torch.Tensor):
        """The token sequence of `layout` from its inputs, in layout order -> (B, N, D).

        inputs: clean_video, video (noisy), clean_tactile, tactile (noisy) latents
        (B, z, F, h, w); action (B, K, D_a) noisy actions; state (B, C', D_a). A missing key
        has no tokens in `layout`. t: (B, N) per-token noise levels (the actions' time input).
        """
        kinds = {"clean_video": (attn.VIDEO, True), "video": (attn.VIDEO, False),
                 "clean_tactile": (attn.TACTILE_HISTORY, True),
                 "tactile": (attn.FUTURE_TACTILE, False), "action": (attn.ACTION, False),
                 "state": (attn.STATE, False)}
        parts = []
        for key, (group, clean) in kinds.items():
            if inputs.get(key) is None:
                continue
            first = layout.span(group, clean).start
            if key == "action":
                tokens = self.embed_action(inputs[key], t[:, layout.span(attn.ACTION, False)])
                if self.cfg.state_in_actions:  # (B, C', D_a) -> each block's actions
                    state = self.action_state(inputs["state"])
                    tokens = tokens + state.repeat_interleave(self.cfg.actions_per_block, dim=1)
            elif key == "state":
                tokens = self.state_embedding(inputs[key])
            elif group == attn.VIDEO:
                tokens = self.embed_video(inputs[key])
            else:
                tokens = self.embed_tactile(inputs[key])
            parts.append((first, tokens))
        x = torch.cat([tokens for _, tokens in sorted(parts, key=lambda p: p[0])], dim=1)
        if x.shape[1] != len(layout):
            raise ValueError(f"inputs make {x.shape[1]} tokens, the layout has {len(layout)}")
        return x

    def velocities(self, x: torch.Tensor, e0: torch.Tensor, layout: attn.TokenLayout) -> dict:
        """Heads on the noisy tokens of `layout`: video, tactile latents (B, z, F, h, w), action.

        Video goes through Wan's modulated head. The tactile and action heads read the block
        output directly, as DreamZero's action decoder does; App. B gives both as plain layers.
        """
        video = layout.span(attn.VIDEO, False)
        grid = self.video_grid[0] * self.video_grid[1]
        frames = (video.stop - video.start) // grid
        out = {"video": unpatchify(self.head.head(self.head.features(x[:, video], e0[:, video])),
                                   frames, self.video_grid)}
        if self.cfg.parts.tactile:
            touch = layout.span(attn.FUTURE_TACTILE, False)
            grid = self.tactile_grid[0] * self.tactile_grid[1]
            out["tactile"] = unpatchify(self.tactile_head(x[:, touch]),
                                        (touch.stop - touch.start) // grid, self.tactile_grid)
        out["action"] = self.action_head(x[:, layout.span(attn.ACTION, False)])
        return out

    def denoise(self, layout, inputs, t, text, rope, mask, caches=None) -> dict:
        """The one denoiser path of training and sampling: tokens -> blocks -> velocities."""
        x, e0, _ = self.run_blocks(self.embed_tokens(layout, inputs, t), t, text, rope, mask,
                                   caches)
        return self.velocities(x, e0, layout)

    def text_context(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.text_embedding(self.text_encoder(tokens))  # (B, L, D)

    def text_keys_values(self, tokens: torch.Tensor) -> list:
        """Each layer's cross-attention (k, v) of the text, computed once for all Euler steps."""
        context = self.text_context(tokens)
        return [block.cross_attn.keys_values(context) for block in self.blocks]

    # ------------------------------------------------------------------ inputs

    @torch.no_grad()
    def encode(self, frames: torch.Tensor, size: tuple) -> tuple:
        """uint8 (B, T, 3, H, W) -> (latents (B, z, 1 + (T - 1) / 4, h, w), unit frames)."""
        unit = to_unit(frames.to(self.device), size)
        return self.vae.encode(vae_input(unit)), unit

    def block_bias(self, tactile_unit, tactile_prev, blocks):
        """b_c for blocks 1..blocks from observed frames only, (B, blocks)."""
        cfg = self.cfg
        prev = to_unit(tactile_prev.to(self.device), cfg.tactile_size)
        f_obs = proxy.observed_proxy(tactile_unit, prev, blocks, cfg.frames_per_block)
        return proxy.touch_bias(f_obs, cfg.bias_alpha, cfg.bias_theta, cfg.bias_temperature,
                                cfg.bias_max)

    @torch.no_grad()
    def touch_targets(self, tactile: torch.Tensor, tactile_prev: torch.Tensor) -> dict:
        """What the loss reads from observed touch alone, uint8 frames (B, T, 3, Ht, Wt) and
        (B, 3, Ht, Wt) -> tactile_proxy F* of every transition (Eq. S9), (B, C, 4 L, 6), and
        touch_bias b_c (B, C). They depend on the data only, so train.py computes them once."""
        unit, c = to_unit(tactile.to(self.device), self.cfg.tactile_size), self.cfg.blocks
        return {"tactile_proxy": proxy.transition_proxy(unit, c),
                "touch_bias": self.block_bias(unit, tactile_prev, c)}

    def attention_mask(self, layout, mask, bias=None):
        """The additive mask (1, 1, N, N) of `layout`, plus the touch bias when the variant has
        it (B, 1, N, N)."""
        if bias is None or not self.cfg.parts.touch_bias:
            return mask
        full_bias = attn.bias_matrix(layout, bias, self.cfg.latents_per_block, self.cfg.bias_keys)
        return mask + full_bias[:, None]

    # ------------------------------------------------------------------ training

    def forward(self, batch: dict, generator=None, noise: dict | None = None) -> tuple:
        """forward(batch) -> (loss, logs), so DDP and FSDP wrappers see the training call."""
        return self.loss(batch, generator, noise)

    def draw_noise(self, batch_size: int, generator=None) -> dict:
        """The random draws of one loss call: block noise levels and Gaussian noise (CPU).

        generator: one torch.Generator for every draw, or a dict of streams from
        noise_streams(), one per draw, so that variants with and without touch draw the same
        levels and video and action noise. Drawn apart from loss() so that data-parallel ranks
        can draw the global batch's noise and take their slice, which makes N processes match one.
        """
        cfg = self.cfg
        streams = generator if isinstance(generator, dict) else defaultdict(lambda: generator)
        lat = (batch_size, cfg.latent_channels, cfg.blocks * cfg.latents_per_block)
        noise = {"level": torch.randint(0, cfg.train_levels, (batch_size, cfg.blocks),
                                        generator=streams["level"]),
                 "video": torch.randn(*lat, *cfg.latent_hw(cfg.image_size),
                                      generator=streams["video"]),
                 "action": torch.randn(batch_size, cfg.actions, cfg.action_dim,
                                       generator=streams["action"])}
        if cfg.parts.tactile:
            noise["tactile"] = torch.randn(*lat, *cfg.latent_hw(cfg.tactile_size),
                                           generator=streams["tactile"])
        return noise

    def loss(self, batch: dict, generator=None, noise: dict | None = None) -> tuple:
        """Flow-matching losses (Eq. 3, 16) and the proxy loss (Eq. 15) on one batch.

        Batch keys (B = batch size, T = cfg.frames = 1 + 4 C L, K = C * actions_per_block):
          video         uint8 (B, T, 3, H, W)   RGB frames; frame 0 is the clean condition
          tactile       uint8 (B, T, 3, Ht, Wt) [left | right] mosaics (not for variant rgb)
          tactile_prev  uint8 (B, 3, Ht, Wt)    mosaic 4 L frames before frame 0 (Eq. 11)
          state         float32 (B, C, D_a)     normalised state at each block's anchor, [-1, 1]
          action        float32 (B, K, D_a)     normalised expert actions, [-1, 1], 0 if padded
          action_mask   bool (B, K, D_a)        valid action elements (padding dims, episode end)
          text_tokens   int64 (B, text_len)     instruction bytes from tokenize(), 0 = padding
        Frames of any size are resized bilinearly to cfg.image_size / cfg.tactile_size.
        Optional: frame_valid bool (B, T), False for frames past the episode's end (repeats of
        its last frame): video and tactile latents that hold one, and proxy transitions into
        one, are left out of the losses. video_latents / tactile_latents (B, z, 1 + C L, h, w)
        are the frozen VAE's encodings of the frames, and tactile_proxy / touch_bias what
        touch_targets() reads from the observed touch: all precomputed once per window.
        noise: the draws from draw_noise() (default: drawn here from `generator`).
        Returns (loss, logs) with float logs loss, video, tactile, action, proxy (unweighted
        SmoothL1) and {video, tactile, action, proxy}/block{c} for c = 1..C.
        """
        cfg, parts = self.cfg, self.cfg.parts
        b = check_batch(cfg, batch)
        dev, c, lpb = self.device, cfg.blocks, cfg.latents_per_block
        zv = batch.get("video_latents")  # (B, z, 1 + C L, h, w)
        if zv is None:
            zv, _ = self.encode(batch["video"], cfg.image_size)
        zv = zv.to(dev)
        frame_valid = batch.get("frame_valid")
        if frame_valid is None:
            frame_valid = torch.ones(b, cfg.frames, dtype=torch.bool)
        frame_valid = frame_valid.to(dev)
        # A future latent is valid when all 4 frames it encodes are (B, C L).
        latent_valid = frame_valid[:, 1:].unflatten(1, (c * lpb, 4)).all(-1)
        latent_valid = latent_valid[:, :, None, None, None]  # as (B, C L, z, h, w)

        # One noise level per causal block, shared by its video, tactile and action targets.
        noise = noise or self.draw_noise(b, generator)
        level = noise["level"].to(dev)
        sigma, weight = self.schedule.sigmas[level], self.schedule.weights[level]  # (B, C)
        eps_v, eps_a = noise["video"].to(dev), noise["action"].to(dev)
        s_lat = sigma.repeat_interleave(lpb, dim=1)[:, None, :, None, None]  # (B, 1, C L, 1, 1)
        s_act = sigma.repeat_interleave(cfg.actions_per_block, dim=1)[..., None]  # (B, K, 1)
        action = batch["action"].to(dev)
        layout, last_clean = self.layout, 1 + (c - 1) * lpb
        inputs = {"clean_video": zv[:, :, :last_clean],
                  "video": interpolate(zv[:, :, 1:], eps_v, s_lat),
                  "action": interpolate(action, eps_a, s_act), "state": batch["state"].to(dev)}
        bias = None
        if parts.tactile:
            eps_t = noise["tactile"].to(dev)
            zt = batch.get("tactile_latents")
            if zt is None:
                zt, _ = self.encode(batch["tactile"], cfg.tactile_size)
            zt = zt.to(dev)
            inputs.update(clean_tactile=zt[:, :, :last_clean],
                          tactile=interpolate(zt[:, :, 1:], eps_t, s_lat))
            touch = {k: batch[k].to(dev) for k in ("tactile_proxy", "touch_bias") if k in batch}
            if len(touch) < 2:
                touch = self.touch_targets(batch["tactile"], batch["tactile_prev"])
            bias = touch["touch_bias"]
        t_tok = layout.levels(sigma * cfg.train_levels)  # (B, N)
        mask = self.attention_mask(layout, self.mask, bias)
        v = self.denoise(layout, inputs, t_tok, self.text_context(batch["text_tokens"].to(dev)),
                         self.rope, mask)

        logs = {}
        l_video = self._weighted(v["video"], velocity_target(zv[:, :, 1:], eps_v), weight,
                                 latent_valid, "video", logs)
        l_action = self._weighted(v["action"], velocity_target(action, eps_a), weight,
                                  batch["action_mask"].to(dev), "action", logs,
                                  emphasis=self.change_emphasis(action, batch["action_mask"]))
        total = l_video + l_action
        logs["tactile"] = logs["proxy"] = 0.0
        if parts.tactile:
            l_touch = self._weighted(v["tactile"], velocity_target(zt[:, :, 1:], eps_t), weight,
                                     latent_valid, "tactile", logs)
            total = total + cfg.lambda_tactile * l_touch
            with torch.set_grad_enabled(parts.proxy_loss and torch.is_grad_enabled()):
                x0_hat = predict_x0(inputs["tactile"], v["tactile"], s_lat)
                f_hat = self.predicted_proxy(zt, x0_hat)
                # Transition k (frame k - 1 -> k) is valid when frame k is (B, C, n).
                valid = frame_valid[:, 1:].unflatten(1, (c, -1))
                f_star = touch["tactile_proxy"]
                l_proxy = proxy.proxy_loss(f_hat, f_star, weight=1.0, valid=valid)
            for i in range(c):
                logs[f"proxy/block{i + 1}"] = proxy.proxy_loss(
                    f_hat[:, i:i + 1], f_star[:, i:i + 1], 1.0, valid[:, i:i + 1]).item()
            logs["proxy"] = l_proxy.item()
            if parts.proxy_loss:
                total = total + cfg.lambda_proxy * l_proxy
        logs["loss"] = total.item()
        return total, logs

    def predicted_proxy(self, zt: torch.Tensor, x0_hat: torch.Tensor) -> torch.Tensor:
        """Eq. 14 / S9: Phi over decoded predicted touch, (B, C, 4 L, 6).

        zt: observed tactile latents (B, z, 1 + C L, h, w); x0_hat: predicted clean future
        latents (B, z, C L, h, w). With proxy_anchor "observed", block c is decoded after the
        observed latents of blocks < c, so its first transition starts at the observed anchor
        I_{u_c} (as teacher forcing conditions block c) and its gradient reaches block c only.
        "predicted" decodes the whole predicted sequence once: block c's anchor is then block
        c - 1's prediction. The causal decoder makes frames of block c depend on latents <= c.
        """
        cfg, lpb, n = self.cfg, self.cfg.latents_per_block, self.cfg.frames_per_block
        if cfg.proxy_anchor == "predicted":
            decoded = self.vae.decode(torch.cat([zt[:, :, :1], x0_hat], dim=2))
            return proxy.transition_proxy((decoded.transpose(1, 2) + 1) / 2, cfg.blocks)
        # The observed past is decoded once, without gradient; every block's prediction then
        # continues from its anchor's context in one batched call (rows c * B + b).
        c_all, b = cfg.blocks, zt.shape[0]
        with torch.no_grad():
            observed, context = self.vae.decode_with_context(zt[:, :, :1 + (c_all - 1) * lpb])
        anchors = [c * n for c in range(c_all)]  # u_c, block c's last observed frame
        context = [torch.cat([h[:, :, u + 1:u + 3] for u in anchors]) for h in context]
        x0_blocks = x0_hat.unflatten(2, (c_all, lpb)).movedim(2, 0).flatten(0, 1)  # (C B, z, L..)
        predicted = self.vae.decode_next(x0_blocks, context).unflatten(0, (c_all, b))
        anchor = torch.stack([observed[:, :, u] for u in anchors])[:, :, :, None]
        frames = (torch.cat([anchor, predicted], dim=3).transpose(2, 3) + 1) / 2  # (C, B, n + 1..)
        return proxy.phi(frames[:, :, :-1], frames[:, :, 1:]).transpose(0, 1)  # (B, C, n, 6)

    def change_emphasis(self, action: torch.Tensor, mask: torch.Tensor) -> torch.Tensor | None:
        """Per-element action-loss factors (B, K, D_a) of Config.action_change_weight: 1, or
        1 + w where the label jumps by more than CHANGE_EVENT from the window's step before.
        Such steps are rare (a grip closes and opens once an episode) and the rest of the
        window often shows the previous action (touch feels the held object), so without
        weight a policy can learn to repeat it. None when the weight is 0 (the paper)."""
        w = self.cfg.action_change_weight
        if not w:
            return None
        mask = mask.to(action.device)
        jump = (action[:, 1:] - action[:, :-1]).abs() > CHANGE_EVENT
        jump = jump & mask[:, 1:] & mask[:, :-1]
        return 1 + w * torch.cat([torch.zeros_like(jump[:, :1]), jump], 1).to(action.dtype)

    def _weighted(self, pred, target, weight, valid, name, logs, emphasis=None):
        """Timestep-weighted MSE averaged over valid elements, overall and per block.

        valid: None, or a bool tensor broadcastable to pred (latents: as (B, C L, z, h, w)).
        emphasis: None, or per-element factors on the error (the sums over `valid` still
        normalise, so factors above 1 add weight).
        """
        c = self.cfg.blocks
        if pred.ndim == 5:  # latents (B, z, C L, h, w) -> (B, C L, z, h, w)
            pred, target = pred.transpose(1, 2), target.transpose(1, 2)
        err = (pred - target).pow(2)
        if emphasis is not None:
            err = err * emphasis
        valid = torch.ones_like(err) if valid is None else valid.expand_as(err).float()
        err, valid = err.reshape(err.shape[0], c, -1), valid.reshape(err.shape[0], c, -1)
        weighted = err * weight[:, :, None] * valid
        per_block = weighted.sum((0, 2)) / valid.sum((0, 2)).clamp(min=1)
        for i, v in enumerate(per_block.tolist()):
            logs[f"{name}/block{i + 1}"] = v
        # Each sample averages over its own valid elements, then samples are averaged: the mean
        # over equal data-parallel shards is then exactly the mean over the whole batch.
        per_sample = weighted.sum((1, 2)) / valid.sum((1, 2)).clamp(min=1)
        loss = per_sample.mean()
        logs[name] = loss.item()
        return loss

    # ------------------------------------------------------------------ inference

    def draw_sample_noise(self, batch_size: int, generator=None) -> dict:
        """Initial noise of one sampled block: video, tactile latents and actions (CPU)."""
        cfg, lpb = self.cfg, self.cfg.latents_per_block
        lat = (batch_size, cfg.latent_channels, lpb)
        noise = {"video": torch.randn(*lat, *cfg.latent_hw(cfg.image_size), generator=generator),
                 "action": torch.randn(batch_size, cfg.actions_per_block, cfg.action_dim,
                                       generator=generator)}
        if cfg.parts.tactile:
            noise["tactile"] = torch.randn(*lat, *cfg.latent_hw(cfg.tactile_size),
                                           generator=generator)
        return noise

    @torch.no_grad()
    @without_onednn()
    def sample(self, obs: dict, block: int = 1, steps: int | None = None, use_cache: bool = True,
               generator: torch.Generator | None = None, noise: dict | None = None) -> dict:
        """Predict block `block` (1..C) given the clean past; Euler steps on the flow ODE.

        obs: video, tactile uint8 (B, 1 + (block - 1) 4 L, 3, H, W), the frames observed so far
        in this window; tactile_prev uint8 (B, 3, Ht, Wt); state float32 (B, D_a) normalised,
        the state at this block's anchor; text_tokens int64 (B, text_len).
        The clean past is encoded once and its keys/values cached for every Euler step
        (use_cache=False recomputes them, for checking). noise: initial noise as from
        draw_sample_noise() (default: drawn from `generator`). Returns video and tactile latents
        (B, z, L, h, w), normalised actions (B, K, D_a), un-normalised `action` and the touch
        bias (B,) of this block (zeros without it).
        """
        cfg, parts, dev = self.cfg, self.cfg.parts, self.device
        if not 1 <= block <= cfg.blocks:
            raise ValueError(f"block must be in 1..{cfg.blocks}, got {block=}")
        need = 1 + (block - 1) * cfg.frames_per_block
        keys = ["video", "tactile"] if parts.tactile else ["video"]
        for key in keys:
            if obs[key].ndim != 5 or obs[key].shape[1] != need:
                raise ValueError(f"obs[{key!r}] must be (B, {need}, 3, H, W) for {block=}, "
                                 f"got {tuple(obs[key].shape)}")
        steps = steps or cfg.sample_steps
        zv, _ = self.encode(obs["video"], cfg.image_size)
        b = zv.shape[0]
        lay = self.layout
        clean = lay.clean & (lay.block < block)
        noisy = ~lay.clean & (lay.block == block)
        order = torch.cat([clean.nonzero()[:, 0], noisy.nonzero()[:, 0]])  # clean first
        sub, n_clean = lay.select(order), int(clean.sum())
        past, now = lay.select(order[:n_clean]), lay.select(order[n_clean:])
        base_mask, rope = self.mask[:, :, order][:, :, :, order], self.rope[:, order]

        x = {k: v.to(dev) for k, v in (noise or self.draw_sample_noise(b, generator)).items()}
        clean_in = {"clean_video": zv}
        bias = torch.zeros(b, cfg.blocks, device=dev)
        if parts.tactile:
            zt, tac_unit = self.encode(obs["tactile"], cfg.tactile_size)
            clean_in["clean_tactile"] = zt
            bias[:, :block] = self.block_bias(tac_unit, obs["tactile_prev"], block)
        mask = self.attention_mask(sub, base_mask, bias if parts.tactile else None)
        text_kv = self.text_keys_values(obs["text_tokens"].to(dev))
        state = obs["state"].to(dev)[:, None]
        zeros = torch.zeros(b, n_clean, device=dev)
        caches = None
        if use_cache:  # clean tokens read only clean tokens, so their k/v never change
            _, _, caches = self.run_blocks(self.embed_tokens(past, clean_in, zeros), zeros,
                                           text_kv, rope[:, :n_clean],
                                           mask[:, :, :n_clean, :n_clean])

        sigmas = self.schedule.inference_sigmas(steps).tolist()
        for s, s_next in zip(sigmas[:-1], sigmas[1:]):
            level = torch.full((b, cfg.blocks), s * cfg.train_levels, device=dev)
            noisy_in = {"video": x["video"], "tactile": x.get("tactile"), "action": x["action"],
                        "state": state}
            if use_cache:
                v = self.denoise(now, noisy_in, now.levels(level), text_kv, rope[:, n_clean:],
                                 mask[:, :, n_clean:], caches)
            else:
                v = self.denoise(sub, {**clean_in, **noisy_in}, sub.levels(level), text_kv, rope,
                                 mask)
            x = {k: euler_step(x[k], v[k], s, s_next) for k in x}
        return {"video": x["video"], "tactile": x.get("tactile"),
                "action_normalized": x["action"], "bias": bias[:, block - 1],
                "action": unnormalize(x["action"], self.action_q01, self.action_q99)}

    def set_normalization(self, stats: dict):
        """stats: {'action_q01', 'action_q99', 'state_q01', 'state_q99'} arrays of D_a values."""
        for key, value in stats.items():
            getattr(self, key).copy_(torch.as_tensor(value, dtype=torch.float32))


def count_parameters(model: nn.Module, backbone_only: bool = False) -> int:
    """Parameters of the model (backbone_only: the Wan2.2 part, 4,999,787,712 in `full`)."""
    return sum(p.numel() for name, p in model.named_parameters()
               if not backbone_only or name.split(".")[0] in WAN_BACKBONE)


# ----------------------------------------------------------------------------- loading

RUN_DIR = "runs"  # train.py writes runs/<name>/ckpt.pt; eval.py finds checkpoints here
NOISE_STREAMS = ("index", "level", "video", "tactile", "action")


def noise_streams(seed: int) -> dict:
    """One generator per random draw of training: batch indices, noise levels, each noise.

    Separate streams make variants with and without touch, trained with one seed, see the same
    samples in the same order with the same levels and video and action noise (paired
    ablations); a single generator would shift every draw after the first tactile noise.
    """
    return {name: torch.Generator().manual_seed(seed * len(NOISE_STREAMS) + i)
            for i, name in enumerate(NOISE_STREAMS)}


def load_checkpoint(path: str, cfg: Config | None = None) -> dict:
    """Load a checkpoint, with a clear error for a truncated file or a mismatched config."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise
    except Exception as err:
        raise ValueError(f"checkpoint {path} is truncated or corrupt ({type(err).__name__}: "
                         f"{err}); delete it or train again") from err
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise ValueError(f"checkpoint {path} has no model/config entries: not a Tactile-WAM run")
    if cfg is not None:
        diff = {k: (v, cfg.to_dict().get(k)) for k, v in ckpt["config"].items()
                if cfg.to_dict().get(k) != v and k != "grad_checkpoint"}
        if diff:
            lines = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, (a, b) in
                              diff.items())
            raise ValueError(f"checkpoint {path} does not match the config ({lines})")
    return ckpt


def model_from_checkpoint(ckpt: dict, weights: str = "ema") -> TactileWAM:
    """Rebuild the model of a checkpoint; weights 'ema' or 'raw'."""
    model = TactileWAM(Config(**ckpt["config"]))  # Config turns the saved sizes into tuples
    model.load_state_dict(ckpt["model"])
    if weights == "ema":
        model.load_state_dict(ckpt["ema"], strict=False)
    model.vae.freeze()
    return model.eval()


def read_state_dict(path: str) -> dict:
    """A state dict from a .pt / .pth / .bin file, a .safetensors file or a folder of shards."""
    import glob
    import os

    if os.path.isdir(path):
        shards = sorted(glob.glob(os.path.join(path, "*.safetensors"))) or sorted(
            glob.glob(os.path.join(path, "*.pt")) + glob.glob(os.path.join(path, "*.bin")))
        if not shards:
            raise ValueError(f"{path} holds no *.safetensors, *.pt or *.bin state dict shards")
        return {k: v for shard in shards for k, v in read_state_dict(shard).items()}
    if path.endswith(".safetensors"):
        try:
            from safetensors.torch import load_file
        except ImportError as err:
            raise ValueError(f"reading {path} needs the safetensors package "
                             f"(pip install safetensors), or convert it to a .pt file") from err
        return load_file(path)
    sd = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path} is not a state dict of tensors")
    return sd


def load_wan_backbone(model: TactileWAM, state_dict: dict) -> tuple:
    """Load a Wan2.2-TI2V-5B `WanModel` state dict into the backbone (our names are Wan's).

    The new modules (touch, action and state tokenisers and heads) keep their initialisation.
    Returns (missing, unexpected): backbone keys the file lacks, and its keys we do not use.
    A shape mismatch raises, naming every mismatched key.
    """
    own = {k: v for k, v in model.state_dict().items() if k.split(".")[0] in WAN_BACKBONE}
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    bad = [f"{k}: file {tuple(state_dict[k].shape)} vs model {tuple(v.shape)}"
           for k, v in own.items() if k in state_dict and state_dict[k].shape != v.shape]
    if bad:
        raise ValueError("the backbone's shapes do not match the state dict: " + "; ".join(bad))
    model.load_state_dict({k: state_dict[k] for k in own if k in state_dict}, strict=False,
                          assign=next(iter(own.values())).is_meta)
    return missing, unexpected
