"""Train Tactile-WAM end to end: demos -> frozen VAE -> normalisation -> WAM (paper App. B).

    python train.py --tiny                          # peg, variant full, about 15 min on 2 cores
    python train.py --tiny --tasks peg,lift --variant rgb
    torchrun --nproc_per_node=2 train.py --tiny     # DDP (gloo on CPU, NCCL on CUDA)
    torchrun --nproc_per_node=8 train.py --full --fsdp

Writes runs/<name>/: ckpt.pt (model, EMA, optimiser, scheduler, step, config, normalisation),
config.json, log.jsonl and loss.png. Demos and the pretrained VAE are cached under data/.
"""

import argparse
import glob
import hashlib
import json
import math
import os
import pickle
import time
from dataclasses import asdict, fields

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm import tqdm

import cli
import proxy
from data import DATA_DIR, Windows, demos, fit_normalization, proxy_spread
from tactile_wam import VARIANTS, WAN_BACKBONE, Config, TactileWAM, to_unit, vae_input

SEED = 42
RUN_DIR = "runs"  # train.py writes runs/<name>/ckpt.pt; eval.py finds checkpoints here
# What a preset trains by default; every value can be overridden on the command line.
TRAIN_DEFAULTS = {
    "tiny": dict(episodes=200, steps=6000, batch_size=8, lr=1e-3, vae_steps=3000, vae_phi=1.0,
                 ema=0.999),
    # App. B: 8 GPUs x micro-batch 1 = a global batch of 8.
    "full": dict(episodes=800, steps=60000, batch_size=8, lr=1e-5, vae_steps=0, vae_phi=0.0,
                 ema=0.9999),
}


def log0(*args):
    if not dist.is_initialized() or dist.get_rank() == 0:
        print(*args, flush=True)


DRAW_STREAMS = ("index", "level", "video", "tactile", "action")


def draw_streams(seed: int) -> dict:
    """One generator per random draw of training: batch indices, noise levels, each noise.

    Separate streams make variants with and without touch, trained with one seed, see the same
    samples in the same order with the same levels and video and action noise (paired
    ablations); a single generator would shift every draw after the first tactile noise.
    """
    streams = {name: torch.Generator().manual_seed(seed * len(DRAW_STREAMS) + i)
               for i, name in enumerate(DRAW_STREAMS)}
    # touch dropout's draws, seeded apart so the five streams above keep their seeds.
    return {**streams, "touch": torch.Generator().manual_seed((1 << 40) + seed)}


# ----------------------------------------------------------------------------- checkpoints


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
    variant = ckpt["config"].get("variant", "full")
    gone = sorted(set(ckpt["config"]) - {f.name for f in fields(Config)})
    if gone or variant not in VARIANTS:
        raise ValueError(f"checkpoint {path} was saved with options or a variant that have left "
                         f"the code ({gone or variant}); load it at the commit that made it "
                         f"(its record's `commit`, d446dc6 or earlier)")
    if cfg is not None:
        want = asdict(cfg)
        diff = {k: (v, want.get(k)) for k, v in ckpt["config"].items()
                if want.get(k) != v and k != "grad_checkpoint"}
        if diff:
            lines = ", ".join(f"{k}: checkpoint {a!r} vs requested {b!r}" for k, (a, b) in
                              diff.items())
            raise ValueError(f"checkpoint {path} does not match the config ({lines})")
    return ckpt


# Raw weights won over their EMA on the validation seeds (README); eval.py's --weights default.
DEFAULT_WEIGHTS = "raw"


def model_from_checkpoint(ckpt: dict, weights: str = DEFAULT_WEIGHTS) -> TactileWAM:
    """Rebuild the model of a checkpoint; weights 'ema' or 'raw'."""
    model = TactileWAM(Config(**ckpt["config"]))  # Config turns the saved sizes into tuples
    model.load_state_dict(ckpt["model"])
    if weights == "ema":
        model.load_state_dict(ckpt["ema"], strict=False)
    model.vae.freeze()
    return model.eval()


def read_state_dict(path: str) -> dict:
    """A state dict from a .pt / .pth / .bin file, a .safetensors file or a folder of shards."""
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
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise  # more than tensors (read_init reads it as a run's checkpoint)
    except Exception as err:
        raise ValueError(f"{path} is truncated or corrupt ({type(err).__name__}: {err})") from err
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path} is not a state dict of tensors")
    return sd


