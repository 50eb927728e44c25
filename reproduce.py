"""Reproduce the paper's ablations (Tables 1-3, Sec. 5) at tiny scale: one resumable sweep.

    python reproduce.py                     # 2 hours of the sweep in priority order, the report
    python reproduce.py --budget-min 0      # the whole ladder (66 runs, about 8 hours here)
    python reproduce.py report              # RESULTS.md and figures from what has finished
    python reproduce.py touch-ablation      # the touch runs again, their touch frozen or swapped
    python reproduce.py --small             # a task, two variants, a few steps (the test)

Each run trains one (task, variant, training seed) with the default tiny recipe, then
evaluates it on 100 evaluation seeds and 50 validation seeds. A run's record lands in
results/runs/<task>-<variant>-s<seed>.json the moment it is done (commit them as they arrive);
a rerun skips finished records and resumes half-trained checkpoints, so the sweep spans sessions.
Training seed s collects its own demos and VAE, shared by every variant of that seed, so variants
compare paired: same data, same evaluation seeds.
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

import bench
import cli
import data
import envs
import eval as evaluation
import plots
import train
from proxy import phi
from tasks import TASKS, make

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS_DIR = "results"
SEEDS = (42, 43, 44)  # training seeds; 42 is train.py's default
VARIANT_ORDER = ("rgb", "naive", "videoclean", "full", "force_only", "bias_only",
                 "no_videoclean")  # the paper's ladder, then its components
EVAL_TRIALS, VAL_TRIALS = 100, 50
PAIRS = (("full", "rgb"), ("videoclean", "naive"), ("naive", "rgb"), ("full", "videoclean"),
         ("force_only", "bias_only"))  # the report's paired differences
TIERS = (("rgb", "full"), ("naive", "videoclean"), ("force_only", "bias_only"),
         ("no_videoclean",))  # the headline pair, the ladder's middle, the components
# The ladder's cells: its variants on the tasks that need touch, the headline pair on the control
# task, the proxy's components where it matters most (insertion, search).
LADDER = {"peg": VARIANT_ORDER[:6], "search": VARIANT_ORDER[:6],
          "lift": VARIANT_ORDER[:4], "sort": VARIANT_ORDER[:4], "pick": ("rgb", "full")}
KIND_FIRST = ("peg", "search", "sort", "lift")  # insertion, search, property, force; then the rest
TOUCH_TASKS = [t for t in LADDER if TASKS[t].needs_touch]  # the suite's
LABELS = {t: t if TASKS[t].needs_touch else f"{t} (control)" for t in TASKS}
OUTSIDE = [t for t in TASKS if t not in LADDER]
JOIN_SEED, JOIN_SHARE = 42, 0.05  # a task outside LADDER joins it above this validation share
# The commits whose loss fixture equals today's code: the report counts only their records.
SAME_LOSSES = ("8e5a317", "3b87e3c", "588102c", "d446dc6")
TOUCH_ABLATIONS = ("frozen", "swapped", "rest")  # eval.py --touch: what the model is shown


# ----------------------------------------------------------------------------- the sweep
def plan(tasks, variants, seeds):
    """Runs in priority order: a training seed at a time, within it a tier of variants, a variant
    at a time over the tasks (so two runs side by side rarely share a task's demos and VAE), and
    only the ladder's cells (LADDER) of tasks it names."""
    tasks = sorted(tasks, key=lambda t: KIND_FIRST.index(t) if t in KIND_FIRST else 99)
    return [(t, v, s) for s in seeds for tier in TIERS for v in tier for t in tasks
            if v in variants and v in LADDER.get(t, ())]


def code_commit() -> str:
    """The checked-out commit of this folder, '+dirty' with uncommitted changes to tracked
    files outside results/ (a sibling run's report is no code), or 'unknown' outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, check=True,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", ".",
                                f":(exclude){RESULTS_DIR}"], cwd=HERE).returncode != 0
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def record_path(task, variant, seed, root=RESULTS_DIR):
    return os.path.join(root, "runs", f"{task}-{variant}-s{seed}.json")


def run_name(task, variant, seed, suffix=""):
    """The run's folder under runs/ (suffix '-small': the CI mode's)."""
    return f"rep-{task}-{variant}-s{seed}{suffix}"


def read_json(path):
    with open(path) as f:
        return json.load(f)


def write_json(path, obj):
    """Whole or not at all: a sweep stopped mid-write leaves no half record to skip."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(path + ".tmp", path)


def eval_successes(path) -> list:
    """The per-trial successes of an `eval.py` JSON."""
    return [t["success"] for t in read_json(path)["results"]]


def run(script, args, log):
    """One of this folder's scripts, one-threaded (runs go side by side), its output to log."""
    cmd = [sys.executable, os.path.join(HERE, script), *args]
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})


