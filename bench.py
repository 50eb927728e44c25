"""Speeds and what the observations reveal: prints medians and shares, asserts nothing.

    python bench.py [model] [--batch-size 8]   # tiny preset, CPU: train step, policy, attention
    python bench.py gpu                        # the same, full preset, bf16, one CUDA GPU,
                                               #   with the memory of 30 blocks, 8-way sharded
    python bench.py env-speed [--steps 300]    # control steps/s, tiny and 320x160
    python bench.py certificate [--tasks peg,lift] [--episodes 200] [--seeds 50]
                                               # what camera, state and touch reveal, per task
The whole default run's wall time and peak memory: /usr/bin/time -v python train.py --tiny
"""

import argparse
import contextlib
import gc
import os
import statistics
import time
import warnings

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import cli
import envs
from attention import attend, logit_mask
from data import example_batch
from tactile_wam import Config, TactileWAM
from tasks import TASKS, make
from train import count_parameters, load_checkpoint, model_from_checkpoint

GPU_DEPTHS = (1, 2, 4, 8, 12, 16, 20, 24, 28, 30)  # tried in turn until one runs out of memory
SHARDS = 8  # GPUs of train.py --fsdp (App. B: 8 GPUs x micro-batch 1)
GB = 2**30


def median_ms(fn, repeats: int, device=torch.device("cpu")) -> float:
    sync = torch.cuda.synchronize if device.type == "cuda" else lambda: None
    fn()  # untimed: the first call allocates and warms up
    times = []
    for _ in range(repeats):
        sync()  # CUDA kernels run asynchronously
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


# ----------------------------------------------------------------------------- model


def fresh_model(cfg, device):
    """A TactileWAM on `device` with a frozen VAE and no all-zero tensors: adaLN-zero and the
    zeroed output layers would make any path of a new model return its input noise."""
    torch.manual_seed(0)
    with device:  # the weights are made there; .to() moves the CPU-built index tables
        model = TactileWAM(cfg).to(device)
    model.vae.freeze()
    with torch.no_grad():
        for p in model.parameters():
            if not p.any():
                p.normal_(std=0.02)
    return model


def state_bytes(params) -> tuple:
    """(bytes of the parameters, and with their gradients and AdamW's two moments)."""
    sizes = [(p.numel() * p.element_size(), p.requires_grad) for p in params]
    return sum(s for s, _ in sizes), sum(s * (4 if grad else 1) for s, grad in sizes)


def memory_plan(peak1: int, peak2: int, block: tuple, other: tuple, depth: int,
                shards: int = SHARDS) -> dict:
    """A step's peak memory at `depth` blocks from its peaks at depths 1 and 2 (bytes), and over
    `shards` GPUs as train.py --fsdp shards it: the state_bytes of the blocks and the other
    modules but the VAE divided, the activations not."""
    per_block = peak2 - peak1
    fixed = peak1 - per_block
    unsharded = fixed + depth * per_block
    state = other[1] + depth * block[1]
    # reshard_after_forward=False keeps each module's gathered parameters from its forward to
    # its backward: at the turn all of them are whole at once
    return dict(per_block=per_block, fixed=fixed, unsharded=unsharded, state=state,
                sharded=unsharded - state + state / shards, gathered=other[0] + depth * block[0])