def count_parameters(model: torch.nn.Module, backbone_only: bool = False) -> int:
    """Parameters of the model (backbone_only: the Wan2.2 part, 4,999,787,712 in `full`)."""
    return sum(p.numel() for k, p in model.named_parameters()
               if not backbone_only or k.split(".")[0] in WAN_BACKBONE)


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


# ----------------------------------------------------------------------------- VAE


def clip_phi(x: torch.Tensor) -> torch.Tensor:
    """VAE-space mosaic clips (B, 3, T, H, W) in [-1, 1] -> Phi of each transition (B, T-1, 6)."""
    unit = (x.transpose(1, 2) + 1) / 2
    return proxy.phi(unit[:, :-1], unit[:, 1:])


def random_clip(video: np.ndarray, rng, frames: int, size: tuple) -> torch.Tensor:
    """`frames` consecutive frames of a (T, H, W, 3) uint8 stream from a random start (the last
    one repeated past its end) -> (frames, 3, *size) in [0, 1]."""
    t = rng.integers(max(1, len(video) - frames + 1))
    idx = np.minimum(t + np.arange(frames), len(video) - 1)
    return to_unit(torch.from_numpy(np.moveaxis(video[idx], -1, -3)), size)


def tactile_phi_spread(episodes: list, cfg: Config, rng, clips: int = 256) -> torch.Tensor:
    """Each of Phi's six numbers' spread over frame transitions of random demo clips."""
    out = [clip_phi(vae_input(random_clip(episodes[rng.integers(len(episodes))]["tactile"], rng,
                                          cfg.frames, cfg.tactile_size)[None]))
           for _ in range(clips)]
    return proxy_spread(torch.cat(out, 1))


def pretrain_vae(model: TactileWAM, episodes: list, steps: int, path: str, seed: int,
                 phi_weight: float = 0.0):
    """Train the VAE stand-in on RGB clips and tactile mosaics alike, cache it, then freeze.
    phi_weight > 0 adds SmoothL1 between Phi of the reconstructed and the true mosaics (each
    over its spread on the demos): pixel losses alone blur the markers Phi reads."""
    vae, cfg = model.vae, model.cfg
    if os.path.exists(path):
        vae.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        log0(f"loaded the pretrained VAE from {path}")
        return vae.freeze()
    rng = np.random.default_rng(seed)
    spread = tactile_phi_spread(episodes, cfg, rng).to(model.device) if phi_weight else None
    opt = torch.optim.Adam(vae.parameters(), lr=2e-3)
    clip, bar = cfg.frames, tqdm(range(steps), desc="pretrain VAE",
                                 disable=dist.is_initialized() and dist.get_rank() > 0)
    for step in bar:
        frames, touch = [], []
        for _ in range(8):
            ep = episodes[rng.integers(len(episodes))]
            key = ("rgb", "tactile")[rng.integers(2)]
            touch.append(key == "tactile")
            size = cfg.image_size if key == "rgb" else cfg.tactile_size
            frames.append(random_clip(ep[key], rng, clip, size))
        x = vae_input(torch.stack(frames).to(model.device))
        rec = vae.decode(vae.encode(x))
        loss = F.mse_loss(rec, x) + F.l1_loss(rec, x)  # reconstruction, on [-1, 1] frames
        if phi_weight and any(touch):
            rec_phi, x_phi = (clip_phi(v[torch.tensor(touch)]) / spread for v in (rec, x))
            loss = loss + phi_weight * F.smooth_l1_loss(rec_phi, x_phi)
        for group in opt.param_groups:
            group["lr"] = 2e-3 * 0.5 * (1 + math.cos(math.pi * step / steps))
        opt.zero_grad()
        loss.backward()
        opt.step()
        bar.set_postfix(rec=f"{loss.item():.4f}")
    if not dist.is_initialized() or dist.get_rank() == 0:
        save_atomic(vae.state_dict(), path)
    return vae.freeze()

# ----------------------------------------------------------------------------- optimisation


