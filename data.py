"""The data: expert demonstrations, the training windows cut from them, and the batch contract.

A batch (batch_spec) holds, per sample, a window of 1 + C n frames (n = 4 L a block, one frame
every Config.stride control steps), the C states at the blocks' anchors, the C chunks of
actions, their mask and the instruction's tokens; check_batch names the first bad key.
"""

import glob
import os

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm import tqdm

from tactile_wam import Config, TactileWAM, normalize

DATA_DIR = "data"  # demos (and train.py's pretrained VAE stand-ins) are cached here

# ----------------------------------------------------------------------------- batch contract


def tokenize(texts: list, length: int) -> torch.Tensor:
    """Instructions -> (B, length) int64 UTF-8 bytes, 0-padded; the text stand-in's tokens."""
    out = torch.zeros(len(texts), length, dtype=torch.int64)
    for i, text in enumerate(texts):
        codes = list(text.encode("utf-8"))[:length]
        out[i, : len(codes)] = torch.tensor(codes, dtype=torch.int64)
    return out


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

# ----------------------------------------------------------------------------- demos and windows


def demos(task: str, episodes: int, seed: int, size: tuple) -> list:
    """Expert demonstrations for `task`, collected once and cached under data/ (a collection
    that was killed resumes where it stopped)."""
    import envs
    from tasks import collect

    out = os.path.join(DATA_DIR, f"{task}-v{envs.VERSION}-{episodes}ep-seed{seed}-"
                                 f"{size[0]}x{size[1]}")
    paths = sorted(glob.glob(os.path.join(out, "*.npz")))
    if len(paths) != episodes:
        workers = min(4, os.cpu_count() or 1)  # the files do not depend on it (tested)
        paths = collect(task, episodes, seed, out, workers=workers, rgb_size=size,
                        tactile_size=size)
    return [load_demo(p, task, size) for p in paths]


def load_demo(path: str, task: str, size: tuple) -> dict:
    """One demo .npz as a dict, checked to be whole and of `task` at `size` (H, W)."""
    from tasks import TASKS

    redo = (f"delete it (or its folder {os.path.dirname(path)}/) and run again to re-collect "
            f"only what is missing")
    try:
        with np.load(path) as z:
            ep = {k: z[k] for k in z.files}  # reads every array, so a truncated one fails here
    except Exception as err:
        raise ValueError(f"demo {path} is truncated or corrupt ({type(err).__name__}: {err}); "
                         f"{redo}") from err
    missing = {"rgb", "tactile", "state", "action", "instruction"} - set(ep)
    if missing:
        raise ValueError(f"demo {path} lacks the keys {sorted(missing)}; {redo}")
    want = TASKS[task].instruction
    if str(ep["instruction"]) != want:
        raise ValueError(f"demo {path} is not of task {task!r}: its instruction is "
                         f"{str(ep['instruction'])!r}, {task!r}'s is {want!r}; {redo}")
    for key in ("rgb", "tactile"):
        if tuple(ep[key].shape[1:3]) != tuple(size):
            raise ValueError(f"demo {path} has {key} frames of {ep[key].shape[1:3]} (H, W), the "
                             f"run asks for {tuple(size)}; {redo}")
    return ep


