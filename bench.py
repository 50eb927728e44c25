"""Speeds, tables and pictures on this machine: prints medians and ratios, asserts nothing.

    python bench.py                            # = model: train step and policy calls, each
    python bench.py model --rounds 5           #   against e5ff1a1 (and d0995ee) side by side
    python bench.py table  [--seeds 50]        # expert / tactile-blind success per task
    python bench.py env-speed [--steps 300]    # control steps/s, tiny and 320x160
    python bench.py eval-speed [--ckpt C] [--trials 50]   # closed-loop trials: workers against
                                               #   87af785, then lockstep or not, compared
    python bench.py random [--episodes 1000]   # random actions: NaN, warnings, forces
    python bench.py collect --task peg [--episodes 100]   # demo collection time
    python bench.py video --task peg [--out media]        # MP4, PNG strip, contact PNG
    python bench.py certificate [--tasks peg,lift] [--episodes 200] [--seeds 50]
                                               # what camera, state and touch reveal, per task

Figures for the whole default run (wall time, peak memory) come from timing the run itself:
    /usr/bin/time -v python train.py --tiny     # 'Maximum resident set size'
"""

import argparse
import glob
import os
import statistics
import subprocess
import time

import cv2
import numpy as np
import torch

import envs
from tasks import TASKS, collect, make

PAPER_SIZE = (160, 320)  # (H, W) of the paper's video frames and tactile mosaics
RUNAWAY_N = 200.0  # a pad force above this at a control step counts as a runaway contact


BASELINE = "e5ff1a1"  # the model code before the core was rewritten (losses as now)
REFERENCE = "d0995ee"  # before the speed work of issue 9 (losses as now), for reference
CODE_FILES = ("tactile_wam.py", "attention.py", "proxy.py", "train.py")
# Evaluation before the worker processes, the shared renderers and llvmpipe's threads off.
EVAL_BASELINE = "87af785"
EVAL_FILES = CODE_FILES + ("envs.py", "tasks.py", "eval.py", "plots.py")
EVAL_ARM = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
import torch
import eval as evaluation
from train import load_checkpoint, model_from_checkpoint

ckpt_path, (trials, workers, threads) = sys.argv[2], map(int, sys.argv[3:6])
torch.set_num_threads(threads)
ckpt = load_checkpoint(ckpt_path)
model = model_from_checkpoint(ckpt, "raw")
extra = {"workers": workers} if workers > 1 else {}
t = time.perf_counter()
out = evaluation.run_trials(ckpt["tasks"][0], "model", trials, False, model,
                            size=model.cfg.image_size, parallel=trials, **extra)