def step_stats(cfg, device, amp, batch_size: int, repeats: int) -> dict:
    """train.py's step under autocast `amp`: forward and backward of model.loss on example_batch
    (which encodes its frames; train.py encodes them beforehand), then AdamW. Its median ms,
    FLOPs (recomputed checkpoints included), state_bytes of block 0 and of the modules but the
    VAE, and on CUDA the peak memory allocated."""
    cuda = device.type == "cuda"
    if cuda:  # the last depth's model is gone; only this one's peak counts
        gc.collect()
        torch.cuda.reset_peak_memory_stats(device)
    model = fresh_model(cfg, device)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5,
                            betas=(0.95, 0.999), fused=True)
    batch = example_batch(cfg, batch_size)
    draws = model.draws(batch_size, torch.Generator().manual_seed(0))

    def step():  # train.py's order: the last step's gradients live through this forward
        with amp:
            loss, _ = model.loss(batch, draws=draws)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    with FlopCounterMode(display=False) as flops:
        step()
    other = (p for n, p in model.named_parameters() if not n.startswith(("vae.", "blocks.")))
    return dict(ms=median_ms(step, repeats, device), flops=flops.get_total_flops(),
                block=state_bytes(model.blocks[0].parameters()), other=state_bytes(other),
                peak=torch.cuda.max_memory_allocated() if cuda else None)


def policy_stats(cfg, device, amp, repeats: int) -> dict:
    """model.sample of the last block (the longest clean past to prefill) at batch 1, with and
    without the cache: median ms each and the largest difference of their actions."""
    model = fresh_model(cfg, device).eval()
    batch, block = example_batch(cfg, 1), cfg.blocks
    seen = 1 + (block - 1) * cfg.frames_per_block  # frames observed before the block
    obs = {"video": batch["video"][:, :seen], "tactile": batch["tactile"][:, :seen],
           "tactile_prev": batch["tactile_prev"], "state": batch["state"][:, block - 1],
           "text_tokens": batch["text_tokens"]}
    noise = model.noise(1, generator=torch.Generator().manual_seed(0))
    from test_all import uncached_sample  # the reference the cache is tested against

    def call(cached: bool):
        with amp:
            return (model.sample(obs, block, noise=noise) if cached
                    else uncached_sample(model, obs, block, noise=noise))["action"]

    return dict(block=block, cached_ms=median_ms(lambda: call(True), repeats, device),
                plain_ms=median_ms(lambda: call(False), repeats, device),
                diff=(call(True) - call(False)).abs().max().item())