def draw_step(streams: dict, model: TactileWAM, n_windows: int, batch_size: int,
              progress: float = 1.0) -> tuple:
    """One step's window indices and draws from separate streams (see draw_streams), a fraction
    `progress` of the way through training."""
    indices = torch.randint(n_windows, (batch_size,), generator=streams["index"]).tolist()
    return indices, model.draws(batch_size, streams, progress=progress)


def param_groups(model: torch.nn.Module, weight_decay: float) -> list:
    """Weight decay on weight matrices only; none on biases, norms, modulation, embeddings."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        is_matrix = p.ndim >= 2 and "modulation" not in name
        (decay if is_matrix else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0}]


def lr_lambda(total: int, warmup_frac: float = 0.05):
    """5 % linear warm-up, then cosine decay to zero (App. B)."""
    warm = max(1, int(warmup_frac * total))

    def f(step):
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
    return f


def make_optimizer(model: torch.nn.Module, lr: float, fused: bool = True) -> torch.optim.AdamW:
    """AdamW with App. B's betas. fused: one kernel over all parameters, where the default loop
    runs about ten small kernels per tensor (14 % of a tiny CPU step); FSDP's sharded
    parameters on the CPU need fused=False."""
    return torch.optim.AdamW(param_groups(model, 1e-5), lr=lr, betas=(0.95, 0.999), eps=1e-8,
                             fused=fused)


def compute_dtype(choice: str, device: torch.device) -> torch.dtype:
    """--dtype auto: bf16 on CUDA, fp32 on a CPU. The tiny step ran 1.3x slower in bf16 even
    on a CPU with AMX tiles (the casts of small ops), and an AVX2 CPU emulates bf16 matmuls
    100x slower."""
    if choice != "auto":
        return getattr(torch, choice)
    return torch.bfloat16 if device.type == "cuda" else torch.float32


@torch.no_grad()
def ema_update(ema: dict, model: torch.nn.Module, decay: float):
    params = [p.detach().float() for p in model.parameters() if p.requires_grad]
    torch._foreach_lerp_(list(ema.values()), params, 1 - decay)  # ema: named_parameters order

# ----------------------------------------------------------------------------- checkpoints


def save_atomic(obj, path: str):
    """Write to a temporary file in the same folder, then rename: never a half-written file."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def full_training_state(model, opt, ema: dict, fsdp: bool) -> tuple:
    """Unsharded model, optimiser and EMA state; under FSDP a collective on every rank."""
    if not fsdp:
        return model.state_dict(), opt.state_dict(), ema
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_state_dict

    options = StateDictOptions(full_state_dict=True, cpu_offload=True)
    model_sd, opt_sd = get_state_dict(model, opt, options=options)
    return model_sd, opt_sd, {k: v.full_tensor() for k, v in ema.items()}


def load_training_state(model, opt, ema: dict, ckpt: dict, fsdp: bool):
    """The inverse of full_training_state: every rank loads the full state and keeps its shard."""
    if not fsdp:
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        for k in ema:
            ema[k].copy_(ckpt["ema"][k])
        return
    from torch.distributed.checkpoint.state_dict import StateDictOptions, set_state_dict
    from torch.distributed.tensor import distribute_tensor

    set_state_dict(model, opt, model_state_dict=ckpt["model"], optim_state_dict=ckpt["optimizer"],
                   options=StateDictOptions(full_state_dict=True))
    for k, v in ema.items():
        v.copy_(distribute_tensor(ckpt["ema"][k], v.device_mesh, v.placements))


def read_init(path: str, vae_path: str) -> tuple:
    """--init-from's state dict, and whether it is a Wan2.2 file rather than a run's checkpoint.
    A run's raw weights start this run only if it shares this run's frozen VAE (the one at
    `vae_path`): its backbone learned that VAE's latents."""
    try:
        return read_state_dict(path), True
    except pickle.UnpicklingError:  # more than tensors: a run's checkpoint, or no state dict
        state_dict = load_checkpoint(path)["model"]
    own = read_state_dict(vae_path) if os.path.exists(vae_path) else {}
    theirs = {k.removeprefix("vae."): v for k, v in state_dict.items() if k.startswith("vae.")}
    if theirs.keys() != own.keys() or not all(torch.equal(v, own[k]) for k, v in theirs.items()):
        made = "" if own else ", not pretrained yet"
        raise ValueError(f"--init-from {path}: its VAE is not this run's ({vae_path}{made}); "
                         f"train with its --tasks, --episodes, --seed and VAE settings")
    return state_dict, False