class Windows:
    """Training windows of cfg.frames frames cut from episodes, one per start step.

    One frame per `stride` control steps, stride = actions_per_block / frames_per_block, so a
    block of 4 L frames holds one chunk of actions. A window starts at every control step, so
    any context the closed-loop policy builds (a window ending at the current frame) is one
    seen in training. Past the episode end the last frame is repeated and marked invalid in
    `frame_valid`, and the actions are masked out.
    """

    def __init__(self, episodes: list, cfg: Config, stats: dict, text_len: int):
        self.cfg, self.episodes = cfg, episodes
        self.index = [(e, t) for e, ep in enumerate(episodes) for t in range(len(ep["action"]))]
        self.stats = {k: torch.as_tensor(v) for k, v in stats.items()}
        self.texts = tokenize([str(ep["instruction"]) for ep in episodes], text_len)
        self.precomputed = None

    def __len__(self):
        return len(self.index)

    def _steps(self, t: int) -> np.ndarray:
        """The control steps of a window's frames, one every `stride` from t."""
        return t + self.cfg.stride * np.arange(self.cfg.frames)

    def frame_valid(self) -> torch.Tensor:
        """(windows, frames) bool: the frame lies inside its episode (batch()'s frame_valid)."""
        return torch.from_numpy(np.stack([self._steps(t) < len(self.episodes[e]["rgb"])
                                          for e, t in self.index]))

    def _one(self, e: int, t: int) -> dict:
        cfg, ep = self.cfg, self.episodes[e]
        n_obs, n_act = len(ep["rgb"]), len(ep["action"])
        steps = self._steps(t)
        frames = np.minimum(steps, n_obs - 1)
        prev = max(t - cfg.stride * cfg.frames_per_block, 0)
        acts = t + np.arange(cfg.actions)
        valid = acts < n_act
        action = np.where(valid[:, None], ep["action"][np.minimum(acts, n_act - 1)], 0)
        mask = valid[:, None] & ep["action_mask"][None]
        anchors = np.minimum(t + cfg.stride * cfg.frames_per_block * np.arange(cfg.blocks),
                             n_obs - 1)

        def img(x):
            return torch.from_numpy(np.ascontiguousarray(np.moveaxis(x, -1, -3)))

        return {
            "video": img(ep["rgb"][frames]), "tactile": img(ep["tactile"][frames]),
            "tactile_prev": img(ep["tactile"][prev]),
            "state": torch.from_numpy(ep["state"][anchors]).float(),
            "action": torch.from_numpy(action).float(), "action_mask": torch.from_numpy(mask),
            "frame_valid": torch.from_numpy(steps < n_obs), "text_tokens": self.texts[e],
        }

    def batch(self, indices) -> dict:
        items = [self._one(*self.index[i]) for i in indices]
        out = {k: torch.stack([it[k] for it in items]) for k in items[0]}
        s = self.stats
        out["state"] = normalize(out["state"], s["state_q01"], s["state_q99"])
        out["action"] = normalize(out["action"], s["action_q01"], s["action_q99"]) \
            * out["action_mask"]
        if self.precomputed is not None:
            idx = torch.as_tensor(indices)
            out.update({k: v[idx] for k, v in self.precomputed.items()})
        check_batch(self.cfg, out)
        return out

    @torch.no_grad()
    def encode_all(self, model: TactileWAM, chunk: int = 64):
        """What every step would recompute from a window's frames alone, computed once: the
        frozen VAE's latents and the observed touch's proxy and bias (touch_targets)."""
        cfg, parts = model.cfg, {}
        for lo in tqdm(range(0, len(self), chunk), desc="encode windows", leave=False,
                       disable=dist.is_initialized() and dist.get_rank() > 0):
            b = self.batch(range(lo, min(lo + chunk, len(self))))
            got = {"video_latents": model.encode(b["video"], cfg.image_size)[0]}
            if cfg.parts.tactile:
                got["tactile_latents"] = model.encode(b["tactile"], cfg.tactile_size)[0]
                got.update(model.touch_targets(b["tactile"], b["tactile_prev"]))
            for k, v in got.items():
                parts.setdefault(k, []).append(v.cpu())
        self.precomputed = {k: torch.cat(v) for k, v in parts.items()}


def fit_normalization(episodes: list) -> dict:
    """App. B: 1st / 99th percentiles of each valid action and state dim (padding: 0, 0)."""
    stats = {}
    for key in ("action", "state"):
        x = np.concatenate([ep[key] for ep in episodes]).astype(np.float64)
        valid = np.any([ep[f"{key}_mask"] for ep in episodes], axis=0)
        q01, q99 = np.percentile(x, 1, axis=0), np.percentile(x, 99, axis=0)
        stats[f"{key}_q01"] = np.where(valid, q01, 0).astype(np.float32)
        stats[f"{key}_q99"] = np.where(valid, q99, 0).astype(np.float32)
    return stats


def proxy_spread(f_star: torch.Tensor) -> torch.Tensor:
    """Each of Phi's six numbers' standard deviation over transitions (..., 6) of the windows:
    L_proxy on F / spread makes 0.05 L_proxy a term of the loss, where raw Phi (about 3e-4 on
    64 x 32 mosaics) left it at 1e-7 of it."""
    return f_star.flatten(0, -2).double().std(0).clamp(min=1e-8).float()