print(json.dumps({"s": time.perf_counter() - t, "wins": sum(r["success"] for r in out)}))
"""


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def checkout(commit: str, root: str, files=CODE_FILES) -> str:
    """The model files of `commit` in a folder of their own (`git show`, no work tree touched)."""
    out = os.path.join(root, commit)
    os.makedirs(out, exist_ok=True)
    for name in files:
        text = subprocess.run(["git", "show", f"{commit}:{name}"], capture_output=True, text=True,
                              check=True, cwd=os.path.dirname(os.path.abspath(__file__))).stdout
        with open(os.path.join(out, name), "w") as f:
            f.write(text)
    return out


def tiny_setup(variant: str, batch_size: int):
    """Model, batch with precomputed latents and fixed noise, as train.py sees them."""
    from tactile_wam import Config, TactileWAM

    try:
        from train import example_batch
    except ImportError:  # before the batch contract moved to train.py
        from tactile_wam import example_batch
    torch.manual_seed(0)
    cfg = Config.preset("tiny", variant=variant)
    model = TactileWAM(cfg)
    model.vae.freeze()
    batch = example_batch(cfg, batch_size)
    with torch.no_grad():
        batch["video_latents"] = model.encode(batch["video"], cfg.image_size)[0]
        if cfg.parts.tactile:
            batch["tactile_latents"] = model.encode(batch["tactile"], cfg.tactile_size)[0]
        if cfg.parts.tactile and hasattr(model, "touch_targets"):  # older commits lack it
            batch.update(model.touch_targets(batch["tactile"], batch["tactile_prev"]))
    return model, batch, model.draw_noise(batch_size, torch.Generator().manual_seed(0))


def step_worker(args):
    """One arm of `model`, run in its own process on the code in args.code: prints a JSON line
    of step (or policy call) times, the first loss, FLOPs and the peak RSS."""
    import json
    import resource
    import sys

    sys.path.insert(0, args.code)
    import train

    torch.set_num_threads(args.threads)
    recipe = train.TRAIN_DEFAULTS["tiny"]  # worker "recipe": that code's default batch and lr
    batch_size = recipe["batch_size"] if args.worker == "recipe" else args.batch_size
    model, batch, noise = tiny_setup(args.variant, batch_size)
    out = {}
    if args.worker in ("step", "recipe"):
        if hasattr(train, "make_optimizer"):
            opt = train.make_optimizer(model, recipe["lr"] if args.worker == "recipe" else 1e-3)
        else:  # d0995ee and older built the optimiser inline in main()
            opt = torch.optim.AdamW(train.param_groups(model, 1e-5), lr=1e-3, betas=(0.95, 0.999),
                                    eps=1e-8)
        ema = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}
        trainable = [p for p in model.parameters() if p.requires_grad]

        def step():  # the body of train.py's loop
            loss, logs = model(batch, noise=noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, 1.0)
            opt.step()
            train.ema_update(ema, model, 0.999)
            return loss

        with torch.no_grad():
            out["loss"] = model(batch, noise=noise)[0].item()
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as flops:
            step()
        out["flops"] = flops.get_total_flops()
        fn = step
    else:
        model.eval()
        cfg, block = model.cfg, args.block
        n = 1 + (block - 1) * cfg.frames_per_block
        obs = {"video": batch["video"][:1, :n], "tactile": batch["tactile"][:1, :n],
               "tactile_prev": batch["tactile_prev"][:1], "state": batch["state"][:1, block - 1],
               "text_tokens": batch["text_tokens"][:1]}

        def fn():
            model.sample(obs, block, use_cache=args.worker == "policy-cached")
    times = []
    for i in range(args.warmup + args.repeats):
        t = time.perf_counter()
        fn()
        if i >= args.warmup:
            times.append(1000 * (time.perf_counter() - t))
    out.update(ms=times, rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    print(json.dumps(out))


def run_arm(code: str, worker: str, threads: int, variant: str, args, block: int = 1) -> dict:
    import json
    import sys

    cmd = [sys.executable, os.path.abspath(__file__), "worker", "--worker", worker, "--code", code,
           "--threads", str(threads), "--variant", variant, "--block", str(block),
           "--repeats", str(args.repeats), "--batch-size", str(args.batch_size)]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def matmul_peak(dtype, n: int = 2048, threads: int = 2) -> float:
    """FLOP/s of an n^3 matmul on `threads` threads (the machine's practical peak)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n**3 / (median_ms(lambda: a @ b, 5, warmup=2) / 1000)


def model_speed(args):
    """Tiny training step and policy calls against the baseline, arms alternated in rounds,
    each in a fresh process; prints medians over every round and the ratios."""
    import tempfile

    from tactile_wam import Config, TactileWAM
    from train import count_parameters

    t = time.perf_counter()
    with torch.device("meta"):
        full = TactileWAM(Config.preset("full"))
    print(f"full preset on meta: {count_parameters(full) / 1e9:.3f} B parameters "
          f"({count_parameters(full, backbone_only=True):,} in the Wan2.2 backbone), built in "
          f"{1000 * (time.perf_counter() - t):.0f} ms")
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start; "
          f"{args.rounds} rounds of {args.repeats} timed steps per arm, arms alternated")
    here, tmp = os.path.dirname(os.path.abspath(__file__)), tempfile.mkdtemp()
    codes = {"now": here, BASELINE: checkout(BASELINE, tmp), REFERENCE: checkout(REFERENCE, tmp)}
    arms = [("step", c, 1, "full") for c in codes] + [("step", "now", 2, "full")] + \
        [("step", c, 1, v) for v in ("naive", "rgb") for c in ("now", BASELINE)] + \
        [(w, c, 1, "full") for w in ("policy-cached", "policy-plain")
         for c in ("now", BASELINE)] + [("recipe", c, 2, "full") for c in ("now", BASELINE)]
    results = {arm: [] for arm in arms}
    for _ in range(args.rounds):
        for arm in arms:
            worker, code, threads, variant = arm
            results[arm].append(run_arm(codes[code], worker, threads, variant, args))
    ms = {arm: statistics.median(t for r in rs for t in r["ms"]) for arm, rs in results.items()}
    fp32, bf16 = matmul_peak(torch.float32), matmul_peak(torch.bfloat16)
    print(f"matmul 2048^3 on 2 threads: fp32 {fp32 / 1e9:.0f} GFLOP/s, bf16 {bf16 / 1e9:.1f} "
          f"({torch.backends.cpu.get_cpu_capability()})")
    for variant in ("full", "naive", "rgb"):
        base = ms["step", BASELINE, 1, variant]
        ref = ms.get(("step", REFERENCE, 1, variant))
        for code in codes:
            arm = ("step", code, 1, variant)
            if arm not in ms:
                continue
            first = results[arm][0]
            rate = first["flops"] / (ms[arm] / 1000)
            print(f"train step {variant:4s} batch {args.batch_size}, 1 thread, {code:7s}: "
                  f"{ms[arm]:6.1f} ms ({1000 / ms[arm]:5.1f} steps/s, x{base / ms[arm]:.2f} vs "
                  f"{BASELINE}{f', x{ref / ms[arm]:.2f} vs {REFERENCE}' if ref else ''}), "
                  f"loss {first['loss']:.7f}, {first['flops'] / 1e9:.2f} GFLOP "
                  f"-> {rate / 1e9:.0f} GFLOP/s = {100 * rate / fp32:.0f} % of fp32 peak"
                  # a share of the bf16 peak only where bf16 is not emulated
                  f"{f', {100 * rate / bf16:.0f} % of bf16' if bf16 > fp32 else ''}; "
                  f"peak RSS {first['rss_mb']:.0f} MB")
    two = ms["step", "now", 2, "full"]
    one = ms["step", "now", 1, "full"]
    print(f"train step full, now, 2 threads: {two:.1f} ms (x{one / two:.2f}"
          f" vs 1 thread)")
    for worker in ("policy-cached", "policy-plain"):
        now, base = ms[worker, "now", 1, "full"], ms[worker, BASELINE, 1, "full"]
        print(f"policy call {worker[7:]:6s} (block 1, {Config.preset('tiny').sample_steps} Euler "
              f"steps, batch 1, 1 thread): now {now:.1f} ms, {BASELINE} {base:.1f} ms "
              f"(x{base / now:.2f})")
    time_to_quality(ms["recipe", "now", 2, "full"], ms["recipe", BASELINE, 2, "full"])
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