# ----------------------------------------------------------------------------- command line


# Config fields that have a command-line flag or a fixed source of their own.
SET_ELSEWHERE = {"variant": "--variant", "grad_checkpoint": "the device (on on CUDA)"}


def config_overrides(pairs: list) -> dict:
    """['latent_channels=16', 'image_size=(64,128)'] -> Config overrides, each of its field's
    type: that of the field's default (an int where a float is expected is taken)."""
    import ast
    from dataclasses import fields

    defaults = {f.name: f.default for f in fields(Config)}
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or key not in defaults:
            raise ValueError(f"expected FIELD=VALUE with FIELD one of {sorted(defaults)}, "
                             f"got {pair!r}")
        if key in SET_ELSEWHERE:
            raise ValueError(f"{pair}: {key} is set by {SET_ELSEWHERE[key]}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        out[key] = _typed_like(value, defaults[key], pair)
    return out


def _typed_like(value, default, where: str):
    """value as the type of `default`, or a ValueError naming `where` and the expected type."""
    kind = type(default)
    if kind is float and type(value) is int:
        return float(value)
    if kind is tuple and isinstance(value, (tuple, list)) and len(value) == len(default) and all(
            type(v) is type(d) for v, d in zip(value, default)):
        return tuple(value)
    if kind is not tuple and type(value) is kind:  # type(), not isinstance: True is no int
        return value
    shape = f" of {len(default)} {type(default[0]).__name__}s" if kind is tuple else ""
    raise ValueError(f"{where}: expected {kind.__name__}{shape} (the default is {default!r}), "
                     f"got {value!r}")


def config_field(pair: str) -> str:
    """--set's argparse type: FIELD=VALUE of a Config field and its type, kept as typed."""
    try:
        config_overrides([pair])
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return pair


def parser() -> argparse.ArgumentParser:
    """train.py's flags, each value checked as it is parsed (cli.py)."""
    from tasks import TASKS

    tasks = cli.comma_list(cli.one_of(TASKS, "task"), "task")
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    size = p.add_mutually_exclusive_group()
    size.add_argument("--tiny", action="store_const", const="tiny", dest="preset")
    size.add_argument("--full", action="store_const", const="full", dest="preset")
    # --tasks stays text: run names, checkpoints' args and config.json hold it so.
    p.add_argument("--tasks", default="peg", type=lambda text: ",".join(tasks(text)),
                   help="comma-separated, e.g. peg,lift")
    p.add_argument("--variant", default="full", type=cli.one_of(VARIANTS, "variant"))
    p.add_argument("--steps", type=cli.positive_int)
    p.add_argument("--episodes", type=cli.positive_int, help="demos per task")
    p.add_argument("--batch-size", type=cli.positive_int, help="global batch")
    p.add_argument("--lr", type=cli.positive_float)
    p.add_argument("--vae-steps", type=cli.nonnegative_int,
                   help="VAE stand-in pretraining steps")
    p.add_argument("--vae-phi", type=cli.number(float, 0),
                   help="weight of Phi's SmoothL1 in the VAE's loss")
    p.add_argument("--vae", metavar="PATH", type=cli.existing_path, help="a VAE stand-in state "
                   "dict to freeze, instead of pretraining one")
    p.add_argument("--init-from", metavar="PATH", type=cli.existing_path, help="a Wan2.2-TI2V-5B "
                   "WanModel state dict (.pt, .safetensors or a folder of shards), or a run's "
                   "ckpt.pt, whose backbone starts this run (a visually pretrained start, as in "
                   "the paper)")
    p.add_argument("--seed", type=cli.nonnegative_int, default=SEED)
    p.add_argument("--name", help="run name (default: <tasks>-<variant>-<preset>)")
    p.add_argument("--resume", action="store_true", help="continue runs/<name>/ckpt.pt")
    p.add_argument("--stop-after", type=cli.positive_int,
                   help="stop (as if killed) after this many steps")
    p.add_argument("--ckpt-every", type=cli.positive_int, default=500)
    p.add_argument("--log-every", type=cli.positive_int, default=10)
    p.add_argument("--dtype", default="auto", choices=["auto", "float32", "bfloat16"],
                   help="autocast dtype; auto: bf16 on CUDA, fp32 on a CPU (faster there)")
    p.add_argument("--threads", type=cli.positive_int, help="CPU threads per process (default: "
                   "torch's, all cores); 1 for runs side by side (bench.py model compares 1 and "
                   "2)")
    p.add_argument("--fsdp", action="store_true", help="FSDP2 fully_shard instead of DDP")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   type=config_field, help="override a Config field, e.g. --set latent_channels=16")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                   choices=["cpu", "cuda"])
    return p