def attention_stats(mask, cfg, device, dtype, repeats: int) -> dict:
    """attention.attend's FlexAttention against its SDPA on the training mask (1, 1, N, N) and
    random q, k, v of a block's shapes at batch 1: median ms each, largest output difference."""
    g = torch.Generator().manual_seed(0)
    shape = (1, cfg.heads, mask.shape[-1], cfg.dim // cfg.heads)  # (B, H, N, d)
    q, k, v = (torch.randn(shape, generator=g).to(device, dtype) for _ in range(3))
    backends, mask = ("flex", "sdpa"), mask.to(device)
    with warnings.catch_warnings():  # attend calls flex_attention uncompiled, as the model does
        warnings.filterwarnings("ignore", "flex_attention called without torch.compile")
        out = {b: attend(q, k, v, mask, b).float() for b in backends}
        ms = {b: median_ms(lambda: attend(q, k, v, mask, b), repeats, device) for b in backends}
    return dict(ms=ms, diff=(out["flex"] - out["sdpa"]).abs().max().item())


def model_report(preset: str, device, dtype, depths=None, batch_size: int = 1,
                 repeats: int = 10) -> dict:
    """Prints and returns: the training step at each of `depths` (default: the preset's) until
    one runs out of memory, on CUDA the memory at the preset's depth from depths 1 and 2, and
    the policy call and attention at the preset's depth. Checkpointing on CUDA, as train.py."""
    cfg = Config.preset(preset, grad_checkpoint=device.type == "cuda")
    amp = (torch.autocast(device.type, dtype=dtype) if dtype != torch.float32
           else contextlib.nullcontext())  # a disabled autocast ran first calls 10-40x slower
    with torch.device("meta"):
        meta = TactileWAM(cfg)  # its index tables (layout, allowed-matrix) stay real
    n = 8192 if device.type == "cuda" else 1024
    x, y = (torch.randn(n, n, dtype=dtype, device=device) for _ in range(2))
    peak = 2 * n**3 / (median_ms(lambda: x @ y, repeats, device) / 1000)
    del x, y  # not part of any step's peak memory
    r = dict(parameters=count_parameters(meta), peak_flops=peak, steps={}, memory=None)
    print(f"{preset} preset, {r['parameters']:,} parameters, on {device} in {dtype}; a "
          f"{n}^3 matmul runs at {peak / 1e9:,.0f} GFLOP/s (the peak)", flush=True)
    for depth in depths or (cfg.depth,):
        try:
            s = step_stats(Config.preset(preset, grad_checkpoint=cfg.grad_checkpoint,
                                         depth=depth), device, amp, batch_size, repeats)
        except torch.cuda.OutOfMemoryError:
            print(f"train step, depth {depth}: out of memory")
            break
        r["steps"][depth], rate = s, s["flops"] / (s["ms"] / 1000)
        memory = "" if s["peak"] is None else f", peak memory {s['peak'] / GB:.2f} GB"
        print(f"train step, depth {depth}, batch {batch_size}: {s['ms']:.1f} ms, "
              f"{s['flops'] / 1e9:,.1f} GFLOP -> {rate / 1e9:,.0f} GFLOP/s = "
              f"{100 * rate / peak:.0f} % of the peak{memory}", flush=True)
    gc.collect()  # what an out-of-memory step left
    steps, d = r["steps"], cfg.depth
    if device.type == "cuda" and {1, 2} <= set(steps):
        m = r["memory"] = memory_plan(steps[1]["peak"], steps[2]["peak"], steps[1]["block"],
                                      steps[1]["other"], d)
        (_, other), (_, block) = steps[1]["other"], steps[1]["block"]  # (weights, state)
        print(f"memory at {d} blocks: per block = peak(2) - peak(1) = {m['per_block'] / GB:.2f} "
              f"GB, fixed = peak(1) - per block = {m['fixed'] / GB:.2f} GB; unsharded = fixed + "
              f"{d} x per block = {m['unsharded'] / GB:.1f} GB\n  --fsdp, {SHARDS} GPUs: "
              f"unsharded - S + S / {SHARDS} = {m['sharded'] / GB:.1f} GB; S = {other / GB:.2f} + "
              f"{d} x {block / GB:.2f} = {m['state'] / GB:.1f} GB of weights, gradients and AdamW "
              f"moments (all but the VAE)\n  + {m['gathered'] / GB:.1f} GB of weights gathered "
              f"from forward to backward (reshard_after_forward=False) = "
              f"{(m['sharded'] + m['gathered']) / GB:.1f} GB; not counted: train.py's fp32 EMA")
    p = r["policy"] = policy_stats(cfg, device, amp, repeats)
    print(f"policy call, block {p['block']}, batch 1, depth {d}: cached {p['cached_ms']:.1f} ms, "
          f"uncached {p['plain_ms']:.1f} ms; actions differ by at most {p['diff']:.1e}")
    mask = logit_mask(meta.layout, meta.allowed)  # M^causal + M^vc, no bias
    a = r["attention"] = attention_stats(mask, cfg, device, dtype, repeats)
    print(f"attention on the training mask, batch 1: flex (uncompiled) {a['ms']['flex']:.2f} ms, "
          f"sdpa {a['ms']['sdpa']:.2f} ms; outputs differ by at most {a['diff']:.1e}")
    return r


# ----------------------------------------------------------------------------- envs


def rollout(env, seed, blind=False):
    """One expert episode; returns (success, steps, frames) with frames = [(obs, info), ...]."""
    obs, info = env.reset(seed=seed)
    policy = envs.expert_policy(env, blind)
    frames = [(obs, info)]
    for t in range(env.max_steps):
        obs, _, terminated, truncated, info = env.step(policy(obs))
        frames.append((obs, info))
        if terminated or truncated:
            break
    return info["success"], t + 1, frames


def speed(steps):
    """Control steps/s with physics, both pads and both camera views, one process."""
    for size in ((32, 64), (160, 320)):  # (H, W): tiny's, the paper's
        for name in TASKS:
            env, rng = make(name, rgb_size=size, tactile_size=size), np.random.default_rng(0)
            env.reset(seed=0)
            t0 = time.perf_counter()
            for i in range(steps):
                _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7))
                if term or trunc:
                    env.reset(seed=i)
            rate = steps / (time.perf_counter() - t0)
            print(f"{name:8s} rgb+tactile {size[0]}x{size[1]}: {rate:6.0f} steps/s")