# e5ff1a1 reached this quality with --steps 12000 (its default: 6000): peg `full` validation
# successes of 50 at training seeds 42 / 43 / 44 (NOTES.md, the 12000-step sweep).
QUALITY_STEPS, QUALITY = 12000, (30, 29, 38)
BASELINE_DEFAULT = dict(steps=6000, batch_size=8)
QUALITY_RECORDS = "results/choices/peg-full-s{seed}-default-*.json"  # one per commit
# The 12000-step recipe again under today's seated success test (QUALITY used the old one).
TARGET_RECORDS = "results/choices/peg-full-s{seed}-12000steps-*.json"


def time_to_quality(now_ms: float, base_ms: float):
    """Each code's default training step (its batch, 2 threads) times the steps it trains, and
    the validation successes of the default recipe's records at seeds 42-44 against QUALITY."""
    import glob
    import json

    from train import TRAIN_DEFAULTS

    now = TRAIN_DEFAULTS["tiny"]
    minutes = {"now": now["steps"] * now_ms / 60_000,
               BASELINE: BASELINE_DEFAULT["steps"] * base_ms / 60_000,
               "quality": QUALITY_STEPS * base_ms / 60_000}
    print(f"default recipe, 2 threads: now {now['steps']} steps of batch {now['batch_size']} x "
          f"{now_ms:.1f} ms = {minutes['now']:.1f} min; {BASELINE} {BASELINE_DEFAULT['steps']} "
          f"steps of batch 8 x {base_ms:.1f} ms = {minutes[BASELINE]:.1f} min "
          f"(x{minutes[BASELINE] / minutes['now']:.2f})")

    def records(pattern):
        for seed in (42, 43, 44):
            for path in sorted(glob.glob(pattern.format(seed=seed))):
                with open(path) as f:
                    yield seed, json.load(f)

    got, best = [], {}
    for seed, r in records(QUALITY_RECORDS):
        got.append(f"s{seed} {r['validation_successes']} ({r['commit']})")
        best[seed] = max(best.get(seed, 0), r["validation_successes"])
    reached = all(best.get(seed, -1) >= q for seed, q in zip((42, 43, 44), QUALITY))
    now_text = (f"{minutes['now']:.1f} min (x{minutes['quality'] / minutes['now']:.2f})"
                if reached else "not reached at its default")
    print(f"time to quality (peg full validation {' / '.join(map(str, QUALITY))} of 50 at seeds "
          f"42-44): {BASELINE} {QUALITY_STEPS} steps = {minutes['quality']:.1f} min; now "
          f"{now_text}; records {', '.join(got) or 'none'} ({QUALITY_RECORDS.format(seed='*')})")
    again = [f"s{seed} {r['validation_successes']} ({r['commit']})"
             for seed, r in records(TARGET_RECORDS)]
    print(f"the {QUALITY_STEPS}-step recipe under today's success test: "
          f"{', '.join(again) or 'none'} ({TARGET_RECORDS.format(seed='*')})")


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
    for name in TASKS:
        env = make(name)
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
        for name in TASKS:
            env = make(name, rgb_size=size, tactile_size=size)
            rng = np.random.default_rng(0)
            env.reset(seed=0)
            t0 = time.perf_counter()
            for i in range(steps):
                _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 7))
                if term or trunc:
                    env.reset(seed=i)
            rate = steps / (time.perf_counter() - t0)
            print(f"{name:8s} rgb+tactile {size[0]}x{size[1]}: {rate:6.0f} steps/s")