def setup(argv=None) -> tuple:
    """Everything a run starts from, checked before any demo, VAE or model work: (args, cfg,
    the checkpoint to resume or None, read_init's answer for --init-from or None). A bad value,
    a Config that refuses the --set values or a checkpoint that cannot be used is answered as
    argparse answers a bad flag: usage, one line, exit status 2."""
    p = parser()
    args = p.parse_args(argv)
    args.preset = args.preset or "tiny"
    for key, value in TRAIN_DEFAULTS[args.preset].items():
        if getattr(args, key, None) is None:
            setattr(args, key, value)
    args.name = args.name or f"{args.tasks.replace(',', '+')}-{args.variant}-{args.preset}"
    if args.vae is None and args.vae_steps == 0:
        p.error(f"the {args.preset} preset would freeze a random VAE: pass --vae PATH (a "
                f"pretrained stand-in) or --vae-steps N with N > 0 to pretrain one")
    world = int(os.environ.get("WORLD_SIZE", 1))
    if args.batch_size % world:
        p.error(f"argument --batch-size: {args.batch_size} does not divide by the {world} "
                f"processes")
    on_cuda = args.device == "cuda"
    if on_cuda and not torch.cuda.is_available():
        p.error("argument --device: 'cuda', but torch finds no CUDA device")
    try:
        cfg = Config.preset(args.preset, variant=args.variant, grad_checkpoint=on_cuda,
                            **config_overrides(args.set))
    except ValueError as err:  # the preset and the variant are valid: the --set values are not
        cli.refuse(p, ValueError(f"argument --set: {' '.join(args.set)}: {err}"))
    ckpt_path = os.path.join(RUN_DIR, args.name, "ckpt.pt")
    try:
        resumed = (load_checkpoint(ckpt_path, cfg) if args.resume and os.path.exists(ckpt_path)
                   else None)
        init = read_init(args.init_from, vae_path(args, cfg)) if args.init_from else None
    except ValueError as err:  # truncated, of another config, or of another VAE
        cli.refuse(p, err)
    return args, cfg, resumed, init

# ----------------------------------------------------------------------------- the pipeline


def setup_distributed(device: str):
    if "RANK" not in os.environ:
        return 0, 1, torch.device(device)
    backend = "nccl" if device == "cuda" else "gloo"
    dist.init_process_group(backend)
    rank, world = dist.get_rank(), dist.get_world_size()
    if device == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        return rank, world, torch.device("cuda", torch.cuda.current_device())
    return rank, world, torch.device("cpu")


def rank0_first(make):
    """make() on rank 0, then on the other ranks, which read what rank 0 cached."""
    rank = dist.get_rank() if dist.is_initialized() else 0
    out = make() if rank == 0 else None
    if dist.is_initialized():
        dist.barrier()
    return out if rank == 0 else make()


def all_demos(args, cfg: Config) -> list:
    """1. Every task's demonstrations, collected once and cached."""
    tasks = args.tasks.split(",")
    episodes = rank0_first(lambda: [ep for t in tasks
                                    for ep in demos(t, args.episodes, args.seed, cfg.image_size)])
    log0(f"{len(episodes)} demos of {tasks}, {sum(len(e['action']) for e in episodes)} steps, "
         f"expert success {np.mean([bool(e['success']) for e in episodes]):.0%}")
    return episodes