def recipe(ckpt_path) -> dict:
    """What a run trained with: train.py's arguments that set the recipe, and its dtype."""
    args = torch.load(ckpt_path, map_location="cpu", weights_only=False)["args"]
    keys = ("steps", "batch_size", "lr", "episodes", "vae_steps", "vae_phi", "ema", "set",
            "dtype_used")
    return {k: args.get(k) for k in keys}


def one_run(task, variant, seed, opts):
    """Train and evaluate one run, each in a subprocess; write its record."""
    out = record_path(task, variant, seed, opts.results)
    if os.path.exists(out):
        return out
    name = run_name(task, variant, seed, opts.suffix)
    run_dir = os.path.join("runs", name)
    os.makedirs(run_dir, exist_ok=True)
    log = os.path.join(run_dir, "reproduce.log")
    commit, start = code_commit(), time.time()  # the code as it starts
    run("train.py", ["--tiny", "--tasks", task, "--variant", variant, "--seed", str(seed),
                     "--name", name, "--threads", "1", "--resume", *opts.train_args], log)
    ckpt = os.path.join(run_dir, "ckpt.pt")
    evals = {}
    for split, trials in (("eval", opts.trials), ("validation", opts.val_trials)):
        path = os.path.join(run_dir, f"{split}.json")
        run("eval.py", ["--task", task, "--ckpt", ckpt, "--trials", str(trials), "--no-video",
                        "--out", path, *(["--validation"] if split == "validation" else [])], log)
        evals[split] = eval_successes(path)
    with open(os.path.join(run_dir, "log.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    steps = np.diff([0] + [r["step"] for r in rows])  # across resumes too
    train_min = float(np.dot(steps, [r["ms_per_step"] for r in rows])) / 60_000
    write_json(out, {"task": task, "variant": variant, "seed": seed,
                     "envs_version": envs.VERSION, "steps": rows[-1]["step"],
                     "final_loss": rows[-1]["loss"], "train_minutes": round(train_min, 1),
                     "eval_seeds": "eval.EVAL_SEED_BASE + i", "eval": evals["eval"],
                     "validation": evals["validation"], "execute": "the preset's (tiny: 2)",
                     "weights": "raw", "ckpt": ckpt, "commit": commit, "recipe": recipe(ckpt),
                     "wall_minutes": round((time.time() - start) / 60, 1)})
    return out


def sweep(opts):
    """The plan's runs not yet recorded, then the analyses they allow, then the report."""
    tasks = opts.tasks or list(LADDER)
    runs = plan(tasks, opts.variants, opts.seeds)
    todo = [r for r in runs if not os.path.exists(record_path(*r, root=opts.results))]
    if todo and code_commit().endswith("+dirty") and not opts.small:
        raise SystemExit("commit the code first: every record names the clean commit that "
                         "made it (uncommitted changes outside results/)")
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
    agreements(tasks, opts)
    misalignment_once(tasks, opts)
    report(opts.results, opts.report_to)


# ----------------------------------------------------------------------------- agreement
def agreement_models(res) -> set:
    """The variants an agreement result scores ('full vs rgb' -> full; rgb is the reference)."""
    return {"rgb"} | {k.split(" vs ")[0] for k in res["scores"]}


def agreements(tasks, opts):
    """Table 3's agreement for every (task, seed) with rgb and at least one more run of the
    paper's ladder (VARIANT_ORDER[:4]) recorded, over all of them: written once, and again when
    more of the ladder has finished."""
    for task in tasks:
        for seed in opts.seeds:
            out = os.path.join(opts.results, f"agreement-{task}-s{seed}.json")
            ladder = [v for v in VARIANT_ORDER[:4]
                      if os.path.exists(record_path(task, v, seed, opts.results))]
            if "rgb" not in ladder or len(ladder) < 2:
                continue
            if os.path.exists(out) and agreement_models(read_json(out)) >= set(ladder):
                continue  # it scores every finished variant already
            ckpts = [os.path.join("runs", run_name(task, v, seed, opts.suffix), "ckpt.pt")
                     for v in ladder]
            if not all(map(os.path.exists, ckpts)):  # records committed, checkpoints elsewhere
                print(f"skipped {out}: needs {', '.join(ckpts)}", flush=True)
                continue
            write_json(out, agreement(task, seed, opts.windows, suffix=opts.suffix,
                                      variants=ladder) | {"commit": code_commit()})
            print(f"wrote {out}", flush=True)


def held_out_episodes(task, n, size, offset):
    """Tactile-blind expert rollouts (actions independent of the hidden answer) on validation
    seeds VALIDATION_SEED_BASE + offset + i, which no evaluation uses: [[obs, ...], ...]."""
    env = make(task, rgb_size=size, tactile_size=size)
    seeds = [evaluation.VALIDATION_SEED_BASE + offset + i for i in range(n)]
    episodes = [[obs for obs, _ in bench.rollout(env, seed, True)[2]] for seed in seeds]
    env.close()
    return episodes


def ssim(a, b, k=7, c1=0.01**2, c2=0.03**2):
    """Mean SSIM of images in [0, 1], (..., H, W, 3), over k x k uniform windows per channel."""
    lead = a.shape[:-3]
    a, b = (torch.from_numpy(x).double().movedim(-1, -3).flatten(0, -4) for x in (a, b))
    pool = lambda x: torch.nn.functional.avg_pool2d(x, k, 1)
    ma, mb = pool(a), pool(b)
    va, vb, cov = pool(a * a) - ma**2, pool(b * b) - mb**2, pool(a * b) - ma * mb
    s = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2))
    return s.mean((-3, -2, -1)).reshape(lead).numpy()