def eval_arm(code: str, ckpt_path: str, trials: int, workers: int, threads: int,
             env=None) -> dict:
    """One timed run_trials of the code in `code`, in a fresh process: {s, wins}."""
    import json
    import sys

    done = subprocess.run([sys.executable, "-c", EVAL_ARM, code, ckpt_path, str(trials),
                           str(workers), str(threads)], capture_output=True, text=True,
                          check=True, env=env)
    return json.loads(done.stdout.strip().splitlines()[-1])


def eval_speed(ckpt_path, trials, threads, rounds):
    """Seconds for `trials` closed-loop trials: this code's default (worker processes, one per
    core) against EVAL_BASELINE's best (one process of 2 threads, all trials in lockstep), in
    fresh processes, alternated for `rounds`; then, in this process, one at a time and in
    lockstep (10, then all) on `threads` threads, with the outcomes of every arrangement
    compared: each trial must get what it gets alone."""
    import tempfile

    import eval as evaluation
    from train import load_checkpoint, model_from_checkpoint

    ckpt_path = ckpt_path or evaluation.newest_checkpoint("peg")
    if ckpt_path is None:
        raise SystemExit("eval-speed needs a checkpoint: pass --ckpt, or run train.py --tiny")
    ckpt_path = os.path.abspath(ckpt_path)
    cores = len(os.sched_getaffinity(0))
    here = os.path.dirname(os.path.abspath(__file__))
    # The baseline as it ran: Mesa's default threads (envs.py now sets LP_NUM_THREADS=0).
    old_env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"}
    times = {"now": [], EVAL_BASELINE: []}
    with tempfile.TemporaryDirectory() as root:
        base = checkout(EVAL_BASELINE, root, EVAL_FILES)
        for r in range(rounds):
            now = eval_arm(here, ckpt_path, trials, cores, 1)
            old = eval_arm(base, ckpt_path, trials, 1, 2, env=old_env)
            times["now"].append(now["s"])
            times[EVAL_BASELINE].append(old["s"])
            print(f"round {r + 1}: now {now['s']:.1f} s ({now['wins']}/{trials}), "
                  f"{EVAL_BASELINE} {old['s']:.1f} s ({old['wins']}/{trials})", flush=True)
    now, old = (statistics.median(times[k]) for k in ("now", EVAL_BASELINE))
    print(f"{trials} trials, median of {rounds}: now {now:.1f} s ({cores} workers of 1 thread, "
          f"lockstep {trials}), {EVAL_BASELINE} {old:.1f} s (1 process of 2 threads, lockstep "
          f"{trials}): x{old / now:.2f}")
    ckpt = load_checkpoint(ckpt_path)
    model, task = model_from_checkpoint(ckpt, "raw"), ckpt["tasks"][0]
    print(f"in this process: {ckpt_path} ({task}), load average {os.getloadavg()[0]:.1f}")
    runs = {}
    # Workers first: they fork from a process that has not rendered yet (see eval.in_processes).
    arms = [(cores, trials)] * (cores > 1) + [(1, 1), (1, 10), (1, trials)]
    for workers, parallel in arms:
        torch.set_num_threads(1 if workers > 1 else threads)
        t = time.perf_counter()
        runs[workers, parallel] = evaluation.run_trials(
            task, "model", trials, False, model, size=model.cfg.image_size, parallel=parallel,
            workers=workers)
        wins = sum(r["success"] for r in runs[workers, parallel])
        how = (f"{workers} workers of 1 thread" if workers > 1 else
               f"1 process of {threads} thread{'s' * (threads > 1)}")
        print(f"{trials} trials, parallel {parallel:3d}, {how}: "
              f"{time.perf_counter() - t:6.1f} s, {wins}/{trials} successes")
    t = time.perf_counter()
    for env in [make(task, rgb_size=model.cfg.image_size) for _ in range(10)]:
        env.close()
    print(f"10 more envs made in {time.perf_counter() - t:.2f} s")
    first = runs[arms[0]]
    same = sum(all(run[i] == first[i] for run in runs.values()) for i in range(trials))
    print(f"trials identical in every field in all {len(runs)} arrangements: {same}/{trials}")