# ----------------------------------------------------------------------------- certificate
CERT_EPISODES = 200  # probe episodes per task (the issue asks for at least 200)
CERT_SEED = 10_000  # probe episodes reset with seeds CERT_SEED + i, apart from the success seeds
CERT_FOLDS = 5
RIDGE_ALPHAS = np.logspace(-3, 3, 13)  # ridge strengths, relative to the kernel's mean diagonal
MODALITIES = ("camera", "state", "touch")
PROBES = ("ridge", "rbf")


def _modality(obs, env):
    """The flat feature vector of each observation stream."""
    return {"camera": obs["rgb"].reshape(-1), "state": obs["state"][env.state_mask],
            "touch": obs["tactile"].reshape(-1)}


def blind_rollouts(task, episodes, seed=CERT_SEED, max_steps=None):
    """Tactile-blind expert episodes, whose actions do not depend on the hidden answer ->
    ({modality: (T, N, D) float32}, hidden (N, V), hidden names, categorical flags). Each runs
    all max_steps: one cut short at its success would show the outcome by when it stops."""
    env = make(task, max_steps=max_steps)
    feats, hidden = {m: [] for m in MODALITIES}, []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        hidden.append(env.hidden())
        policy = envs.expert_policy(env, blind=True)
        seq = [_modality(obs, env)]
        for _ in range(env.max_steps):
            obs, *_ = env.step(policy(obs))
            seq.append(_modality(obs, env))
        for m in MODALITIES:
            feats[m].append(np.stack([f[m] for f in seq]))
    env.close()
    feats = {m: np.stack(v, axis=1).astype(np.float32) for m, v in feats.items()}  # (T, N, D)
    names = list(hidden[0])
    categorical = [isinstance(hidden[0][k], (int, np.integer)) for k in names]
    return feats, np.array([[h[k] for k in names] for h in hidden], float), names, categorical


def _kernels(x):
    """Linear and RBF kernels of standardised features (statistics over all episodes: no labels
    are used). x: (N, D) -> {probe: (N, N)}."""
    std = x.std(0)
    z = (x - x.mean(0)) / np.where(std > 1e-8, std, 1.0)
    lin = z @ z.T / z.shape[1]
    sq = np.diag(lin)
    d2 = np.maximum(sq[:, None] + sq[None] - 2 * lin, 0)
    scale = np.median(d2[d2 > 0]) if (d2 > 0).any() else 1.0  # median heuristic bandwidth
    return {"ridge": lin, "rbf": np.exp(-d2 / scale)}


def kernel_ridge_predict(k, y, folds=CERT_FOLDS):
    """Out-of-fold predictions of kernel ridge regression, y (N, V) -> (N, V).

    Dual closed form, (K + alpha I)^-1 on centred targets; alpha is chosen in each training
    fold by its exact leave-one-out error (an inner cross-validation). A linear kernel of
    standardised pixels is the ridge probe on raw pixels."""
    n = len(y)
    pred = np.zeros_like(y)
    for f in range(folds):
        test = np.arange(n) % folds == f
        tr = ~test
        ktr, ytr = k[np.ix_(tr, tr)], y[tr] - y[tr].mean(0)
        evals, evecs = np.linalg.eigh(ktr)
        best = None
        for alpha in RIDGE_ALPHAS * max(np.mean(np.diag(ktr)), 1e-12):
            # hat matrix H = K (K + alpha I)^-1 in the eigenbasis; LOO residual r / (1 - H_ii)
            h = (evecs * (evals / (evals + alpha))) @ evecs.T
            loo = (ytr - h @ ytr) / (1 - np.diag(h))[:, None]
            if best is None or np.mean(loo ** 2) < best[0]:
                best = (np.mean(loo ** 2), alpha)
        coef = np.linalg.solve(ktr + best[1] * np.eye(tr.sum()), ytr)
        pred[test] = k[np.ix_(test, tr)] @ coef + y[tr].mean(0)
    return pred


