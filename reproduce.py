"""Reproduce the paper's ablations (Tables 1-3, Sec. 5) at tiny scale: one resumable sweep.

    python reproduce.py                     # the sweep in priority order, then the report
    python reproduce.py --budget-min 100    # start no run after 100 minutes
    python reproduce.py report              # RESULTS.md and figures from what has finished
    python reproduce.py --small             # a task, two variants, a few steps (the test)

Each run trains one (task, variant, training seed) with the default tiny recipe, then
evaluates it on 100 evaluation seeds and 50 validation seeds and measures its touch reliance.
A run's record lands in results/<task>-<variant>-s<seed>.json the moment it is done (commit
them as they arrive); a rerun skips finished records and resumes half-trained checkpoints,
so the sweep spans sessions. Training seed s collects its own demos and VAE, shared by every
variant of that seed, so variants compare paired: same data, same evaluation seeds.
"""
import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS_DIR = "results"
SEEDS = (42, 43, 44)  # training seeds; 42 is train.py's default
VARIANT_ORDER = ("rgb", "naive", "videoclean", "full", "force_only", "bias_only",
                 "no_videoclean")  # the paper's ladder, then the components
EVAL_TRIALS, VAL_TRIALS = 100, 50
RELIANCE_PAIRS = 12
PAIRS = (("full", "rgb"), ("videoclean", "naive"), ("naive", "rgb"), ("full", "videoclean"),
         ("force_only", "bias_only"))  # the paired differences the report gives


TIERS = (("rgb", "full"), ("naive", "videoclean"), ("force_only", "bias_only"),
         ("no_videoclean",))  # the headline pair first, then the ladder, then the components


def plan(tasks, variants, seeds):
    """Runs in priority order: a training seed at a time, and within it a tier of variants
    over every task before the next tier, so a sweep cut short still holds paired comparisons
    of the headline pair on every task."""
    return [(t, v, s) for s in seeds for tier in TIERS for t in tasks for v in tier
            if v in variants]


def record_path(task, variant, seed, root=RESULTS_DIR):
    return os.path.join(root, f"{task}-{variant}-s{seed}.json")


def run(cmd, log):
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})


def one_run(task, variant, seed, opts):
    """Train, evaluate and probe one run (each in a one-thread subprocess); write its record."""
    out = record_path(task, variant, seed, opts.results)
    if os.path.exists(out):
        return out
    name = f"rep-{task}-{variant}-s{seed}{'-small' if opts.small else ''}"
    run_dir = os.path.join("runs", name)
    os.makedirs(run_dir, exist_ok=True)
    log = os.path.join(run_dir, "reproduce.log")
    py, t0 = sys.executable, time.time()
    train = [py, os.path.join(HERE, "train.py"), "--tiny", "--tasks", task, "--variant", variant, "--seed",
             str(seed), "--name", name, "--threads", "1", "--resume", *opts.train_args]
    run(train, log)
    minutes = (time.time() - t0) / 60
    ckpt = os.path.join(run_dir, "ckpt.pt")
    evals = {}
    for split, trials in (("eval", opts.trials), ("validation", opts.val_trials)):
        path = os.path.join(run_dir, f"{split}.json")
        run([py, os.path.join(HERE, "eval.py"), "--task", task, "--ckpt", ckpt, "--trials", str(trials),
             "--no-video", "--out", path, *(["--validation"] if split == "validation" else [])],
            log)
        with open(path) as f:
            evals[split] = [r["success"] for r in json.load(f)["results"]]
    rel_path = os.path.join(run_dir, "reliance.json")
    run([py, os.path.abspath(__file__), "reliance", "--ckpt", ckpt, "--pairs", str(opts.pairs), "--out",
         rel_path], log)
    with open(rel_path) as f:
        reliance = json.load(f)
    with open(os.path.join(run_dir, "log.jsonl")) as f:
        last = [json.loads(line) for line in f][-1]
    record = {"task": task, "variant": variant, "seed": seed, "steps": last["step"],
              "final_loss": last["loss"], "train_minutes": round(minutes, 1),
              "eval_seeds": "eval.EVAL_SEED_BASE + i", "eval": evals["eval"],
              "validation": evals["validation"], "reliance": reliance,
              "execute": "the preset's (tiny: 2)", "weights": "raw", "ckpt": ckpt}
    os.makedirs(opts.results, exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1)
    os.replace(tmp, out)
    return out