def random_episodes(episodes, tasks=None) -> dict:
    """Random actions on every task: counts the episodes with a NaN, a MuJoCo warning, a pad
    force above RUNAWAY_N or an observation outside the observation space (all of them "bad");
    prints one line per task and returns {task: counts, steps and peak pad force in N}."""
    report = {}
    for name in tasks or TASKS:
        env = make(name)
        rng = np.random.default_rng(0)
        counts = dict.fromkeys(("nan", "warning", "runaway", "outside", "bad"), 0)
        peak, steps = 0.0, 0
        for seed in range(episodes):
            env.reset(seed=seed)
            flags, done = set(), False
            while not done:
                obs, _, term, trunc, info = env.step(rng.uniform(-1, 1, 7))
                steps, force = steps + 1, float(info["normal_force"].max())
                peak = max(peak, force)
                if not (np.isfinite(env.data.qpos).all() and np.isfinite(obs["state"]).all()):
                    flags.add("nan")
                if force > RUNAWAY_N:
                    flags.add("runaway")
                if obs not in env.observation_space:
                    flags.add("outside")
                done = term or trunc or "nan" in flags
            if sum(w.number for w in env.data.warning):  # mj_resetData clears the counters
                flags.add("warning")
            for flag in flags:
                counts[flag] += 1
            counts["bad"] += bool(flags)
        env.close()
        print(f"{name:8s} {episodes} random episodes, {steps} steps: {counts['bad']} bad "
              f"({counts['nan']} NaN, {counts['warning']} MuJoCo warning, {counts['runaway']} "
              f"force > {RUNAWAY_N:.0f} N, {counts['outside']} outside the observation space); "
              f"peak pad force {peak:.1f} N", flush=True)
        report[name] = {**counts, "episodes": episodes, "steps": steps, "peak_n": peak}
    return report


def collect_time(task, episodes, out):
    # collect skips episodes already on disk, so only the new ones are timed.
    before = len(glob.glob(os.path.join(out, f"{task}_*.npz")))
    t0 = time.perf_counter()
    paths = collect(task, episodes, 0, out)
    ok = sum(bool(np.load(p)["success"]) for p in paths)
    print(f"collected {len(paths) - before} {task} demos in {time.perf_counter() - t0:.1f} s "
          f"({before} were already in {out}); {ok} of {len(paths)} successful")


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
    from train import load_checkpoint, model_from_checkpoint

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
    tactile-blind expert rollouts; expert and blind success on the table's seeds. `latents`,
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