def frame_scores(pred, ref):
    """Per window and horizon: MSE, MAE, PSNR (dB) and SSIM of uint8 frames (N, F, H, W, 3)."""
    p, r = pred.astype(float) / 255, ref.astype(float) / 255
    mse = ((p - r) ** 2).mean((-3, -2, -1))
    return {"mse": mse, "mae": np.abs(p - r).mean((-3, -2, -1)),
            "psnr": 10 * np.log10(1 / np.maximum(mse, 1e-10)), "ssim": ssim(p, r)}


def predicted_frames(model, instruction, starts, seed, horizons):
    """The model's decoded future frames after each window's observed past: (N, F, H, W, 3)."""
    frames = []
    for i, (episode, t) in enumerate(starts):
        policy = evaluation.WAMPolicy(model, instruction, decode=True)
        policy.reset(seed + i)  # the same noise for every variant: video noise comes first
        policy.obs = episode[: t + 1]
        evaluation.plan_together([policy])
        frames.append(policy.predicted[0][:horizons])
    return np.stack(frames)


def changes_against_naive(scores, variants, windows):
    """The relative MSE change of videoclean and full against naive, over all horizons and the
    longest, with a bootstrap interval over windows; only for variants scored here."""
    idx = np.random.default_rng(0).integers(windows, size=(10_000, windows))  # resampled
    changes = {}
    for v in [v for v in ("videoclean", "full") if v in variants and "naive" in variants]:
        for ref in ("rgb", "truth"):
            for h, name in ((slice(None), "all"), (slice(-1, None), "longest")):
                base = scores["naive", ref]["mse"][:, h].mean(1)
                mine = scores[v, ref]["mse"][:, h].mean(1)
                rel = mine[idx].mean(1) / base[idx].mean(1) - 1
                changes[f"{v} vs naive, MSE to {ref}, {name} horizons"] = {
                    "change": float(mine.mean() / base.mean() - 1),
                    "lo": float(np.percentile(rel, 2.5)), "hi": float(np.percentile(rel, 97.5))}
    return changes