def vae_path(args, cfg: Config) -> str:
    """--vae, or the cache of the VAE stand-in pretrained on this data set by this recipe."""
    import envs

    if args.vae:
        return args.vae
    key = [args.tasks.split(","), envs.VERSION, args.episodes, args.seed, args.vae_steps,
           cfg.latent_channels, cfg.spatial_factor, cfg.vae_width, list(cfg.image_size),
           args.vae_phi]
    tag = hashlib.sha1(json.dumps(key).encode()).hexdigest()[:10]
    return os.path.join(DATA_DIR, f"vae-{args.preset}-{tag}.pt")


def model_with_frozen_vae(args, cfg: Config, device, episodes: list, init) -> TactileWAM:
    """2. The model, its VAE stand-in pretrained once (or --vae) and frozen, and its backbone
    from --init-from (read_init's answer)."""
    model = TactileWAM(cfg).to(device)
    path = vae_path(args, cfg)
    rank0_first(lambda: pretrain_vae(model, episodes, args.vae_steps, path, args.seed,
                                     args.vae_phi))
    if init:
        state_dict, from_wan = init
        if from_wan:
            log0(f"warning: --init-from {args.init_from}: this run's latents come from the "
                 f"stand-in VAE, not from Wan2.2's, so the Wan backbone reads latents of another "
                 f"VAE than the one it was trained on; only a real Wan2.2 VAE would make its "
                 f"weights meaningful")
        missing, unexpected = load_wan_backbone(model, state_dict)
        log0(f"loaded the backbone from {args.init_from}: {len(missing)} missing keys "
             f"{missing[:5]}, {len(unexpected)} unexpected keys {unexpected[:5]}")
    return model


def training_windows(model: TactileWAM, episodes: list) -> tuple:
    """3. Normalisation (App. B), then the training windows with their latents: (stats, data)."""
    cfg, stats = model.cfg, fit_normalization(episodes)
    for key, value in stats.items():  # the data's percentiles, kept in the checkpoint
        getattr(model, key).copy_(torch.as_tensor(value, dtype=torch.float32))
    data = Windows(episodes, cfg, stats, cfg.text_len)
    data.encode_all(model)
    if cfg.parts.proxy_loss:  # the paper is silent on Phi's scale
        valid = data.frame_valid()[:, 1:]  # transitions into frames past the end are Phi = 0
        f_star = data.precomputed["tactile_proxy"].flatten(1, 2)[valid]
        model.proxy_scale.copy_(proxy_spread(f_star))
        log0(f"proxy scale (std of F* per dim): {model.proxy_scale.tolist()}")
    return stats, data


def distributed_optimizer(model: TactileWAM, args, world: int, device) -> tuple:
    """4. The distributed wrapper, then optimiser, schedule and EMA over the (sharded) weights:
    (the model to call, opt, sched, ema, whether FSDP shards it)."""
    train_model, fsdp = model, world > 1 and args.fsdp
    if fsdp:
        from torch.distributed.fsdp import fully_shard

        for block in model.blocks:  # ZeRO-2-like: keep parameters gathered after forward
            fully_shard(block, reshard_after_forward=False)
        # The frozen VAE stays whole on every rank: it has no optimiser state to shard, and
        # FSDP cannot shard its channels-last (non-contiguous) weights.
        fully_shard(model, reshard_after_forward=False, ignored_params=set(model.vae.parameters()))
    elif world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    torch.manual_seed(args.seed)
    opt = make_optimizer(model, args.lr, fused=not fsdp)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda(args.steps))
    ema = {n: p.detach().float().clone() for n, p in model.named_parameters() if p.requires_grad}
    return train_model, opt, sched, ema, fsdp


def autocast_dtype(args, resumed, device) -> torch.dtype:
    """--dtype, or the dtype a resumed run trained with."""
    kept = resumed and resumed["args"].get("dtype_used")
    dtype = (getattr(torch, kept.removeprefix("torch.")) if kept else
             compute_dtype(args.dtype, device))
    log0(f"autocast dtype: {dtype} (--dtype {args.dtype})")
    return dtype


def trim_log(path: str, step: int):
    """A killed run logged past its checkpoint: keep log.jsonl's rows up to `step`."""
    with open(path) as f:
        kept = [line for line in f if line.strip() and json.loads(line)["step"] <= step]
    with open(path, "w") as f:
        f.writelines(kept)


