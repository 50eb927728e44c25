"""Speeds, tables and pictures on this machine: prints medians and ratios, asserts nothing.

    python bench.py                            # = model: train step (fp32, bf16), policy calls
    python bench.py model --repeats 50
    python bench.py table  [--seeds 50]        # expert / tactile-blind success per task
    python bench.py env-speed [--steps 300]    # control steps/s, tiny and 320x160
    python bench.py random [--episodes 200]    # random actions: no NaN, warnings, runaways
    python bench.py collect --task peg [--episodes 100]   # demo collection time
    python bench.py video --task peg [--out media]        # MP4 + PNG strip of an expert run
    python bench.py certificate [--tasks peg,lift] [--episodes 200] [--seeds 50]
                                               # what camera, state and touch reveal, per task

Figures for the whole default run (wall time, peak memory) come from timing the run itself:
    /usr/bin/time -v python train.py --tiny     # 'Maximum resident set size'
"""

import argparse
import os
import statistics
import time

import cv2
import numpy as np
import torch

import envs
from tactile_wam import Config, TactileWAM, count_parameters, example_batch

PAPER_SIZE = (160, 320)  # (H, W) of the paper's video frames and tactile mosaics
RUNAWAY_N = 200.0  # a pad force above this at a control step counts as a runaway contact


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def model_speed(args):
    """Tiny training step (fp32, bf16) and policy calls with and without the cache."""
    torch.manual_seed(0)

    t = time.perf_counter()
    with torch.device("meta"):
        full = TactileWAM(Config.preset("full"))
    print(f"full preset on meta: {count_parameters(full) / 1e9:.3f} B parameters "
          f"({count_parameters(full, backbone_only=True):,} in the Wan2.2 backbone), built in "
          f"{1000 * (time.perf_counter() - t):.0f} ms")

    cfg = Config.preset("tiny")
    model = TactileWAM(cfg)
    model.vae.freeze()
    batch = example_batch(cfg, args.batch_size)
    with torch.no_grad():  # as train.py does: latents precomputed by the frozen VAE
        batch["video_latents"] = model.encode(batch["video"], cfg.image_size)[0]
        batch["tactile_latents"] = model.encode(batch["tactile"], cfg.tactile_size)[0]
    opt = torch.optim.AdamW([q for q in model.parameters() if q.requires_grad], lr=1e-4)

    def step(bf16=False):
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    print(f"tiny: {count_parameters(model) / 1e6:.2f} M parameters, {len(model.layout)} tokens, "
          f"{torch.get_num_threads()} threads")
    fp32 = median_ms(step, args.repeats)
    bf16 = median_ms(lambda: step(True), args.repeats)
    print(f"train step, batch {args.batch_size}: fp32 {fp32:.1f} ms ({1000 / fp32:.1f} steps/s), "
          f"bf16 autocast {bf16:.1f} ms (x{fp32 / bf16:.2f})")

    model.eval()
    torch.set_num_threads(1)  # as eval.py: a batch of one is overhead-bound
    for block in range(1, cfg.blocks + 1):
        n = 1 + (block - 1) * cfg.frames_per_block
        obs = {"video": batch["video"][:1, :n], "tactile": batch["tactile"][:1, :n],
               "tactile_prev": batch["tactile_prev"][:1], "state": batch["state"][:1, block - 1],
               "text_tokens": batch["text_tokens"][:1]}
        cached = median_ms(lambda: model.sample(obs, block), args.repeats)
        plain = median_ms(lambda: model.sample(obs, block, use_cache=False), args.repeats)
        print(f"policy call, block {block}, {cfg.sample_steps} Euler steps, 1 thread: "
              f"{cached:.1f} ms with the clean-past cache, {plain:.1f} ms without "
              f"(x{plain / cached:.2f})")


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


def success_table(seeds):
    print(f"{'task':8s} {'expert':>12s} {'blind':>12s} {'steps':>6s}")
    for name in envs.TASKS:
        env = envs.make(name)
        row = []
        for blind in (False, True):
            ok = 0
            lengths = []
            for seed in range(seeds):
                success, steps, _ = rollout(env, seed, blind)
                ok += success
                lengths.append(steps)
            row.append(f"{ok}/{seeds} ({100 * ok / seeds:.0f}%)")
            if not blind:
                mean_steps = np.mean(lengths)
        print(f"{name:8s} {row[0]:>12s} {row[1]:>12s} {mean_steps:6.1f}")