@torch.no_grad()
def agreement(task, seed, windows=60, runs_dir="runs", suffix="",
              variants=("rgb", "naive", "videoclean", "full")):
    """Table 3: each variant's predicted future video against the rgb model's and against the
    ground truth, on the same held-out windows with the same noise: per variant and reference
    {metric: (F,) mean by horizon}, and the changes against naive where it was scored."""
    torch.set_num_threads(1)
    models = {v: train.model_from_checkpoint(train.load_checkpoint(
        os.path.join(runs_dir, run_name(task, v, seed, suffix), "ckpt.pt")), "raw")
        for v in variants}
    cfg = models["rgb"].cfg
    f = cfg.frames_per_block
    episodes = held_out_episodes(task, max(1, windows // 3), cfg.image_size, 20_000)
    starts = [(e, t) for e in episodes for t in (0, len(e) // 3, 2 * len(e) // 3)
              if t + f < len(e)][:windows]
    truth = np.stack([[e[t + 1 + j]["rgb"] for j in range(f)] for e, t in starts])
    pred = {v: predicted_frames(model, TASKS[task].instruction, starts, seed, f)
            for v, model in models.items()}
    scores = {(v, ref): frame_scores(pred[v], pred["rgb"] if ref == "rgb" else truth)
              for v in variants for ref in ("rgb", "truth") if (v, ref) != ("rgb", "rgb")}
    result = {"task": task, "seed": seed, "windows": len(starts), "horizons": f,
              "scores": {f"{v} vs {ref}": {k: x.mean(0).tolist() for k, x in sc.items()}
                         for (v, ref), sc in scores.items()}}
    return result | changes_against_naive(scores, variants, len(starts))


# ----------------------------------------------------------------------------- misalignment
def correlations(x, y):
    """(Pearson, Spearman) of two 1-D arrays."""
    rank = lambda v: np.argsort(np.argsort(v)).astype(float)
    return float(np.corrcoef(x, y)[0, 1]), float(np.corrcoef(rank(x), rank(y))[0, 1])


def frame_pair_changes(e, t):
    """From frame t to t + 1 of demo e: the RGB pixel change, ||Phi||, and the simulator's
    contact change (summed normal force, slip and shear change of both pads)."""
    pixel = np.abs(e["rgb"][t + 1].astype(float) - e["rgb"][t]).mean() / 255
    norm = phi(evaluation.unit(e["tactile"][t]), evaluation.unit(e["tactile"][t + 1])).norm()
    change = {k: e[k][t + 1] - e[k][t] for k in ("normal_force", "slip", "shear")}
    contact = {"normal force": np.abs(change["normal_force"]).sum(),
               "slip": np.abs(change["slip"]).sum(),
               "shear": np.linalg.norm(change["shear"], axis=-1).sum()}
    return pixel, norm.item(), contact


def misalignment(tasks, pairs=5000, seed=42, episodes=200, out_dir=RESULTS_DIR):
    """Sec. 3.2's pixel-contact misalignment: over `pairs` consecutive frame pairs of demos
    (drawn evenly over the tasks), how RGB pixel change and ||Phi|| track contact change."""
    rng = np.random.default_rng(seed)
    rows = []
    for k, task in enumerate(tasks):
        eps = data.demos(task, episodes, seed, (32, 64))
        cand = [(e, t) for e in eps for t in range(len(e["rgb"]) - 1)]
        share = pairs // len(tasks) + (k < pairs % len(tasks))  # all `pairs`, evenly
        rows += [(task, *frame_pair_changes(*cand[i])) for i in rng.permutation(len(cand))[:share]]
    pixel, phis = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
    result = {"pairs": len(rows), "tasks": list(tasks)}
    for key in rows[0][3]:
        c = np.array([r[3][key] for r in rows])
        result[key] = {"pixel": correlations(pixel, c), "phi": correlations(phis, c)}
    force = np.array([r[3]["normal force"] for r in rows])
    os.makedirs(out_dir, exist_ok=True)
    result["figure"] = os.path.join(out_dir, "misalignment.png")
    plots.misalignment_scatter(pixel, phis, force, [r[0] for r in rows], result["figure"])
    return result


def misalignment_once(tasks, opts):
    """The misalignment over these tasks' demos, unless measured already (it needs no model)."""
    out = os.path.join(opts.results, "misalignment.json")
    if not os.path.exists(out):
        write_json(out, misalignment(tasks, opts.frame_pairs, episodes=opts.demo_episodes,
                                     out_dir=opts.results) | {"commit": code_commit()})
        print(f"wrote {out}", flush=True)


# ----------------------------------------------------------------------------- touch ablations
def ablation_path(task, variant, seed, touch, root=RESULTS_DIR):
    return os.path.join(root, "touch-ablation", f"{task}-{variant}-s{seed}-{touch}.json")


def ablation_list(text) -> list:
    """--ablations: a comma-separated subset of TOUCH_ABLATIONS, kept in their order."""
    asked = cli.comma_list(cli.one_of(TOUCH_ABLATIONS, "ablation"), "ablation")(text)
    return [a for a in TOUCH_ABLATIONS if a in asked]


def starts_at_rest(task, trials) -> bool:
    """Whether every evaluation episode's first touch is the resting gel."""
    env = make(task)
    first = [env.reset(seed=evaluation.EVAL_SEED_BASE + i)[0]["tactile"] for i in range(trials)]
    env.close()
    return all(np.array_equal(f, envs.resting_tactile(*f.shape[:2])) for f in first)


def touch_ablation(opts):
    """Does a touch run use touch in closed loop, and which touch? Each touch run is evaluated
    again on its evaluation seeds (`eval.py --touch`), shown as touch the episode's first frame
    at every step (frozen: the grasp, no later contact), another episode's first frame
    (swapped: a familiar grasp, not this one) or the resting gel (rest); one JSON per run and
    ablation, skipped when written. Where every episode starts out of contact the first frame
    is the resting gel, so only rest runs; elsewhere `opts.ablations` picks."""
    chosen, at_rest = set(), {}
    for r in load_records(opts.results):
        if (r["variant"] == "rgb" or r["variant"] not in opts.variants
                or r["seed"] not in opts.seeds or (opts.tasks and r["task"] not in opts.tasks)
                or not os.path.exists(r["ckpt"])):
            continue
        if r["task"] not in at_rest:
            at_rest[r["task"]] = starts_at_rest(r["task"], opts.trials)
        for touch in ("rest",) if at_rest[r["task"]] else opts.ablations:
            path = ablation_path(r["task"], r["variant"], r["seed"], touch, opts.results)
            if not os.path.exists(path):
                os.makedirs(os.path.dirname(path), exist_ok=True)
                evaluation.main(["--task", r["task"], "--ckpt", r["ckpt"], "--trials",
                                 str(opts.trials), "--touch", touch, "--no-video",
                                 "--workers", str(opts.workers), "--out", path])
        chosen.add((r["task"], r["variant"], r["seed"]))
    return load_touch_ablations(opts.results, opts.trials,
                                lambda r: (r["task"], r["variant"], r["seed"]) in chosen)


def load_touch_ablations(root=RESULTS_DIR, trials=EVAL_TRIALS, keep=lambda record: True):
    """The touch ablations under `root` of the records `keep` accepts, beside the record's own
    evaluation: {(task, variant): {"observed" or ablation: {seed: (trials,) bool}}}; one not
    measured (frozen and swapped where episodes start at rest) is absent."""
    out = {}
    for r in filter(keep, load_records(root)):
        paths = {t: ablation_path(r["task"], r["variant"], r["seed"], t, root)
                 for t in TOUCH_ABLATIONS}
        found = {t: path for t, path in paths.items() if os.path.exists(path)}
        if not found:
            continue
        runs = out.setdefault((r["task"], r["variant"]), {})
        for touch, path in found.items():
            runs.setdefault(touch, {})[r["seed"]] = np.array(eval_successes(path)[:trials])
        runs.setdefault("observed", {})[r["seed"]] = np.array(r["eval"][:trials])
    return out


def touch_ablation_lines(res) -> list:
    """Markdown: successes under each ablation and its paired difference from observed touch."""
    lines = ["| task | variant | seeds | observed | " +
             " | ".join(f"{t} (minus observed, points)" for t in TOUCH_ABLATIONS) + " |",
             "|---|---|---|---|" + "---|" * len(TOUCH_ABLATIONS)]
    for (task, variant), runs in sorted(res.items()):
        seeds = sorted(set.intersection(*(set(v) for v in runs.values())))
        if not seeds:
            continue
        total = lambda t: int(sum(runs[t][s].sum() for s in seeds))
        cells = []
        for t in TOUCH_ABLATIONS:
            if t not in runs:  # rest alone: the episodes start at rest, so the same frames
                cells.append("= rest" if set(runs) == {"observed", "rest"} else "not run")
                continue
            d = paired_bootstrap({s: runs[t][s] for s in seeds},
                                 {s: runs["observed"][s] for s in seeds})
            cells.append(f"{total(t)} ({100 * d['diff']:+.1f}, {100 * d['lo']:+.1f} to "
                         f"{100 * d['hi']:+.1f})")
        n = sum(len(runs["observed"][s]) for s in seeds)
        lines.append(f"| {task} | {variant} | {','.join(map(str, seeds))} | "
                     f"{total('observed')} of {n} | " + " | ".join(cells) + " |")
    return lines


# ----------------------------------------------------------------------------- report
def paired_bootstrap(a, b, reps=10_000, seed=0, chunk=500):
    """Success-rate difference a - b with a 95 % interval, bootstrapped hierarchically: each
    resample draws training seeds with replacement, then within each drawn seed its trials,
    trial i of a and of b (the same evaluation seed) drawn together. a, b: {training seed:
    (trials,) bool}; over the seeds both have (None where they share none)."""
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    d = np.array([np.asarray(a[s], float) - np.asarray(b[s], float) for s in seeds])  # (S, N)
    rng, boot = np.random.default_rng(seed), []
    for start in range(0, reps, chunk):  # in chunks: the trial draws are (chunk, S, N)
        n = min(chunk, reps - start)
        drawn = rng.integers(len(seeds), size=(n, len(seeds), 1))
        trials = rng.integers(d.shape[1], size=(n, len(seeds), d.shape[1]))
        boot.append(d[drawn, trials].mean((1, 2)))
    lo, hi = np.percentile(np.concatenate(boot), [2.5, 97.5])
    return {"diff": float(d.mean()), "lo": float(lo), "hi": float(hi), "seeds": seeds,
            "trials": int(d.shape[1])}


def load_records(root=RESULTS_DIR):
    folder = os.path.join(root, "runs")
    names = sorted(os.listdir(folder)) if os.path.isdir(folder) else []
    return [read_json(os.path.join(folder, name)) for name in names if name.endswith(".json")]


def left_out(record):
    """Why the report leaves a record out, or None: it counts only what code with today's
    losses made (SAME_LOSSES), and no commit names uncommitted code."""
    commit = record.get("commit")
    if commit is None:
        return "names no commit"
    if commit.endswith("+dirty"):
        return f"{commit}: uncommitted code"
    if not commit.startswith(SAME_LOSSES):
        return f"{commit}: not in SAME_LOSSES"
    if record["variant"] not in VARIANT_ORDER:
        return f"{record['variant']}: not a variant today"
    if not is_the_recipe(record.get("recipe") or {}):
        return "not the default recipe"
    return None


def is_the_recipe(recipe: dict) -> bool:
    """Whether a record's recipe (one_run's `recipe`) is train.py's tiny default: the records
    before d446dc6 named the normalised proxy with --set, which is the default since."""
    default = train.TRAIN_DEFAULTS["tiny"]
    return (all(recipe.get(k) == v for k, v in default.items())
            and recipe.get("set") in ([], ["proxy_normalized=True"]))


def seed_counts(runs, split, seeds):
    """A cell, '31 / - / 40 of 100 (71 / 200)': successes at each training seed ('-': not
    trained yet) of the trials a seed, then the sum over those trained. runs: {seed: record}."""
    got = {s: runs[s][split] for s in seeds if s in runs}
    each = " / ".join(str(sum(got[s])) if s in got else "-" for s in seeds)
    if not got:
        return each
    sizes = ", ".join(str(n) for n in sorted({len(x) for x in got.values()}))
    total = sum(sum(x) for x in got.values()), sum(len(x) for x in got.values())
    return f"{each} of {sizes} ({total[0]} / {total[1]})"


def suite_runs(by, variant):
    """{seed: {split: the trials of TOUCH_TASKS end to end}} at the training seeds where each of
    them has a run of `variant`: the suite's pseudo-records."""
    have = set.intersection(*(set(by.get((t, variant), {})) for t in TOUCH_TASKS))
    return {s: {split: sum((by[t, variant][s][split] for t in TOUCH_TASKS), [])
                for split in ("eval", "validation")} for s in sorted(have)}


def preamble(root, records, kept, seeds) -> list:
    """What the report counts, what it leaves out and why, and how to read a cell."""
    gone = [f"{r['task']}-{r['variant']}-s{r['seed']} ({left_out(r)})" for r in records
            if left_out(r)]
    return ["# Results: the paper's ablations at tiny scale", "",
            f"Written by `python reproduce.py report` from the run records under `{root}/runs/` "
            f"made by code whose losses equal today's (SAME_LOSSES: {', '.join(SAME_LOSSES)}): "
            f"{len(kept)} of {len(records)} records.", "",
            f"Left out ({len(gone)}): {', '.join(gone) or 'none'}.", "",
            f"Each cell: successes at training seeds {' / '.join(map(str, seeds))} ('-': not "
            f"trained yet) of the trials a seed, then (successes / trials) over the seeds "
            f"trained. The suite row sums the tasks that need touch ({', '.join(TOUCH_TASKS)}) "
            f"at the training seeds where each of them has a run of the variant; the control "
            f"task, which the camera alone can solve, is left out of it.", ""]


def success_table(by, suite, seeds, split) -> list:
    """A row per ladder task, then the suite's; a column per variant of the ladder or a record
    (a cell neither has stays empty)."""
    variants = [v for v in VARIANT_ORDER if any(v in LADDER[t] or (t, v) in by for t in LADDER)]
    lines = ["| task | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for t in LADDER:
        cells = [seed_counts(by.get((t, v), {}), split, seeds)
                 if v in LADDER[t] or (t, v) in by else "" for v in variants]
        lines.append(f"| {LABELS[t]} | " + " | ".join(cells) + " |")
    cells = [seed_counts(suite[v], split, seeds) if v in suite else "" for v in variants]
    return lines + ["| **suite** | " + " | ".join(cells) + " |"]


def paired_lines(by, suite) -> list:
    """The paired differences (PAIRS) on each ladder task and the suite, where both have runs."""
    lines = ["", "## Paired differences", "",
             "Success rate of the first variant minus the second's on the evaluation seeds, in "
             "points, over the training seeds both have; 95 % interval of a hierarchical "
             "bootstrap (10,000 resamples of the training seeds, then of the trials within "
             "each, the two variants' trials paired by evaluation seed).", "",
             "| difference | task | training seeds | trials a seed | mean (points) "
             "| 95 % interval |", "|---|---|---|---|---|---|"]
    for a, b in PAIRS:
        cells = [(LABELS[t], by.get((t, a), {}), by.get((t, b), {})) for t in LADDER]
        for name, x, y in cells + [("suite", suite.get(a, {}), suite.get(b, {}))]:
            d = paired_bootstrap({s: r["eval"] for s, r in x.items()},
                                 {s: r["eval"] for s, r in y.items()})
            if d:
                lines.append(f"| {a} - {b} | {name} | {', '.join(map(str, d['seeds']))} | "
                             f"{d['trials']} | {100 * d['diff']:+.1f} | {100 * d['lo']:+.1f} "
                             f"to {100 * d['hi']:+.1f} |")
    return lines


def screen_lines(by) -> list:
    """The tasks outside the ladder: whether the headline pair clears the bar at JOIN_SEED."""
    lines = ["", f"## Outside the ladder: {', '.join(OUTSIDE)}", "",
             f"{' and '.join(OUTSIDE)} join the ladder only where a model scores above "
             f"{100 * JOIN_SHARE:.0f} % on validation at seed {JOIN_SEED}. Their successes "
             f"there:", "", "| task | variant | validation | evaluation | above the bar |",
             "|---|---|---|---|---|"]
    for t in OUTSIDE:
        for v in TIERS[0]:
            r = by.get((t, v), {}).get(JOIN_SEED)
            if r is None:
                lines.append(f"| {t} | {v} | - | - | - |")
                continue
            ok, n = sum(r["validation"]), len(r["validation"])
            lines.append(f"| {t} | {v} | {ok} of {n} | {sum(r['eval'])} of {len(r['eval'])} | "
                         f"{'yes' if ok > JOIN_SHARE * n else 'no'} |")
    return lines


def agreement_lines(a) -> list:
    """Markdown for one agreement result (Table 3)."""
    lines = ["", f"VideoClean agreement on `{a['task']}`, training seed {a['seed']}: predicted "
             f"future frames against the `rgb` model's and against the ground truth, "
             f"{a['windows']} held-out windows, the same noise for every model; horizons 1-"
             f"{a['horizons']} (control steps ahead); measured at "
             f"{a.get('commit', 'an unnamed commit')}.", "",
             "| model | against | MSE by horizon (x 1e-3) | PSNR (dB) | SSIM |",
             "|---|---|---|---|---|"]
    for key, sc in a["scores"].items():
        v, ref = key.split(" vs ")
        mse = " / ".join(f"{1e3 * x:.2f}" for x in sc["mse"])
        lines.append(f"| {v} | {ref} | {mse} | {np.mean(sc['psnr']):.1f} | "
                     f"{np.mean(sc['ssim']):.3f} |")
    changes = {k: c for k, c in a.items() if isinstance(c, dict) and "change" in c}
    if changes:
        lines += ["", "| relative MSE change | change | 95 % interval (bootstrap over windows) |",
                  "|---|---|---|"]
    for key, c in changes.items():
        lines.append(f"| {key} | {100 * c['change']:+.1f} % | {100 * c['lo']:+.1f} to "
                     f"{100 * c['hi']:+.1f} % |")
    return lines


def ablation_lines(root) -> list:
    """The touch ablations of the records the report counts, where any were measured."""
    ablations = load_touch_ablations(root, keep=lambda r: left_out(r) is None)
    if not ablations:
        return []
    return ["", "Closed-loop touch ablations (`reproduce.py touch-ablation`): each touch run "
            "evaluated again on its evaluation seeds, shown as touch the episode's first frame "
            "(frozen), another episode's first frame (swapped) or the resting gel (rest) at "
            "every step; successes, and the paired difference from the observed touch with its "
            "95 % interval.", ""] + touch_ablation_lines(ablations)


def misalignment_lines(root) -> list:
    path = os.path.join(root, "misalignment.json")
    if not os.path.exists(path):
        return []
    m = read_json(path)
    lines = ["", f"Pixel-contact misalignment: {m['pairs']} consecutive frame pairs of demos "
             f"({', '.join(m['tasks'])}), measured at {m.get('commit', 'an unnamed commit')}; "
             f"correlation with the simulator's contact change (Pearson / Spearman). Figure: "
             f"`{m['figure']}`.", "",
             "| contact change | RGB pixel change | norm of Phi |", "|---|---|---|"]
    for key, c in m.items():
        if isinstance(c, dict):
            lines.append(f"| {key} | {c['pixel'][0]:.2f} / {c['pixel'][1]:.2f} | "
                         f"{c['phi'][0]:.2f} / {c['phi'][1]:.2f} |")
    return lines


def figure_lines(by, root, out) -> list:
    """success.png, each cell's training seeds pooled, and the note on what its intervals mean."""
    bars = [{"label": f"{t} {v}", "successes": sum(sum(r["eval"]) for r in by[t, v].values()),
             "trials": sum(len(r["eval"]) for r in by[t, v].values()), "group": v}
            for t in [*LADDER, *OUTSIDE] for v in VARIANT_ORDER if (t, v) in by]
    if not bars:
        return []
    fig = os.path.join(root, "success.png")
    plots.results_bars(bars, fig, "evaluation seeds, training seeds pooled (Wilson: trials only)")
    link = os.path.relpath(fig, os.path.dirname(out) or ".")
    return ["", f"![success per task and variant]({link})", "",
            "The figure pools each cell's training seeds: its 95 % Wilson intervals cover "
            "the evaluation trials only, not the spread over training seeds."]


def report(root=RESULTS_DIR, out="RESULTS.md"):
    """RESULTS.md (and success.png) from the records under root/runs alone; returns the
    markdown, the same bytes from any clone."""
    records = load_records(root)
    if not records:
        print(f"no finished runs under {root}/")
        return ""
    kept = [r for r in records if left_out(r) is None]
    by = {}
    for r in kept:
        by.setdefault((r["task"], r["variant"]), {})[r["seed"]] = r
    seeds = sorted(set(SEEDS) | {r["seed"] for r in kept})
    suite = {v: suite_runs(by, v) for v in VARIANT_ORDER
             if all(v in LADDER[t] for t in TOUCH_TASKS)}
    lines = [*preamble(root, records, kept, seeds), "## Evaluation seeds", "",
             *success_table(by, suite, seeds, "eval"), "", "## Validation seeds", "",
             "The recipe was chosen on these seeds, so they are no test of it.", "",
             *success_table(by, suite, seeds, "validation"), *paired_lines(by, suite),
             *screen_lines(by)]
    for name in sorted(os.listdir(root)):
        if name.startswith("agreement-"):
            lines += agreement_lines(read_json(os.path.join(root, name)))
    lines += ablation_lines(root) + misalignment_lines(root) + figure_lines(by, root, out)
    text = "\n".join(lines + [""])
    with open(out, "w") as f:
        f.write(text)
    print(f"wrote {out}")
    return text


# ----------------------------------------------------------------------------- command line
def options(argv=None):
    """The parsed command line, with the CI mode's settings. A bad value is refused here
    (cli.py) with argparse's usage and exit status 2, before any work."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", default="sweep",
                   choices=("sweep", "report", "agreement", "misalignment", "touch-ablation"),
                   help="agreement, misalignment: the sweep's analyses alone, where due")
    p.add_argument("--tasks", type=cli.comma_list(cli.one_of(TASKS, "task"), "task"),
                   help="comma-separated (default: the ladder's, LADDER)")
    p.add_argument("--variants", type=cli.comma_list(cli.one_of(VARIANT_ORDER, "variant"),
                                                     "variant"), default=list(VARIANT_ORDER))
    p.add_argument("--seeds", type=cli.comma_list(cli.nonnegative_int, "seed"),
                   default=list(SEEDS), help="training seeds, comma-separated")
    p.add_argument("--workers", type=cli.positive_int, default=2, help="runs side by side")
    p.add_argument("--budget-min", type=cli.number(float, 0), default=120,
                   help="start no run after this many minutes (0: no limit)")
    p.add_argument("--trials", type=cli.positive_int, default=EVAL_TRIALS)
    p.add_argument("--val-trials", type=cli.positive_int, default=VAL_TRIALS)
    p.add_argument("--frame-pairs", type=cli.positive_int, default=5000,
                   help="misalignment: frame pairs")
    p.add_argument("--windows", type=cli.positive_int, default=60,
                   help="agreement: held-out windows")
    p.add_argument("--results", default=RESULTS_DIR)
    p.add_argument("--report-to", default="RESULTS.md")
    p.add_argument("--small", action="store_true", help="a task, two variants, a few steps")
    p.add_argument("--out", help="touch-ablation: the file to write")
    p.add_argument("--ablations", default=",".join(TOUCH_ABLATIONS), type=ablation_list,
                   help="touch-ablation: which of " + ", ".join(TOUCH_ABLATIONS) + " to run")
    opts = p.parse_args(argv)
    opts.train_args, opts.demo_episodes, opts.suffix = [], 200, ""
    if opts.small:
        opts.tasks = opts.tasks or ["peg"]
        opts.variants, opts.seeds, opts.workers = ["rgb", "full"], [42], 1
        opts.trials, opts.val_trials = 2, 1
        opts.windows, opts.frame_pairs, opts.demo_episodes = 3, 40, 4
        opts.train_args = ["--steps", "3", "--episodes", "4", "--vae-steps", "2",
                           "--ckpt-every", "3", "--log-every", "1"]
        opts.suffix = "-small"
    return opts


def main(argv=None):
    opts = options(argv)
    if opts.command == "touch-ablation":
        text = "\n".join(touch_ablation_lines(touch_ablation(opts)))
        print(text)
        if opts.out:
            with open(opts.out, "w") as f:
                f.write(text + "\n")
    elif opts.command == "agreement":
        agreements(opts.tasks or list(LADDER), opts)
    elif opts.command == "misalignment":
        misalignment_once(opts.tasks or list(TASKS), opts)
    elif opts.command == "report":
        report(opts.results, opts.report_to)
    else:
        sweep(opts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