def r2_score(y, pred):
    """Pooled out-of-fold R^2 per column."""
    sst = ((y - y.mean(0)) ** 2).sum(0)
    return 1 - ((y - pred) ** 2).sum(0) / np.maximum(sst, 1e-12)


def kernel_ridge_r2(k, y, folds=CERT_FOLDS):
    return r2_score(y, kernel_ridge_predict(k, y, folds))


def probe_table(feats, hidden, categorical):
    """Best-time-step scores per (modality, probe): {(modality, probe): (V,) R^2} and, for
    categories, {(modality, probe, "acc"): (V,) accuracy} (NaN for continuous variables). A
    category becomes its one-hot columns; its R^2 is their mean and its accuracy the argmax's.
    """
    targets = []
    for v, cat in enumerate(categorical):
        col = hidden[:, v]
        targets.append((col[:, None] == np.unique(col)[None]).astype(float) if cat
                       else col[:, None])
    out = {}
    for m in feats:
        r2 = np.full((len(PROBES), len(targets)), -np.inf)
        acc = np.full((len(PROBES), len(targets)), np.nan)
        for x in feats[m]:  # one time step: (N, D)
            kernels = _kernels(x)
            for p, probe in enumerate(PROBES):
                for v, y in enumerate(targets):
                    pred = kernel_ridge_predict(kernels[probe], y)
                    r2[p, v] = max(r2[p, v], r2_score(y, pred).mean())
                    if categorical[v]:
                        hit = np.mean(pred.argmax(1) == y.argmax(1))
                        acc[p, v] = np.fmax(acc[p, v], hit)
        for p, probe in enumerate(PROBES):
            out[m, probe], out[m, probe, "acc"] = r2[p], acc[p]
    return out


def latent_features(feats, ckpt_path, env):
    """The camera and touch frames of `feats` encoded by a trained run's frozen VAE, as the
    model sees them: {"camera latent", "touch latent": (T, N, D)}. Whether a stream's answer
    survives the encoder tells a model that cannot learn a task from one whose input lost it."""
    model = model_from_checkpoint(load_checkpoint(ckpt_path), "raw")
    shapes = {"camera": (env.rgb_size, model.cfg.image_size),
              "touch": (env.tactile_size, model.cfg.tactile_size)}
    out = {}
    for m, ((h, w), size) in shapes.items():
        frames = torch.from_numpy(feats[m].astype(np.uint8)).unflatten(-1, (h, w, 3))
        frames = frames.permute(0, 1, 4, 2, 3)[:, :, None]  # (T, N, 1, 3, H, W)
        out[f"{m} latent"] = np.stack([model.encode(f, size)[0].flatten(1).numpy()
                                       for f in frames]).astype(np.float32)
    return out


def success_rate(task, seeds, blind):
    env = make(task)
    ok = sum(rollout(env, seed, blind)[0] for seed in range(seeds))
    env.close()
    return ok