def speed(steps):
    """Control steps/s with physics, both pads and both camera views, one process."""
    for size in ((32, 64), PAPER_SIZE):
        for name in envs.TASKS:
            env = envs.make(name, rgb_size=size, tactile_size=size)
            rng = np.random.default_rng(0)
            env.reset(seed=0)
            t0 = time.perf_counter()
            for i in range(steps):
                _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7))
                if term or trunc:
                    env.reset(seed=i)
            rate = steps / (time.perf_counter() - t0)
            print(f"{name:8s} rgb+tactile {size[0]}x{size[1]}: {rate:6.0f} steps/s")


def random_episodes(episodes):
    for name in envs.TASKS:
        env = envs.make(name)
        rng = np.random.default_rng(0)
        bad, peak, steps = 0, 0.0, 0
        for seed in range(episodes):
            env.reset(seed=seed)
            for _ in range(env.max_steps):
                obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 7))
                steps += 1
                peak = max(peak, float(info["normal_force"].max()))
                finite = np.isfinite(env.data.qpos).all() and np.isfinite(obs["state"]).all()
                if not finite or info["normal_force"].max() > RUNAWAY_N:
                    bad += 1
                    break
                if term or trunc:
                    break
            warnings = sum(w.number for w in env.data.warning)
            bad += warnings > 0
        print(f"{name:8s} {episodes} random episodes, {steps} steps: {bad} bad "
              f"(NaN, MuJoCo warning or force > {RUNAWAY_N:.0f} N); peak pad force {peak:.1f} N")


def collect_time(task, episodes, out):
    t0 = time.perf_counter()
    paths = envs.collect(task, episodes, 0, out)
    ok = sum(bool(np.load(p)["success"]) for p in paths)
    print(f"collected {len(paths)} {task} demos in {time.perf_counter() - t0:.1f} s, "
          f"{ok} successful, in {out}")


# ----------------------------------------------------------------------------- certificate
CERT_EPISODES = 200  # probe episodes per task (the issue asks for at least 200)
CERT_SEED = 10_000  # probe episodes use reset seeds CERT_SEED + i, apart from the table's 0..49
CERT_FOLDS = 5
RIDGE_ALPHAS = np.logspace(-3, 3, 13)  # ridge strengths, relative to the kernel's mean diagonal
MODALITIES = ("camera", "state", "touch")
PROBES = ("ridge", "rbf")


def _modality(obs, env):
    """The flat feature vector of each observation stream."""
    return {"camera": obs["rgb"].reshape(-1), "state": obs["state"][env.state_mask],
            "touch": obs["tactile"].reshape(-1)}


def blind_rollouts(task, episodes, seed=CERT_SEED, max_steps=None):
    """Tactile-blind expert episodes, whose actions do not depend on the hidden answer.

    Returns ({modality: (T, N, D) float32}, hidden (N, V), hidden names, categorical flags).
    Every episode runs all max_steps, past success: an episode cut short at its success would
    show the outcome (which depends on the hidden answer) by when it stops."""
    env = envs.make(task, max_steps=max_steps)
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
    for m in MODALITIES:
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


def success_rate(task, seeds, blind):
    env = envs.make(task)
    ok = sum(rollout(env, seed, blind)[0] for seed in range(seeds))
    env.close()
    return ok


def certificate(tasks, episodes, seeds):
    """Per task and hidden variable: best-step probe R^2 from camera, state and touch along
    tactile-blind expert rollouts; expert and blind success on the table's seeds."""
    print(f"R^2 of 5-fold cross-validated probes, best time step, {episodes} tactile-blind "
          f"episodes per task (seeds {CERT_SEED}..); ridge = linear on standardised raw "
          f"pixels/state, rbf = RBF kernel ridge; success on seeds 0..{seeds - 1}")
    cols = " ".join(f"{m + ' ' + p:>12s}" for m in MODALITIES for p in PROBES)
    print(f"{'task':7s} {'touch?':6s} {'variable':9s} {cols} {'expert':>7s} {'blind':>7s}")
    for task in tasks:
        t0 = time.perf_counter()
        feats, hidden, names, categorical = blind_rollouts(task, episodes)
        table = probe_table(feats, hidden, categorical)
        expert, blind = success_rate(task, seeds, False), success_rate(task, seeds, True)
        touch = "yes" if envs.TASKS[task].needs_touch else "no"
        for v, name in enumerate(names):
            cells = " ".join(f"{table[m, p][v]:12.2f}" for m in MODALITIES for p in PROBES)
            print(f"{task:7s} {touch:6s} {name:9s} {cells} {expert:4d}/{seeds} {blind:4d}/{seeds}")
            if categorical[v]:
                cells = " ".join(f"{table[m, p, 'acc'][v]:12.2f}" for m in MODALITIES
                                 for p in PROBES)
                chance = np.max(np.unique(hidden[:, v], return_counts=True)[1]) / episodes
                print(f"{'':7s} {'':6s} {'accuracy':9s} {cells}  (chance {chance:.2f})")
        print(f"        ({time.perf_counter() - t0:.0f} s)", flush=True)