def sweep(opts):
    import envs

    tasks = opts.tasks.split(",") if opts.tasks else (
        [n for n, t in envs.TASKS.items() if t.needs_touch] +
        [n for n, t in envs.TASKS.items() if not t.needs_touch])
    runs = plan(tasks, opts.variants.split(","), opts.seeds)
    todo = [r for r in runs if not os.path.exists(record_path(*r, root=opts.results))]
    print(f"{len(runs) - len(todo)} of {len(runs)} runs already done; {opts.workers} workers",
          flush=True)
    deadline = time.time() + 60 * opts.budget_min if opts.budget_min else None

    def work(r):
        if deadline and time.time() > deadline:
            return None  # over budget: leave it for the next session
        t0 = time.time()
        path = one_run(*r, opts)
        print(f"done {r} in {(time.time() - t0) / 60:.1f} min -> {path}", flush=True)
        return path

    with ThreadPoolExecutor(opts.workers) as pool:
        for _ in pool.map(work, todo):
            pass
    report(opts.results, opts.report_to)


# ----------------------------------------------------------------------------- reliance
@torch.no_grad()
def reliance(ckpt_path, pairs, seed=0):
    """How much a model's action chunk moves when touch, the camera, or the sampling noise is
    swapped, at the same step of two held-out episodes (tactile-blind expert rollouts on
    validation seeds). Mean L2 over the chunk's used action dimensions; touch is 0 for rgb."""
    import envs
    from eval import VALIDATION_SEED_BASE, WAMPolicy
    from tactile_wam import load_checkpoint, model_from_checkpoint

    torch.set_num_threads(1)
    ckpt = load_checkpoint(ckpt_path)
    model = model_from_checkpoint(ckpt, "raw")
    task = ckpt["tasks"][0]
    env = envs.make(task, rgb_size=model.cfg.image_size, tactile_size=model.cfg.image_size)
    episodes = []
    for i in range(2 * pairs):
        obs, _ = env.reset(seed=VALIDATION_SEED_BASE + 10_000 + i)
        expert, frames = envs.expert_policy(env, blind=True), [obs]
        for _ in range(env.max_steps):
            obs, _, term, trunc, _ = env.step(expert(obs))
            frames.append(obs)
            if term or trunc:
                break
        episodes.append(frames)
    dims = np.flatnonzero(env.action_mask[:7])
    policy = WAMPolicy(model, env.instruction)

    def chunk(frames, noise_seed):
        policy.reset(noise_seed)
        policy.obs = frames
        block, ctx = policy.context()
        noise = model.draw_sample_noise(1, policy.generator)
        out = model.sample(ctx, block, noise=noise)
        return out["action"][0, :, dims].numpy()

    moves = {"touch": [], "camera": [], "noise": []}
    for p in range(pairs):
        a, b = episodes[2 * p], episodes[2 * p + 1]
        n = min(len(a), len(b))
        for t in (n // 4, n // 2, 3 * n // 4):  # before, during and after most contacts
            mine = a[: t + 1]
            base = chunk(mine, seed + p)
            swap = lambda key: [{**o, key: b[j][key]} for j, o in enumerate(mine)]
            moves["touch"].append(np.linalg.norm(chunk(swap("tactile"), seed + p) - base))
            moves["camera"].append(np.linalg.norm(chunk(swap("rgb"), seed + p) - base))
            moves["noise"].append(np.linalg.norm(chunk(mine, seed + p + 1_000) - base))
    return {k: float(np.mean(v)) for k, v in moves.items()} | {"samples": len(moves["touch"])}


# ----------------------------------------------------------------------------- report
def paired_bootstrap(a, b, reps=10_000, seed=0):
    """Success-rate difference a - b with a 95 % interval. a, b: {training seed: (trials,)
    bool on the same evaluation seeds}; resamples training seeds, then trials, pairing both."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    rng = np.random.default_rng(seed)
    x, y = (np.array([d[s] for s in seeds], dtype=float) for d in (a, b))  # (S, N)
    diff = x.mean() - y.mean()
    s_idx = rng.integers(len(seeds), size=(reps, len(seeds)))
    n_idx = rng.integers(x.shape[1], size=(reps, x.shape[1]))
    d = x - y  # paired per trial
    boot = np.array([d[s_idx[r]][:, n_idx[r]].mean() for r in range(reps)])
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"diff": float(diff), "lo": float(lo), "hi": float(hi), "seeds": len(seeds),
            "trials": int(x.shape[1])}


def load_records(root=RESULTS_DIR):
    records = []
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        if name.endswith(".json"):
            with open(os.path.join(root, name)) as f:
                records.append(json.load(f))
    return records


def report(root=RESULTS_DIR, out="RESULTS.md"):
    """RESULTS.md and PNG figures from the finished records; returns the markdown."""
    import plots
    from eval import wilson

    records = load_records(root)
    if not records:
        print(f"no finished runs under {root}/")
        return ""
    by = {}
    for r in records:
        by.setdefault((r["task"], r["variant"]), {})[r["seed"]] = np.array(r["eval"], bool)
    tasks = list(dict.fromkeys(r["task"] for r in records))
    variants = [v for v in VARIANT_ORDER if any(v == r["variant"] for r in records)]
    lines = [f"# Results: the paper's ablations at tiny scale",
             "",
             f"Written by `python reproduce.py report` from {len(records)} finished runs under "
             f"`{root}/`. Success on {EVAL_TRIALS} evaluation seeds per run (95 % Wilson "
             f"interval over all trials of a cell); `n` counts training seeds.",
             "", "| task | " + " | ".join(variants) + " |",
             "|---|" + "---|" * len(variants)]
    rows = []
    for task in tasks + ["suite"]:
        cells = []
        for v in variants:
            if task == "suite":  # suite total: only tasks with this variant finished
                runs = [x for t in tasks for x in by.get((t, v), {}).values()]
            else:
                runs = list(by.get((task, v), {}).values())
            if not runs:
                cells.append("-")
                continue
            k, n = int(sum(x.sum() for x in runs)), sum(len(x) for x in runs)
            lo, hi = wilson(k, n)
            cells.append(f"{k}/{n} ({100 * k / n:.0f} %, {100 * lo:.0f}-{100 * hi:.0f}; "
                         f"n={len(runs)})")
            rows.append({"label": f"{task} {v}", "successes": k, "trials": n, "group": v})
        lines.append(f"| {'**suite**' if task == 'suite' else task} | " + " | ".join(cells)
                     + " |")
    lines += ["", "Paired differences of success rate (bootstrap over training seeds and "
              "evaluation seeds, 10,000 resamples; a task enters only where both variants "
              "finished the same training seeds):", "",
              "| difference | task | diff | 95 % interval | seeds x trials |", "|---|---|---|---|---|"]
    for a, b in PAIRS:
        for task in tasks + ["suite"]:
            if task == "suite":
                common = [t for t in tasks if set(by.get((t, a), {})) & set(by.get((t, b), {}))]
                if len(common) < 2:
                    continue
                seeds = set.intersection(*(set(by[(t, a)]) & set(by[(t, b)]) for t in common))
                xa = {s: np.concatenate([by[(t, a)][s] for t in common]) for s in seeds}
                xb = {s: np.concatenate([by[(t, b)][s] for t in common]) for s in seeds}
            else:
                xa, xb = by.get((task, a), {}), by.get((task, b), {})
            res = paired_bootstrap(xa, xb)
            if res:
                lines.append(f"| {a} - {b} | {task} | {100 * res['diff']:+.1f} pp | "
                             f"{100 * res['lo']:+.1f} to {100 * res['hi']:+.1f} | "
                             f"{res['seeds']} x {res['trials']} |")
    lines += ["", "Touch reliance: mean L2 change of the action chunk when the tactile stream, "
              "the camera stream or the sampling noise is swapped (same step, two held-out "
              "episodes); averaged over training seeds.", "",
              "| task | variant | touch | camera | noise | touch / camera |", "|---|---|---|---|---|---|"]
    for task in tasks:
        for v in variants:
            rel = [r["reliance"] for r in records if (r["task"], r["variant"]) == (task, v)]
            if rel:
                m = {k: np.mean([x[k] for x in rel]) for k in ("touch", "camera", "noise")}
                lines.append(f"| {task} | {v} | {m['touch']:.3f} | {m['camera']:.3f} | "
                             f"{m['noise']:.3f} | {m['touch'] / max(m['camera'], 1e-9):.2f} |")
    val = [(r["task"], r["variant"], r["seed"], sum(r["validation"]), len(r["validation"]))
           for r in records]
    lines += ["", "Validation seeds (for choices only): " + ", ".join(
        f"{t} {v} s{s} {k}/{n}" for t, v, s, k, n in val), ""]
    fig_dir = os.path.join(os.path.dirname(out) or ".", "media")
    os.makedirs(fig_dir, exist_ok=True)
    fig = os.path.join(fig_dir, "results.png")
    plots.results_bars(rows, fig, "success on evaluation seeds (95 % Wilson)")
    lines += [f"![success per task and variant]({os.path.relpath(fig, os.path.dirname(out) or '.')})", ""]
    text = "\n".join(lines)
    with open(out, "w") as f:
        f.write(text)
    print(f"wrote {out} and {fig}")
    return text


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", default="sweep", choices=("sweep", "report", "reliance"))
    p.add_argument("--tasks", help="comma-separated (default: every needs_touch task, then the "
                   "control task)")
    p.add_argument("--variants", default=",".join(VARIANT_ORDER),
                   help="no_videoclean comes last of all (the issue's 'if the budget allows')")
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=SEEDS)
    p.add_argument("--workers", type=int, default=2, help="runs side by side, a thread each")
    p.add_argument("--budget-min", type=float, help="start no run after this many minutes")
    p.add_argument("--trials", type=int, default=EVAL_TRIALS)
    p.add_argument("--val-trials", type=int, default=VAL_TRIALS)
    p.add_argument("--pairs", type=int, default=RELIANCE_PAIRS)
    p.add_argument("--results", default=RESULTS_DIR)
    p.add_argument("--report-to", default="RESULTS.md")
    p.add_argument("--small", action="store_true", help="a task, two variants, a few steps")
    p.add_argument("--ckpt", help="reliance: the checkpoint")
    p.add_argument("--out", help="reliance: the JSON to write")
    opts = p.parse_args(argv)
    opts.train_args = []
    if opts.small:
        opts.tasks = opts.tasks or "peg"
        opts.variants, opts.seeds, opts.workers = "rgb,full", [42], 1
        opts.trials, opts.val_trials, opts.pairs = 2, 1, 1
        opts.train_args = ["--steps", "3", "--episodes", "4", "--vae-steps", "2",
                           "--ckpt-every", "3", "--log-every", "1"]
    if opts.command == "reliance":
        res = reliance(opts.ckpt, opts.pairs)
        with open(opts.out, "w") as f:
            json.dump(res, f)
        print(res)
    elif opts.command == "report":
        report(opts.results, opts.report_to)
    else:
        sweep(opts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