def main(argv=None):
    args, cfg, resumed, init = setup(argv)  # every check, before any work
    rank, world, device = setup_distributed(args.device)
    torch.manual_seed(args.seed)
    if device.type == "cpu" and args.threads:
        torch.set_num_threads(args.threads)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    episodes = all_demos(args, cfg)
    model = model_with_frozen_vae(args, cfg, device, episodes, init)
    stats, data = training_windows(model, episodes)
    train_model, opt, sched, ema, fsdp = distributed_optimizer(model, args, world, device)
    trainable = [p for p in model.parameters() if p.requires_grad]
    streams = draw_streams(args.seed)  # batches and draws, saved for --resume
    step, history = 0, []
    # runs/<name>/ appears with the first log row: a run without ckpt.pt is not one to load.
    run_dir = os.path.join(RUN_DIR, args.name)
    ckpt_path, log_path = os.path.join(run_dir, "ckpt.pt"), os.path.join(run_dir, "log.jsonl")
    if resumed:
        load_training_state(model, opt, ema, resumed, fsdp)
        for key in ("model", "ema", "optimizer"):  # not held through the run (GBs at full)
            del resumed[key]
        sched.load_state_dict(resumed["scheduler"])
        for name, state in resumed["generators"].items():
            streams[name].set_state(state)
        step, history = resumed["step"], resumed["history"]
        log0(f"resumed {ckpt_path} at step {step}")
    if rank == 0 and os.path.exists(log_path):
        trim_log(log_path, step)

    def save(final=False):
        model_sd, opt_sd, ema_sd = full_training_state(model, opt, ema, fsdp)  # collective
        if rank:
            return
        ckpt = {"model": model_sd, "ema": ema_sd, "optimizer": opt_sd,
                "scheduler": sched.state_dict(), "step": step, "config": asdict(cfg),
                "normalization": stats, "history": history,
                "generators": {k: g.get_state() for k, g in streams.items()},
                "tasks": args.tasks.split(","), "train_seeds": [int(e["seed"]) for e in episodes],
                "args": vars(args), "final": final}
        save_atomic(ckpt, ckpt_path)
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            json.dump({"config": asdict(cfg), "args": vars(args)}, f, indent=2)
        if history:
            import plots

            plots.loss_curves(history, os.path.join(run_dir, "loss.png"))

    # 5. The training loop: one flat loop, a fixed log line.
    dtype = autocast_dtype(args, resumed, device)
    args.dtype_used = str(dtype)  # saved with the checkpoint's args
    autocast = torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32)
    model.train()
    local = args.batch_size // world
    bar = tqdm(total=args.steps, initial=step, desc=f"train {args.name}", disable=rank > 0)
    t_last, logged = time.time(), step
    stop_at = min(args.steps, step + args.stop_after) if args.stop_after else args.steps
    while step < stop_at:
        indices, draws = draw_step(streams, model, len(data), args.batch_size, step / args.steps)
        mine = slice(rank * local, (rank + 1) * local)  # every rank draws all, keeps its slice
        batch = data.batch(indices[mine])
        with autocast:
            loss, logs = train_model(batch, draws={k: v[mine] for k, v in draws.items()})
        opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(trainable, 1.0)
        opt.step()
        sched.step()
        ema_update(ema, model, args.ema)
        step += 1
        bar.update(1)
        if step % args.log_every == 0 or step == stop_at:
            dt, t_last = (time.time() - t_last) / (step - logged), time.time()
            logged = step
            row = {"step": step, **{k: round(v, 6) for k, v in logs.items() if "/" not in k},
                   "grad_norm": round(float(grad_norm), 4), "lr": sched.get_last_lr()[0],
                   "ms_per_step": round(1000 * dt, 1)}
            history.append(row)
            if rank == 0:
                os.makedirs(run_dir, exist_ok=True)
                with open(log_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
            bar.set_postfix_str(f"loss {logs['loss']:.4f} | video {logs['video']:.4f} | touch "
                                f"{logs.get('tactile', 0):.4f} | action {logs['action']:.4f} | "
                                f"{1000 * dt:.0f} ms/it")
        if step % args.ckpt_every == 0:
            save()
    bar.close()
    save(final=step >= args.steps)
    log0(f"wrote {ckpt_path} at step {step}")
    if world > 1:
        dist.destroy_process_group()
    return history


if __name__ == "__main__":
    main()