def certificate(tasks, episodes, seeds, latents=None):
    """Per task and hidden variable: best-step probe R^2 from camera, state and touch along
    tactile-blind expert rollouts; expert and blind success on seeds 0..seeds-1. `latents`,
    a checkpoint path with {task} in it, adds the same probes on that run's VAE latents."""
    print(f"R^2 of 5-fold cross-validated probes, best time step, {episodes} tactile-blind "
          f"episodes per task (seeds {CERT_SEED}..); ridge = linear on standardised raw "
          f"pixels/state, rbf = RBF kernel ridge; success on seeds 0..{seeds - 1}")
    streams = MODALITIES + (("camera latent", "touch latent") if latents else ())
    width = {m: max(12, len(m) + 6) for m in streams}
    cols = " ".join(f"{m + ' ' + p:>{width[m]}s}" for m in streams for p in PROBES)
    print(f"{'task':7s} {'touch?':6s} {'variable':9s} {cols} {'expert':>7s} {'blind':>7s}")
    for task in tasks:
        t0 = time.perf_counter()
        feats, hidden, names, categorical = blind_rollouts(task, episodes)
        if latents:
            env = make(task)
            feats.update(latent_features(feats, latents.format(task=task), env))
            env.close()
        table = probe_table(feats, hidden, categorical)
        expert, blind = success_rate(task, seeds, False), success_rate(task, seeds, True)
        touch = "yes" if TASKS[task].needs_touch else "no"
        for v, name in enumerate(names):
            cells = " ".join(f"{table[m, p][v]:{width[m]}.2f}" for m in streams
                             for p in PROBES)
            print(f"{task:7s} {touch:6s} {name:9s} {cells} {expert:4d}/{seeds} {blind:4d}/{seeds}")
            if categorical[v]:
                cells = " ".join(f"{table[m, p, 'acc'][v]:{width[m]}.2f}" for m in streams
                                 for p in PROBES)
                chance = np.max(np.unique(hidden[:, v], return_counts=True)[1]) / episodes
                print(f"{'':7s} {'':6s} {'accuracy':9s} {cells}  (chance {chance:.2f})")
        print(f"        ({time.perf_counter() - t0:.0f} s)", flush=True)


def parser() -> argparse.ArgumentParser:
    """Every value is checked while parsing (cli.py): a bad one stops before any work."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", default="model",
                   choices=("model", "gpu", "env-speed", "certificate"))
    p.add_argument("--repeats", type=cli.positive_int, default=10, help="model, gpu: timed calls")
    p.add_argument("--threads", type=cli.positive_int, default=torch.get_num_threads(),
                   help="torch threads (default: torch's, %(default)s)")
    p.add_argument("--batch-size", type=cli.positive_int, default=8, help="model: training batch")
    p.add_argument("--steps", type=cli.positive_int, default=300, help="env-speed")
    p.add_argument("--tasks", type=cli.comma_list(cli.one_of(TASKS, "task"), "task"),
                   default=list(TASKS), help="certificate: comma-separated (default: all)")
    p.add_argument("--episodes", type=cli.positive_int, default=CERT_EPISODES,
                   help="certificate: probe episodes per task")
    p.add_argument("--seeds", type=cli.positive_int, default=50,
                   help="certificate: expert and blind success on seeds 0..N-1")
    p.add_argument("--latents", metavar="CKPT",
                   help="certificate: also probe the VAE latents of this checkpoint; {task} "
                        "in the path becomes each task (runs/rep-{task}-full-s42/ckpt.pt)")
    return p


def main(argv=None):
    p = parser()
    a = p.parse_args(argv)
    for path in [a.latents.format(task=t) for t in a.tasks] if a.latents else []:
        if not os.path.exists(path):
            p.error(f"argument --latents: no such checkpoint: {path!r}")
    if a.command == "gpu" and not torch.cuda.is_available():
        p.error("gpu needs a CUDA device and torch sees none; bench.py model reports the CPU")
    torch.set_num_threads(a.threads)
    if a.command == "model":
        model_report("tiny", torch.device("cpu"), torch.float32, None, a.batch_size, a.repeats)
    elif a.command == "gpu":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True  # train.py
        model_report("full", torch.device("cuda"), torch.bfloat16, GPU_DEPTHS, 1, a.repeats)
    elif a.command == "env-speed":
        speed(a.steps)
    else:
        certificate(a.tasks, a.episodes, a.seeds, a.latents)


if __name__ == "__main__":
    main()