# ----------------------------------------------------------------------------- pictures


def plot_contact(infos, width, height, cursor=None):
    """Normal force and slip of both pads over time, drawn with cv2 (no matplotlib)."""
    img = np.full((height, width, 3), 255, np.uint8)
    force = np.array([i["normal_force"] for i in infos])  # (T, 2)
    slip = np.array([i["slip"] for i in infos])  # (T, 2)
    pad = 40
    x = pad + np.arange(len(infos)) * (width - 2 * pad) / max(1, len(infos) - 1)
    half = (height - 30) // 2
    panels = (("normal force [N]", force, 20), ("slip [m/s]", slip, 20 + half))
    for label, series, top in panels:
        peak = max(series.max(), 1e-6)
        cv2.rectangle(img, (pad, top), (width - pad, top + half - 15), (200, 200, 200), 1)
        cv2.putText(img, f"{label}  max {peak:.3g}", (pad + 4, top + 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        for k, colour in ((0, (200, 60, 30)), (1, (30, 90, 200))):  # left red, right blue
            y = top + half - 15 - series[:, k] / peak * (half - 30)
            pts = np.stack([x, y], 1).round().astype(np.int32)
            cv2.polylines(img, [pts], False, colour, 1, cv2.LINE_AA)
    cv2.putText(img, "left pad", (width - pad - 140, height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (200, 60, 30), 1, cv2.LINE_AA)
    cv2.putText(img, "right pad", (width - pad - 70, height - 8), cv2.FONT_HERSHEY_SIMPLEX,
                0.4, (30, 90, 200), 1, cv2.LINE_AA)
    if cursor is not None:
        cx = int(round(x[cursor]))
        cv2.line(img, (cx, 15), (cx, height - 20), (0, 0, 0), 1)
    return img


def pictures(task, out, seed=0, columns=6):
    """MP4 of an expert episode at the paper's resolution, and a PNG strip of some frames."""
    os.makedirs(out, exist_ok=True)
    env = envs.make(task, rgb_size=PAPER_SIZE, tactile_size=PAPER_SIZE)
    success, steps, frames = rollout(env, seed)
    infos = [info for _, info in frames]
    width = PAPER_SIZE[1]
    path_mp4 = os.path.join(out, f"{task}_expert.mp4")
    video = None
    for t, (obs, _) in enumerate(frames):
        frame = np.concatenate([obs["rgb"], obs["tactile"], plot_contact(infos, width, 160, t)])
        if video is None:
            video = cv2.VideoWriter(path_mp4, cv2.VideoWriter_fourcc(*"mp4v"), envs.CONTROL_HZ,
                                    (frame.shape[1], frame.shape[0]))
        video.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    video.release()
    picks = np.linspace(0, len(frames) - 1, columns).round().astype(int)
    cols = []
    for t in picks:
        obs = frames[t][0]
        col = np.concatenate([obs["rgb"], obs["tactile"]])
        cv2.putText(col, f"t={t}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
        cols.append(col)
    strip = np.concatenate(cols, axis=1)
    plot = plot_contact(infos, strip.shape[1], 200)
    title = np.full((24, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(title, f"{task}: '{env.instruction}'  success={success}  steps={steps}  "
                "(rows: [front | wrist] camera, [left | right] tactile pad)", (6, 17),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    path_png = os.path.join(out, f"{task}_expert.png")
    cv2.imwrite(path_png, cv2.cvtColor(np.concatenate([title, strip, plot]), cv2.COLOR_RGB2BGR))
    print(f"wrote {path_mp4} ({len(frames)} frames) and {path_png}; success={success}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", default="model",
                   choices=("model", "table", "env-speed", "random", "collect", "video",
                            "certificate"))
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--task", default="peg", choices=sorted(envs.TASKS))
    p.add_argument("--tasks", default=None, help="certificate: comma-separated (default: all)")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--out", default="media")
    a = p.parse_args(argv)
    if a.command == "model":
        model_speed(a)
    elif a.command == "table":
        success_table(a.seeds)
    elif a.command == "env-speed":
        speed(a.steps)
    elif a.command == "random":
        random_episodes(a.episodes or 200)
    elif a.command == "certificate":
        tasks = a.tasks.split(",") if a.tasks else list(envs.TASKS)
        certificate(tasks, a.episodes or CERT_EPISODES, a.seeds)
    elif a.command == "collect":
        collect_time(a.task, a.episodes or 100, os.path.join(a.out, f"demos_{a.task}"))
    else:
        pictures(a.task, a.out)


if __name__ == "__main__":
    main()