# ----------------------------------------------------------------------------- pictures


def pictures(task, out, seed=0, columns=6):
    """An expert episode at the paper's resolution: an MP4 of the views and pads (2x) above its
    contact timeline with a moving cursor, the timeline as a PNG, and a PNG strip of frames."""
    import eval as evaluate
    import plots

    os.makedirs(out, exist_ok=True)
    env = make(task, rgb_size=PAPER_SIZE, tactile_size=PAPER_SIZE)
    success, steps, frames = rollout(env, seed)
    records = [evaluate.contact_record(t, info, frames[max(t - 1, 0)][0], obs)
               for t, (obs, info) in enumerate(frames)]
    path_plot = os.path.join(out, f"{task}_expert_contact.png")
    width = 2 * PAPER_SIZE[1]
    fig = plots.contact_timeline(records, path_plot, f"{task}: expert, seed {seed}",
                                 size_px=(width, 560), dpi=80)
    panel = plots.to_rgb(fig)
    cursor_x = fig.axes[-1].transData.transform([(t, 0) for t in range(len(frames))])[:, 0]
    path_mp4 = os.path.join(out, f"{task}_expert.mp4")
    video = None
    for t, (obs, _) in enumerate(frames):
        plot = panel.copy()
        cv2.line(plot, (int(round(cursor_x[t])), 0), (int(round(cursor_x[t])), len(plot) - 1),
                 (0, 0, 0), 1)
        views = np.concatenate([obs["rgb"], obs["tactile"]]).repeat(2, axis=0).repeat(2, axis=1)
        frame = np.concatenate([views, plot])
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
    title = np.full((24, strip.shape[1], 3), 255, np.uint8)
    cv2.putText(title, f"{task}: '{env.instruction}'  success={success}  steps={steps}  "
                "(rows: [front | wrist] camera, [left | right] tactile pad)", (6, 17),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    path_png = os.path.join(out, f"{task}_expert.png")
    cv2.imwrite(path_png, cv2.cvtColor(np.concatenate([title, strip]), cv2.COLOR_RGB2BGR))
    print(f"wrote {path_mp4} ({len(frames)} frames), {path_png} and {path_plot}; "
          f"success={success}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", default="model",
                   choices=("model", "table", "env-speed", "eval-speed", "random", "collect",
                            "video", "certificate", "worker"))
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--worker", default="step",
                   choices=("step", "recipe", "policy-cached", "policy-plain"),
                   help=argparse.SUPPRESS)
    p.add_argument("--code", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1,
                   help="eval-speed: torch threads of the single-process arrangements")
    p.add_argument("--variant", default="full", help=argparse.SUPPRESS)
    p.add_argument("--block", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--warmup", type=int, default=3, help=argparse.SUPPRESS)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--task", default="peg", choices=sorted(TASKS))
    p.add_argument("--tasks", default=None,
                   help="certificate, random: comma-separated (default: all)")
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--out", default="media")
    p.add_argument("--ckpt", help="eval-speed: the checkpoint (default: the newest on peg)")
    p.add_argument("--trials", type=int, default=50)
    p.add_argument("--latents", metavar="CKPT",
                   help="certificate: also probe the VAE latents of this checkpoint; {task} "
                        "in the path becomes each task (runs/rep-{task}-full-s42/ckpt.pt)")
    a = p.parse_args(argv)
    if a.command == "model":
        model_speed(a)
    elif a.command == "worker":
        step_worker(a)
    elif a.command == "table":
        success_table(a.seeds)
    elif a.command == "env-speed":
        speed(a.steps)
    elif a.command == "eval-speed":
        eval_speed(a.ckpt, a.trials, a.threads, a.rounds)
    elif a.command == "random":
        random_episodes(a.episodes or 1000, a.tasks.split(",") if a.tasks else None)
    elif a.command == "certificate":
        tasks = a.tasks.split(",") if a.tasks else list(TASKS)
        certificate(tasks, a.episodes or CERT_EPISODES, a.seeds, a.latents)
    elif a.command == "collect":
        collect_time(a.task, a.episodes or 100, os.path.join(a.out, f"demos_{a.task}"))
    else:
        pictures(a.task, a.out)


if __name__ == "__main__":
    main()
