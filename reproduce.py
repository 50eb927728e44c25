"""Reproduce the paper's ablations (Tables 1-3, Sec. 5) at tiny scale: one resumable sweep.

    python reproduce.py                     # 2 hours of the sweep in priority order, the report
    python reproduce.py --budget-min 0      # the whole plan (about 20 hours here)
    python reproduce.py report              # RESULTS.md and figures from what has finished
    python reproduce.py --small             # a task, two variants, a few steps (the test)
    python reproduce.py --steps 12000       # the same plan at another schedule, kept apart

Each run trains one (task, variant, training seed) with the default tiny recipe, then
evaluates it on 100 evaluation seeds and 50 validation seeds and measures its touch reliance.
A run's record lands in results/runs/<task>-<variant>-s<seed>.json the moment it is done
(commit them as they arrive); a rerun skips finished records and resumes half-trained checkpoints,
so the sweep spans sessions. Training seed s collects its own demos and VAE, shared by every
variant of that seed, so variants compare paired: same data, same evaluation seeds.
"""
import argparse
import json
import os
import re
import shutil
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
                 "no_videoclean")  # the paper's ladder, then its components
EVAL_TRIALS, VAL_TRIALS = 100, 50
RELIANCE_PAIRS = 12
PAIRS = (("full", "rgb"), ("videoclean", "naive"), ("naive", "rgb"), ("full", "videoclean"),
         ("force_only", "bias_only"))  # the report's paired differences
TIERS = (("rgb", "full"), ("naive", "videoclean"), ("force_only", "bias_only"),
         ("no_videoclean",))  # the headline pair, the ladder's middle, the components
# The ladder's cells: its variants on the tasks that need touch, the headline pair on the control
# task, the proxy's components where it matters most (insertion, search).
LADDER = {"peg": VARIANT_ORDER[:6], "search": VARIANT_ORDER[:6],
          "lift": VARIANT_ORDER[:4], "sort": VARIANT_ORDER[:4], "pick": ("rgb", "full")}
KIND_FIRST = ("peg", "search", "sort", "lift")  # insertion, search, property, force; then the rest


def plan(tasks, variants, seeds):
    """Runs in priority order: a training seed at a time, within it a tier of variants, a variant
    at a time over the tasks (so two runs side by side rarely share a task's demos and VAE), and
    only the ladder's cells (LADDER) of tasks it names."""
    tasks = sorted(tasks, key=lambda t: KIND_FIRST.index(t) if t in KIND_FIRST else 99)
    return [(t, v, s) for s in seeds for tier in TIERS for v in tier for t in tasks
            if v in variants and v in LADDER.get(t, ())]


def code_commit() -> str:
    """The checked-out commit of this folder, '+dirty' with uncommitted changes to tracked
    files outside results/ (a sibling run's report is no code), or 'unknown' outside git:
    which code a record's run used."""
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
    """The run's folder under runs/ (suffix '-small' for the CI mode, '-<recipe>' and
    '-steps<n>' for a recipe or schedule under test)."""
    return f"rep-{task}-{variant}-s{seed}{suffix}"


def run(cmd, log):
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        subprocess.run(cmd, check=True, stdout=f, stderr=subprocess.STDOUT,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})


def eval_successes(path) -> list:
    """The per-trial successes of an `eval.py` JSON."""
    with open(path) as f:
        return [t["success"] for t in json.load(f)["results"]]


def recipe(ckpt_path) -> dict:
    """What a run trained with: train.py's arguments that set the recipe, and its dtype."""
    args = torch.load(ckpt_path, map_location="cpu", weights_only=False)["args"]
    keys = ("steps", "batch_size", "lr", "episodes", "vae_steps", "vae_phi", "ema", "set",
            "dtype_used")
    return {k: args.get(k) for k in keys}


def one_run(task, variant, seed, opts):
    """Train, evaluate and probe one run (each in a one-thread subprocess); write its record."""
    out = record_path(task, variant, seed, opts.results)
    if os.path.exists(out):
        return out
    name = run_name(task, variant, seed, opts.suffix)
    run_dir = os.path.join("runs", name)
    os.makedirs(run_dir, exist_ok=True)
    log = os.path.join(run_dir, "reproduce.log")
    py, commit, start = sys.executable, code_commit(), time.time()  # the code as it starts
    run([py, os.path.join(HERE, "train.py"), "--tiny", "--tasks", task, "--variant", variant,
         "--seed", str(seed), "--name", name, "--threads", "1", "--resume", *opts.train_args],
        log)
    ckpt = os.path.join(run_dir, "ckpt.pt")
    evals = {}
    for split, trials in (("eval", opts.trials), ("validation", opts.val_trials)):
        path = os.path.join(run_dir, f"{split}.json")
        run([py, os.path.join(HERE, "eval.py"), "--task", task, "--ckpt", ckpt, "--trials",
             str(trials), "--no-video", "--out", path,
             *(["--validation"] if split == "validation" else [])], log)
        evals[split] = eval_successes(path)
    rel_path = os.path.join(run_dir, "reliance.json")
    run([py, os.path.abspath(__file__), "reliance", "--ckpt", ckpt, "--pairs", str(opts.pairs),
         "--out", rel_path], log)
    with open(rel_path) as f:
        reliance = json.load(f)
    with open(os.path.join(run_dir, "log.jsonl")) as f:
        rows = [json.loads(line) for line in f]
    steps = np.diff([0] + [r["step"] for r in rows])  # across resumes too
    train_min = float(np.dot(steps, [r["ms_per_step"] for r in rows])) / 60_000
    import envs

    record = {"task": task, "variant": variant, "seed": seed, "envs_version": envs.VERSION,
              "steps": rows[-1]["step"],
              "final_loss": rows[-1]["loss"], "train_minutes": round(train_min, 1),
              "eval_seeds": "eval.EVAL_SEED_BASE + i", "eval": evals["eval"],
              "validation": evals["validation"], "reliance": reliance,
              "execute": "the preset's (tiny: 2)", "weights": "raw", "ckpt": ckpt,
              "commit": commit, "recipe": recipe(ckpt),
              "wall_minutes": round((time.time() - start) / 60, 1)}
    os.makedirs(os.path.dirname(out), exist_ok=True)
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(record, f, indent=1)
    os.replace(tmp, out)
    return out


def sweep(opts):
    from tasks import TASKS

    tasks = opts.tasks.split(",") if opts.tasks else list(LADDER)
    runs = plan(tasks, opts.variants.split(","), opts.seeds)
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
    diagnostics(tasks, opts)
    report(opts.results, opts.report_to)


def agreement_models(res) -> set:
    """The variants an agreement result scores ('full vs rgb' -> full; rgb is the reference)."""
    return {"rgb"} | {k.split(" vs ")[0] for k in res["scores"]}


def diagnostics(tasks, opts):
    """Table 3's agreement for every (task, seed) with rgb and at least one more ladder run
    (TIERS[0]) finished, over all of them; rewritten when a later call has finished more of
    the ladder. Then the misalignment once (skipped when its JSON exists)."""
    for task in tasks:
        for seed in opts.seeds:
            out = os.path.join(opts.results, f"agreement-{task}-s{seed}.json")
            ladder = [v for v in TIERS[0]
                      if os.path.exists(record_path(task, v, seed, opts.results))]
            if "rgb" not in ladder or len(ladder) < 2:
                continue
            if os.path.exists(out):
                with open(out) as f:
                    if agreement_models(json.load(f)) >= set(ladder):
                        continue
            ckpts = [os.path.join("runs", run_name(task, v, seed, opts.suffix), "ckpt.pt")
                     for v in ladder]
            if not all(map(os.path.exists, ckpts)):  # records committed, checkpoints elsewhere
                print(f"skipped {out}: needs {', '.join(ckpts)}", flush=True)
                continue
            res = agreement(task, seed, opts.windows, suffix=opts.suffix, variants=ladder)
            with open(out, "w") as f:
                json.dump(res, f, indent=1)
            print(f"wrote {out}", flush=True)
    out = os.path.join(opts.results, "misalignment.json")
    if not os.path.exists(out) and not opts.steps:  # model-free: the preset's sweep has it
        res = misalignment(tasks, opts.frame_pairs, episodes=opts.demo_episodes,
                           out_dir=opts.results)
        with open(out, "w") as f:
            json.dump(res, f, indent=1)
        print(f"wrote {out}", flush=True)


# ----------------------------------------------------------------------------- reliance
def held_out_episodes(task, n, size, offset):
    """Tactile-blind expert rollouts (actions independent of the hidden answer) on validation
    seeds VALIDATION_SEED_BASE + offset + i, which no evaluation uses: [[obs, ...], ...]."""
    import bench
    from eval import VALIDATION_SEED_BASE
    from tasks import make

    env = make(task, rgb_size=size, tactile_size=size)
    episodes = [[obs for obs, _ in bench.rollout(env, VALIDATION_SEED_BASE + offset + i, True)[2]]
                for i in range(n)]
    env.close()
    return episodes


@torch.no_grad()
def reliance(ckpt_path, pairs, seed=0):
    """How much a model's action chunk moves when touch, the camera, or the sampling noise is
    swapped, at the same step of two held-out episodes (tactile-blind expert rollouts on
    validation seeds). Mean L2 over the chunk's used action dimensions; touch is 0 for rgb."""
    import envs
    from eval import WAMPolicy
    from tasks import TASKS
    from train import load_checkpoint, model_from_checkpoint

    torch.set_num_threads(1)
    ckpt = load_checkpoint(ckpt_path)
    model = model_from_checkpoint(ckpt, "raw")
    task = ckpt["tasks"][0]
    episodes = held_out_episodes(task, 2 * pairs, model.cfg.image_size, 10_000)
    dims = [d for d in TASKS[task].action_dims if d < envs.ACTION_DIM]
    policy = WAMPolicy(model, TASKS[task].instruction)

    def chunk(frames, noise_seed):
        policy.reset(noise_seed)
        policy.obs = frames
        block, ctx = policy.context()
        noise = model.draw_noise(1, policy.generator, sampling=True)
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


def endings(ckpt_path, trials):
    """How a run's validation trials end (`eval.ending`: the hidden answer, peak force, last
    grip, where the TCP and the held object are), per trial."""
    from eval import VALIDATION_SEED_BASE, run_trials
    from train import load_checkpoint, model_from_checkpoint

    torch.set_num_threads(1)
    ckpt = load_checkpoint(ckpt_path)
    model = model_from_checkpoint(ckpt, "raw")
    return run_trials(ckpt["tasks"][0], "model", trials, False, model,
                      size=model.cfg.image_size, seed_base=VALIDATION_SEED_BASE)


def by_hidden(task, root=RESULTS_DIR, trials=EVAL_TRIALS, bins=3):
    """Where a task's runs succeed: each recorded run's evaluation successes by the hidden
    variables of the evaluation seeds, per category, or per quantile bin of the magnitude (a
    signed offset or tilt is as hard either way). A policy that reads touch should lose little
    where the hidden value is large; one that plays the average loses most there.
    The scripted expert and its touch-blind twin (`eval.py --policy blind`) are the first rows:
    where the blind one fails is where touch must tell. A run's touch ablations
    (`touch-ablation`), where measured, follow as "<variant>-s<seed> <ablation>"; swapped runs
    are also split, beside their observed twins, by how far the shown grasp's value is from
    the true one ("<variable> shown - true").
    {variable: {"bins": labels, "trials": per bin, "runs": {"<variant>-s<seed>": per bin}}}."""
    from eval import EVAL_SEED_BASE, SWAP_SEED_SHIFT, run_trials
    from tasks import make

    env, hidden = make(task), []
    for i in range(trials):
        env.reset(seed=EVAL_SEED_BASE + i)
        hidden.append(env.hidden())
    runs = {policy: [t["success"] for t in run_trials(task, policy, trials, False)]
            for policy in ("expert", "blind")}
    runs |= {f"{r['variant']}-s{r['seed']}": r["eval"][:trials] for r in load_records(root)
             if r["task"] == task and len(r["eval"]) >= trials}
    twins = {}  # each ablation's model with the observed touch
    ablations = load_touch_ablations(root, trials, keep=lambda r: r["task"] == task)
    for (_, variant), by_touch in ablations.items():
        for seed in by_touch["observed"]:
            for touch in TOUCH_ABLATIONS:
                ok = by_touch.get(touch, {}).get(seed)
                if ok is not None and len(ok) >= trials:
                    runs[f"{variant}-s{seed} {touch}"] = ok.tolist()
                    twins[f"{variant}-s{seed} {touch}"] = by_touch["observed"][seed].tolist()
    out, shown = {}, []
    swapped = {k: v for k, v in runs.items() if k.endswith(" swapped")}
    if swapped:  # the grasp each swapped trial was shown (eval.SWAP_SEED_SHIFT)
        for i in range(trials):
            env.reset(seed=EVAL_SEED_BASE + SWAP_SEED_SHIFT + i)
            shown.append(env.hidden())

    def split(name, x, rows):
        if x.dtype.kind == "b":  # whether a category was shown right
            group, labels = x.astype(int), [f"{name}: same", f"{name}: different"]
        elif x.dtype.kind in "iu":  # a category
            values = sorted(set(x.tolist()))
            group, labels = np.searchsorted(values, x), [f"{name} {v}" for v in values]
        else:
            edges = np.quantile(np.abs(x), np.arange(1, bins) / bins)
            group = np.digitize(np.abs(x), edges)
            bounds = [0.0, *edges.tolist(), float(np.abs(x).max())]
            labels = [f"|{name}| {lo:.4g}-{hi:.4g}" for lo, hi in zip(bounds, bounds[1:])]
        count = lambda ok: np.bincount(group, np.asarray(ok, float), len(labels)).astype(int)
        return {"bins": labels, "trials": np.bincount(group, minlength=len(labels)).tolist(),
                "runs": {run_: count(ok).tolist() for run_, ok in rows.items()}}

    for name in hidden[0]:
        x = np.array([h[name] for h in hidden])
        out[name] = split(name, x, runs)
        if swapped:  # does a swapped run fail as far as the grasp it was shown is wrong?
            y = np.array([h[name] for h in shown])
            wrong = (x != y) if x.dtype.kind in "iub" else x - y
            rows = {}
            for k, ok in swapped.items():
                rows |= {k.removesuffix(" swapped"): twins[k], k: ok}
            out[f"{name} shown - true"] = split(f"{name} shown - true", wrong, rows)
    return out


TOUCH_ABLATIONS = ("frozen", "swapped", "rest")  # eval.py --touch: what the model is shown


def ablation_path(task, variant, seed, touch, root=RESULTS_DIR):
    return os.path.join(root, "touch-ablation", f"{task}-{variant}-s{seed}-{touch}.json")


def ablation_list(text) -> list:
    """--ablations: a comma-separated subset of TOUCH_ABLATIONS, kept in their order."""
    asked = text.split(",")
    if set(asked) - set(TOUCH_ABLATIONS):
        raise argparse.ArgumentTypeError(f"expected some of {','.join(TOUCH_ABLATIONS)}, "
                                         f"got {text!r}")
    return [a for a in TOUCH_ABLATIONS if a in asked]


def touch_ablation(opts):
    """Does a touch run use touch in closed loop, and which touch? Each recorded touch run whose
    checkpoint is on disk is evaluated again on its evaluation seeds, shown as touch the
    episode's first frame at every step (frozen: the grasp, no later contact), another
    episode's first frame (swapped: a familiar grasp, not this one) or the resting gel (rest),
    as `eval.py --touch`. One JSON per run and ablation (skipped when written). Where every
    evaluation episode starts with nothing in contact, the first frame is the resting gel, so
    frozen and swapped show what rest shows and only rest is run. `opts.ablations` picks which
    of the three run elsewhere. A checkpoint retrained since its record (its folder's
    eval.json differs from the record's) is another draw: that evaluation is copied beside
    the new ablations as `<run>-observed.json`, and they name it, so that the report pairs
    them with it from the tracked results alone.
    Returns {(task, variant): {"observed" or ablation: {training seed: (trials,) bool}}}."""
    import envs
    import eval as evaluation
    from tasks import make

    tasks = opts.tasks.split(",") if opts.tasks else None
    chosen, at_rest = set(), {}
    for r in load_records(opts.results):
        if (r["variant"] == "rgb" or r["variant"] not in opts.variants.split(",")
                or r["seed"] not in opts.seeds or (tasks and r["task"] not in tasks)
                or not os.path.exists(r["ckpt"])):
            continue
        if r["task"] not in at_rest:
            env = make(r["task"])
            first = [env.reset(seed=evaluation.EVAL_SEED_BASE + i)[0]["tactile"]
                     for i in range(opts.trials)]
            at_rest[r["task"]] = all(np.array_equal(f, envs.resting_tactile(*f.shape[:2]))
                                     for f in first)
        own = os.path.join(os.path.dirname(r["ckpt"]), "eval.json")
        retrained = (os.path.exists(own)
                     and eval_successes(own)[:opts.trials] != r["eval"][:opts.trials])
        observed = ablation_path(r["task"], r["variant"], r["seed"], "observed", opts.results)
        tag = {"observed": os.path.relpath(observed, opts.results)}
        for touch in ("rest",) if at_rest[r["task"]] else opts.ablations:
            path = ablation_path(r["task"], r["variant"], r["seed"], touch, opts.results)
            if not os.path.exists(path):
                os.makedirs(os.path.dirname(path), exist_ok=True)
                evaluation.main(["--task", r["task"], "--ckpt", r["ckpt"], "--trials",
                                 str(opts.trials), "--touch", touch, "--no-video",
                                 "--workers", str(opts.workers), "--out", path])
                if retrained:
                    shutil.copyfile(own, observed)
                    with open(path) as f:
                        res = json.load(f) | tag
                    with open(path, "w") as f:
                        json.dump(res, f, indent=1)
        chosen.add((r["task"], r["variant"], r["seed"]))
    return load_touch_ablations(opts.results, opts.trials,
                                lambda r: (r["task"], r["variant"], r["seed"]) in chosen)


def load_touch_ablations(root=RESULTS_DIR, trials=EVAL_TRIALS, keep=lambda record: True):
    """The touch ablations measured under `root` for the records `keep` accepts, beside the
    evaluation of the model they ran on: the record's, or the file under `root` that they name
    (a retrained checkpoint's, `touch_ablation`), which must be there: {(task, variant):
    {"observed" or ablation: {seed: (trials,) bool}}}; an ablation not measured (frozen and
    swapped where episodes start at rest) is absent. Reads nothing outside `root`."""
    out = {}
    for r in filter(keep, load_records(root)):
        found = {t: ablation_path(r["task"], r["variant"], r["seed"], t, root)
                 for t in TOUCH_ABLATIONS}
        found = {t: path for t, path in found.items() if os.path.exists(path)}
        if not found:
            continue
        runs, named = out.setdefault((r["task"], r["variant"]), {}), set()
        for touch, path in found.items():
            with open(path) as f:
                named.add(json.load(f).get("observed"))
            runs.setdefault(touch, {})[r["seed"]] = np.array(eval_successes(path)[:trials])
        if len(named) > 1:
            raise ValueError(f"{', '.join(found.values())} ran on different models: {named}")
        (name,) = named
        if name is None:
            ok = r["eval"][:trials]
        elif os.path.exists(os.path.join(root, name)):
            ok = eval_successes(os.path.join(root, name))[:trials]
        else:
            raise FileNotFoundError(f"{os.path.join(root, name)}: the evaluation of the model "
                                    f"that {', '.join(found.values())} ran on is missing")
        runs.setdefault("observed", {})[r["seed"]] = np.array(ok)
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


ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip")
GRIP_EVENT = 0.5  # a quarter of the grip's normalised range (2): a closing or an opening


def grip_events(made, change, ok):
    """{closing, opening: {events, share_made}} over the elements `ok` whose label changes by
    more than GRIP_EVENT up or down; made: the share of each change the prediction makes."""
    out = {}
    for name, event in (("closing", ok & (change > GRIP_EVENT)),
                        ("opening", ok & (change < -GRIP_EVENT))):
        if event.any():
            out[name] = {"events": int(event.sum()),
                         "share_made": round(float(made[event].mean()), 3)}
    return out


OFFLINE_SEED = 4242  # collection seed of the held-out demos (train.py's default is 42)


def held_out_windows(ckpt_path, episodes):
    """(model with raw weights, its task, train.Windows of `episodes` expert demos collected
    with OFFLINE_SEED, normalised as the run's training data) for the offline diagnostics."""
    import train
    from train import load_checkpoint, model_from_checkpoint

    torch.set_num_threads(1)
    ckpt = load_checkpoint(ckpt_path)
    model, task = model_from_checkpoint(ckpt, "raw"), ckpt["tasks"][0]
    demos = train.demos(task, episodes, OFFLINE_SEED, model.cfg.image_size)
    return model, task, train.Windows(demos, model.cfg, ckpt["normalization"], model.cfg.text_len)


@torch.no_grad()
def proxy_floor(ckpt_path, episodes, every=3):
    """What the proxy loss can reach through the run's frozen VAE: Phi of the decoded *true*
    touch latents (predicted_proxy with the truth as x0_hat) against F*, each of Phi's numbers
    over its spread on these windows, on every `every`-th window of `episodes` held-out demos.
    floor: the SmoothL1 of a perfect latent prediction; zero: that of predicting Phi = 0;
    corr and std_ratio: decoded against true, per number [ux_L, uy_L, div_L, ux_R, uy_R, div_R]."""
    import proxy
    from train import proxy_spread

    model, _, data = held_out_windows(ckpt_path, episodes)
    cfg, b = model.cfg, data.batch(list(range(0, len(data), every)))
    zt = model.encode(b["tactile"], cfg.tactile_size)[0]
    f_star = model.touch_targets(b["tactile"], b["tactile_prev"])["tactile_proxy"]
    f = proxy.predicted_proxy(model.vae, zt, zt[:, :, 1:], cfg.blocks, cfg.latents_per_block)
    valid = b["frame_valid"][:, 1:].unflatten(1, (cfg.blocks, -1))
    spread = proxy_spread(f_star[valid])
    pairs = [torch.stack([f[valid][:, k], f_star[valid][:, k]]) for k in range(6)]
    return {"ckpt": ckpt_path, "held_out_demos": episodes, "windows": len(zt),
            "floor": round(proxy.proxy_loss(f / spread, f_star / spread, valid).item(), 4),
            "zero": round(proxy.proxy_loss(0 * f, f_star / spread, valid).item(), 4),
            "corr": [round(torch.corrcoef(p)[0, 1].item(), 3) for p in pairs],
            "std_ratio": [round((p[0].std() / p[1].std()).item(), 3) for p in pairs]}


@torch.no_grad()
def offline(ckpt_path, episodes, draws=4, touch="observed"):
    """Teacher-forced action fit on held-out demos: does the model predict the expert's labels
    where it is given the expert's own observations? Every window of `episodes` noise-injected
    expert demos (collected with OFFLINE_SEED), every block's context as the policy builds it,
    the mean of `draws` sampled chunks, its executed actions against the labels, per used dim:
      r2         R^2 of the actions (1 is perfect, 0 the labels' mean);
      r2_change  R^2 of the change from the previous step's label, which the state all but
                 shows (the grip, say): the part of the decision that persistence does not make.
      grip       where the grip label changes (|change| > GRIP_EVENT in normalised units),
                 per direction, the share of the change the prediction makes (1: all of it,
                 0: it repeats the previous grip, as a copycat policy does); elsewhere, the
                 share of steps where the prediction moves the grip that far on its own.
    A touch model that uses touch should beat rgb on the dims that touch decides; if it does
    here and not in closed loop, the gap is compounding error, not learning.
    Interventions (touch models):
      rest          every window shows the resting gel (the first frame of the first demo) in
                    place of the observed touch: what the model reads off contact;
      future-truth  at every Euler step the block's future touch is replaced by the demo's own
                    future, noised to the step's level (inpainting): does the action follow
                    the future touch it generates?
      future-held   the same with the block's last observed touch latent repeated: the future
                    in which nothing changes."""
    model, task, data = held_out_windows(ckpt_path, episodes)
    cfg = model.cfg
    rest = torch.from_numpy(np.moveaxis(data.episodes[0]["tactile"][0], -1, 0).copy())
    clamp, denoise = {}, model.denoise
    if touch.startswith("future"):
        sigmas = model.schedule.inference_sigmas(cfg.sample_steps).tolist()

        def clamped(layout, inputs, *args):
            if "clean_video" not in inputs:  # an Euler step's call (the past is cached)
                s = sigmas[clamp["step"] % cfg.sample_steps]
                z = clamp["future"]
                inputs = {**inputs, "tactile": (1 - s) * z + s * torch.randn(
                    z.shape, generator=g)}
                clamp["step"] += 1
            return denoise(layout, inputs, *args)

        model.denoise = clamped
    g, n, apb = torch.Generator().manual_seed(0), cfg.frames_per_block, cfg.actions_per_block
    rows = {"pred": [], "label": [], "prev": [], "valid": [], "has_prev": []}
    try:
        for lo in range(0, len(data), 64):
            b = data.batch(range(lo, min(lo + 64, len(data))))
            if touch == "rest":
                b["tactile"] = rest.expand_as(b["tactile"]).clone()
                b["tactile_prev"] = rest.expand_as(b["tactile_prev"]).clone()
            if touch.startswith("future"):
                zt, _ = model.encode(b["tactile"], cfg.tactile_size)  # (B, z, 1 + C L, h, w)
            for block in range(1, cfg.blocks + 1):
                past = 1 + (block - 1) * n
                obs = {"video": b["video"][:, :past], "tactile": b["tactile"][:, :past],
                       "tactile_prev": b["tactile_prev"], "state": b["state"][:, block - 1],
                       "text_tokens": b["text_tokens"]}
                if touch.startswith("future"):
                    lpb, last = cfg.latents_per_block, (block - 1) * cfg.latents_per_block
                    clamp["step"], clamp["future"] = 0, (
                        zt[:, :, last + 1:last + 1 + lpb] if touch == "future-truth"
                        else zt[:, :, last:last + 1].expand(-1, -1, lpb, -1, -1))
                chunk = torch.stack([model.sample(obs, block, generator=g)["action_normalized"]
                                     for _ in range(draws)]).mean(0)
                j = torch.arange(cfg.execute) + (block - 1) * apb  # executed actions' indices
                rows["pred"].append(chunk[:, :cfg.execute])
                rows["label"].append(b["action"][:, j])
                rows["prev"].append(b["action"][:, (j - 1).clamp(min=0)])
                rows["valid"].append(b["action_mask"][:, j])
                rows["has_prev"].append(b["action_mask"][:, (j - 1).clamp(min=0)]
                                        & (j > 0)[:, None])
    finally:
        model.denoise = denoise
    r = {k: torch.cat(v).flatten(0, 1).double() for k, v in rows.items()}
    fit = {"r2": {}, "r2_change": {}}
    for d, name in enumerate(ACTION_NAMES):
        for key, ok, base in (("r2", r["valid"][:, d] > 0, torch.zeros_like(r["prev"][:, d])),
                              ("r2_change", (r["valid"][:, d] * r["has_prev"][:, d]) > 0,
                               r["prev"][:, d])):
            y, p = r["label"][ok, d] - base[ok], r["pred"][ok, d] - base[ok]
            spread = (y - y.mean()).square().sum()
            if ok.sum() > 1 and spread > 0:  # else a dim the task does not use, or constant
                fit[key][name] = round(1 - float((p - y).square().sum() / spread), 4)
    gi = ACTION_NAMES.index("grip")
    ok = (r["valid"][:, gi] * r["has_prev"][:, gi]) > 0
    change, moved = r["label"][:, gi] - r["prev"][:, gi], r["pred"][:, gi] - r["prev"][:, gi]
    events = grip_events(moved / change, change, ok)
    if events:
        still = ok & (change.abs() <= GRIP_EVENT)
        fit["grip"] = {**events, "moves_on_its_own": round(
            float((moved[still].abs() > GRIP_EVENT).double().mean()), 4)}
    return {"task": task, "variant": cfg.variant, "ckpt": ckpt_path, "touch": touch,
            "windows": len(data), "episodes": episodes, "draws": draws, **fit}


@torch.no_grad()
def grip_by_noise(ckpt_path, episodes, sigmas=(0.95, 0.8, 0.6, 0.4, 0.2, 0.05), draws=4):
    """Where a grip change is decided, by noise level: the training loss's forward on every
    held-out window (as `offline`'s) whose labels close or open the grip (|change| >
    GRIP_EVENT), every block at one noise level sigma, the future video and touch noised from
    the truth at that level, as in training. Per sigma and direction, the share of the change
    that the predicted clean action x0-hat = x_s - sigma v-hat makes at the change (1: all, 0:
    it repeats the previous grip), the mean over `draws` noise draws. Near sigma = 1 the future
    frames are noise and the change must come from the context; near 0 the noised truth shows
    it (the pads lose contact), so a model can read it off the future it is denoising. Training
    weighs sigma near 1 least (FlowSchedule's weights)."""
    from tactile_wam import interpolate, predict_x0

    model, task, data = held_out_windows(ckpt_path, episodes)
    cfg, g = model.cfg, ACTION_NAMES.index("grip")
    picked = []
    for lo in range(0, len(data), 256):
        b = data.batch(range(lo, min(lo + 256, len(data))))
        a, m = b["action"][..., g], b["action_mask"][..., g]
        jump = (a[:, 1:] - a[:, :-1]) * (m[:, 1:] & m[:, :-1])
        has = (jump.abs() > GRIP_EVENT).any(1)
        picked += (lo + torch.nonzero(has).flatten()).tolist()
    if not picked:
        return {"task": task, "variant": cfg.variant, "ckpt": ckpt_path, "windows": 0}
    import tactile_wam

    seen, spy = [], tactile_wam.weighted_mse

    def capture(pred, target, weight, valid, blocks):
        if pred.ndim == 3:  # the actions (B, K, D_a); latents are 5-D
            seen.append(pred)
        return spy(pred, target, weight, valid, blocks)

    tactile_wam.weighted_mse, out = capture, {}
    gen = torch.Generator().manual_seed(0)
    levels = model.schedule.sigmas
    batches = [data.batch(picked[lo:lo + 64]) for lo in range(0, len(picked), 64)]
    try:
        for sigma in sigmas:
            level = int((levels - sigma).abs().argmin())
            made, changes, oks = [], [], []
            for b in batches:
                a = b["action"]
                prev, label, ok = a[:, :-1, g], a[:, 1:, g], (b["action_mask"][:, 1:, g]
                                                             & b["action_mask"][:, :-1, g])
                share = []
                for _ in range(draws):
                    noise = model.draw_noise(len(a), gen)
                    noise["level"].fill_(level)
                    seen.clear()
                    model.loss(b, noise=noise)
                    s = levels[level]
                    x0 = predict_x0(interpolate(a, noise["action"], s), seen[0], s)[:, 1:, g]
                    share.append((x0 - prev) / (label - prev).where(ok, torch.ones_like(prev)))
                made.append(torch.stack(share).mean(0).flatten())
                changes.append((label - prev).flatten())
                oks.append(ok.flatten())
            out[f"{float(levels[level]):.2f}"] = grip_events(
                torch.cat(made), torch.cat(changes), torch.cat(oks))
    finally:
        tactile_wam.weighted_mse = spy
    return {"task": task, "variant": cfg.variant, "ckpt": ckpt_path, "windows": len(picked),
            "episodes": episodes, "draws": draws, "by_sigma": out}


GROUP_NAMES = ("video", "tactile history", "future tactile", "action", "state")


@torch.no_grad()
def attention_mass(ckpt_path, episodes, windows=640):
    """Where the action queries look: per layer, the mean share of their self-attention weight
    (softmax of the scores plus the mask and bias, over all heads) on each key group, over the
    first `windows` training-style windows of the held-out demos that `offline` uses."""
    import attention as attn

    model, task, data = held_out_windows(ckpt_path, episodes)
    cfg, layout = model.cfg, model.layout
    queries, shares, attend = layout.group == attn.ACTION, [], attn.attend

    def spy(q, k, v, mask, backend="sdpa"):  # the loss's full-sequence self-attention
        w = torch.softmax(q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5 + mask, dim=-1)
        w = w[:, :, queries]  # (B, H, actions, N)
        shares.append(torch.stack([w[..., layout.group == g].sum(-1).mean()
                                   for g in range(len(GROUP_NAMES))]))
        return attend(q, k, v, mask, backend)

    attn.attend, g, n = spy, torch.Generator().manual_seed(0), min(windows, len(data))
    try:
        for lo in range(0, n, 64):
            model.loss(data.batch(range(lo, min(lo + 64, n))), generator=g)
    finally:
        attn.attend = attend
    per_layer = torch.stack(shares).unflatten(0, (-1, cfg.depth)).mean(0)  # (depth, groups)
    return {"task": task, "variant": cfg.variant, "ckpt": ckpt_path, "windows": n,
            "layers": [dict(zip(GROUP_NAMES, (round(x, 4) for x in row.tolist())))
                       for row in per_layer]}


# ----------------------------------------------------------------------------- agreement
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


@torch.no_grad()
def agreement(task, seed, windows=60, runs_dir="runs", suffix="",
              variants=("rgb", "naive", "videoclean", "full")):
    """Table 3: each variant's predicted future video against the rgb model's and against the
    ground truth, on the same held-out windows with the same noise. Returns per variant and
    reference {metric: (F,) mean by horizon} and, with naive among them, the relative MSE
    change of videoclean and full against naive with its bootstrap interval over windows."""
    from eval import WAMPolicy, plan_together
    from tasks import TASKS
    from train import load_checkpoint, model_from_checkpoint

    torch.set_num_threads(1)
    instruction = TASKS[task].instruction
    models = {v: model_from_checkpoint(load_checkpoint(
        os.path.join(runs_dir, run_name(task, v, seed, suffix), "ckpt.pt")), "raw")
        for v in variants}
    cfg = models["rgb"].cfg
    f = cfg.frames_per_block
    episodes = held_out_episodes(task, max(1, windows // 3), cfg.image_size, 20_000)
    starts = [(e, t) for e in episodes for t in (0, len(e) // 3, 2 * len(e) // 3)
              if t + f < len(e)][:windows]
    truth = np.stack([[e[t + 1 + j]["rgb"] for j in range(f)] for e, t in starts])
    pred = {}
    for v, model in models.items():
        frames = []
        for i, (e, t) in enumerate(starts):
            policy = WAMPolicy(model, instruction, decode=True)
            policy.reset(seed + i)  # the same noise for every variant: video noise comes first
            policy.obs = e[: t + 1]
            plan_together([policy])
            frames.append(policy.predicted[0][:f])
        pred[v] = np.stack(frames)
    scores = {(v, ref): frame_scores(pred[v], pred["rgb"] if ref == "rgb" else truth)
              for v in variants for ref in ("rgb", "truth") if (v, ref) != ("rgb", "rgb")}
    result = {"task": task, "seed": seed, "windows": len(starts), "horizons": f,
              "scores": {f"{v} vs {ref}": {k: x.mean(0).tolist() for k, x in sc.items()}
                         for (v, ref), sc in scores.items()}}
    rng = np.random.default_rng(0)
    idx = rng.integers(len(starts), size=(10_000, len(starts)))  # windows, resampled
    against_naive = [v for v in ("videoclean", "full") if v in variants and "naive" in variants]
    for v in against_naive:  # a partial ladder (--variants) compares what it has
        for ref in ("rgb", "truth"):
            for h, name in ((slice(None), "all"), (slice(-1, None), "longest")):
                base = scores["naive", ref]["mse"][:, h].mean(1)
                mine = scores[v, ref]["mse"][:, h].mean(1)
                rel = mine[idx].mean(1) / base[idx].mean(1) - 1
                result[f"{v} vs naive, MSE to {ref}, {name} horizons"] = {
                    "change": float(mine.mean() / base.mean() - 1),
                    "lo": float(np.percentile(rel, 2.5)), "hi": float(np.percentile(rel, 97.5))}
    return result


# ----------------------------------------------------------------------------- misalignment
def _rank(x):
    return np.argsort(np.argsort(x)).astype(float)


def correlations(x, y):
    """(Pearson, Spearman) of two 1-D arrays."""
    return float(np.corrcoef(x, y)[0, 1]), float(np.corrcoef(_rank(x), _rank(y))[0, 1])


def misalignment(tasks, pairs=5000, seed=42, episodes=200, out_dir=RESULTS_DIR):
    """Sec. 5's pixel-contact misalignment: over `pairs` consecutive frame pairs of demos
    (drawn evenly over the tasks), how RGB pixel change and ||Phi|| track the simulator's
    contact change (summed normal force, slip and shear change of both pads)."""
    import plots
    import train
    from eval import unit
    from proxy import phi

    rng = np.random.default_rng(seed)
    rows = []
    for k, task in enumerate(tasks):
        eps = train.demos(task, episodes, seed, (32, 64))
        cand = [(e, t) for e in eps for t in range(len(e["rgb"]) - 1)]
        share = pairs // len(tasks) + (k < pairs % len(tasks))  # all `pairs`, evenly
        for i in rng.permutation(len(cand))[:share]:
            e, t = cand[i]
            pixel = np.abs(e["rgb"][t + 1].astype(float) - e["rgb"][t]).mean() / 255
            f = phi(unit(e["tactile"][t]), unit(e["tactile"][t + 1])).norm().item()
            change = {k: e[k][t + 1] - e[k][t] for k in ("normal_force", "slip", "shear")}
            contact = {"normal force": np.abs(change["normal_force"]).sum(),
                       "slip": np.abs(change["slip"]).sum(),
                       "shear": np.linalg.norm(change["shear"], axis=-1).sum()}
            rows.append((task, pixel, f, contact))
    pixel = np.array([r[1] for r in rows])
    phis = np.array([r[2] for r in rows])
    result = {"pairs": len(rows), "tasks": list(tasks)}
    for key in rows[0][3]:
        c = np.array([r[3][key] for r in rows])
        result[key] = {"pixel": correlations(pixel, c), "phi": correlations(phis, c)}
    force = np.array([r[3]["normal force"] for r in rows])
    os.makedirs(out_dir, exist_ok=True)
    result["figure"] = os.path.join(out_dir, "misalignment.png")
    plots.misalignment_scatter(pixel, phis, force, [r[0] for r in rows], result["figure"])
    return result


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


def agreement_lines(a):
    """Markdown for one agreement record (Table 3)."""
    lines = ["", f"VideoClean agreement on `{a['task']}`, training seed {a['seed']}: predicted "
             f"future frames against the `rgb` model's and against the ground truth, "
             f"{a['windows']} held-out windows, the same noise for every model; horizons 1-"
             f"{a['horizons']} (control steps ahead).", "",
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


def misalignment_lines(m):
    lines = ["", f"Pixel-contact misalignment: {m['pairs']} consecutive frame pairs of demos "
             f"({', '.join(m['tasks'])}); correlation with the simulator's contact change "
             f"(Pearson / Spearman). Figure: `{m['figure']}`.", "",
             "| contact change | RGB pixel change | norm of Phi |", "|---|---|---|"]
    for key, c in m.items():
        if isinstance(c, dict):
            lines.append(f"| {key} | {c['pixel'][0]:.2f} / {c['pixel'][1]:.2f} | "
                         f"{c['phi'][0]:.2f} / {c['phi'][1]:.2f} |")
    return lines


def load_records(root=RESULTS_DIR):
    records, folder = [], os.path.join(root, "runs")
    for name in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if name.endswith(".json"):
            with open(os.path.join(folder, name)) as f:
                records.append(json.load(f))
    return records


def report(root=RESULTS_DIR, out="RESULTS.md"):
    """RESULTS.md and PNG figures from the finished records; returns the markdown."""
    import plots
    from plots import wilson
    from tasks import TASKS

    records = load_records(root)
    if not records:
        print(f"no finished runs under {root}/")
        return ""
    by = {}
    for r in records:
        by.setdefault((r["task"], r["variant"]), {})[r["seed"]] = np.array(r["eval"], bool)
    tasks = list(dict.fromkeys(r["task"] for r in records))
    variants = [v for v in VARIANT_ORDER if any(v == r["variant"] for r in records)]
    # The suite sums the needs_touch tasks with the whole ladder (the first tier's variants
    # that ran); the control task answers another question (does touch cost where the camera
    # suffices), so it keeps its own rows. A variant outside the ladder (force_only,
    # bias_only) gets a suite cell only where it ran on all.
    touch_tasks = [t for t in tasks if TASKS[t].needs_touch]
    shown = {t: t if t in touch_tasks else f"{t} (control)" for t in tasks}
    ladder = [v for v in TIERS[0] if v in variants]
    complete = [t for t in touch_tasks if all((t, v) in by for v in ladder)]
    lines = ["# Results: the paper's ablations at tiny scale",
             "",
             f"Written by `python reproduce.py report` from {len(records)} finished runs under "
             f"`{root}/`. Success on {len(records[0]['eval'])} evaluation seeds per run (95 % "
             f"Wilson interval over all trials of a cell); `n` counts training seeds. The suite "
             f"row sums the tasks that need touch where {', '.join(ladder)} have each "
             f"finished a run: {', '.join(complete) or 'none yet'}; a control task is left "
             f"out of it.",
             "", "| task | " + " | ".join(variants) + " |",
             "|---|" + "---|" * len(variants)]
    rows = []
    for task in tasks + ["suite"]:
        cells = []
        for v in variants:
            if task == "suite":  # over the tasks with the whole ladder (`complete`)
                if not complete or not all((t, v) in by for t in complete):
                    cells.append("-")
                    continue
                runs = [x for t in complete for x in by[(t, v)].values()]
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
        lines.append(f"| {'**suite**' if task == 'suite' else shown[task]} | " + " | ".join(cells)
                     + " |")
    lines += ["", "Paired differences of success rate (bootstrap over training seeds and "
              "evaluation seeds, 10,000 resamples; a task enters only where both variants "
              "finished the same training seeds):", "",
              "| difference | task | diff | 95 % interval | seeds x trials |",
              "|---|---|---|---|---|"]
    def difference(a, b, label, res):
        if res:
            lines.append(f"| {a} - {b} | {label} | {100 * res['diff']:+.1f} pp | "
                         f"{100 * res['lo']:+.1f} to {100 * res['hi']:+.1f} | "
                         f"{res['seeds']} x {res['trials']} |")

    for a, b in PAIRS:
        paired = {t: set(by.get((t, a), {})) & set(by.get((t, b), {})) for t in tasks}
        for task in tasks:
            difference(a, b, shown[task],
                       paired_bootstrap(by.get((task, a), {}), by.get((task, b), {})))
        # The suite pairs training seeds across the tasks that need touch: every task at the
        # seeds all share, and, where some task has fewer seeds, also those that have all.
        common = [t for t in touch_tasks if paired[t]]
        every = set().union(*(paired[t] for t in touch_tasks))
        for group in dict.fromkeys((tuple(common), tuple(t for t in common
                                                         if paired[t] == every))):
            if len(group) < 2:
                continue
            seeds = set.intersection(*(paired[t] for t in group))
            res = paired_bootstrap(
                {s: np.concatenate([by[(t, a)][s] for t in group]) for s in seeds},
                {s: np.concatenate([by[(t, b)][s] for t in group]) for s in seeds})
            label = "suite" if group == tuple(common) else f"suite: {', '.join(group)}"
            difference(a, b, label, res)
    lines += ["", "Touch reliance: mean L2 change of the action chunk when the tactile stream, "
              "the camera stream or the sampling noise is swapped (same step, two held-out "
              "episodes); averaged over training seeds.", "",
              "| task | variant | touch | camera | noise | touch / camera | touch / noise |",
              "|---|---|---|---|---|---|---|"]
    for task in tasks:
        for v in variants:
            rel = [r["reliance"] for r in records if (r["task"], r["variant"]) == (task, v)]
            if rel:
                m = {k: np.mean([x[k] for x in rel]) for k in ("touch", "camera", "noise")}
                lines.append(f"| {shown[task]} | {v} | {m['touch']:.3f} | {m['camera']:.3f} | "
                             f"{m['noise']:.3f} | {m['touch'] / max(m['camera'], 1e-9):.2f} | "
                             f"{m['touch'] / max(m['noise'], 1e-9):.2f} |")
    for name in sorted(os.listdir(root)):
        if name.startswith("agreement-"):
            with open(os.path.join(root, name)) as f:
                lines += agreement_lines(json.load(f))
    ablations = load_touch_ablations(root)
    if ablations:
        lines += ["", "Closed-loop touch ablations (`reproduce.py touch-ablation`): each touch "
                  "run evaluated again on its evaluation seeds, shown as touch the episode's "
                  "first frame (frozen), another episode's first frame (swapped) or the resting "
                  "gel (rest) at every step; successes, and the paired difference from the "
                  "observed touch with its 95 % interval.", ""] + touch_ablation_lines(ablations)
    if os.path.exists(os.path.join(root, "misalignment.json")):
        with open(os.path.join(root, "misalignment.json")) as f:
            lines += misalignment_lines(json.load(f))
    lines += ["", "Runs: successes on the evaluation seeds and on the validation seeds (for "
              "choices only), and the commit of the code that made the record ('+dirty': with "
              "uncommitted changes; '-': a record from before records named one).", "",
              "| task | variant | seed | evaluation | validation | commit |",
              "|---|---|---|---|---|---|"]
    lines += [f"| {shown[r['task']]} | {r['variant']} | {r['seed']} | "
              f"{sum(r['eval'])}/{len(r['eval'])} | "
              f"{sum(r['validation'])}/{len(r['validation'])} | {r.get('commit', '-')} |"
              for r in records] + [""]
    fig = os.path.join(root, "success.png")
    plots.results_bars(rows, fig, "success on evaluation seeds (95 % Wilson)")
    rel = os.path.relpath(fig, os.path.dirname(out) or ".")
    lines += [f"![success per task and variant]({rel})", ""]
    text = "\n".join(lines)
    with open(out, "w") as f:
        f.write(text)
    print(f"wrote {out} and {fig}")
    return text


def options(argv=None):
    """The parsed command line, with the CI mode's and a schedule under test's settings."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("command", nargs="?", default="sweep",
                   choices=("sweep", "report", "reliance", "misalignment", "agreement",
                            "endings", "offline", "attention", "grip-by-noise", "by-hidden",
                            "touch-ablation", "proxy-floor"))
    p.add_argument("--tasks", help="comma-separated (default: every needs_touch task, then the "
                   "control task)")
    p.add_argument("--variants", default=",".join(VARIANT_ORDER),
                   help="no_videoclean comes last of all (the issue's 'if the budget allows')")
    p.add_argument("--seeds", type=lambda s: [int(x) for x in s.split(",")], default=SEEDS)
    p.add_argument("--workers", type=int, default=2, help="runs side by side, a thread each")
    p.add_argument("--budget-min", type=float, default=120,
                   help="start no run after this many minutes (0: no limit); the whole plan "
                        "takes about 20 hours of this machine, so a session sweeps a part")
    p.add_argument("--trials", type=int, default=EVAL_TRIALS)
    p.add_argument("--val-trials", type=int, default=VAL_TRIALS)
    p.add_argument("--pairs", type=int, default=RELIANCE_PAIRS, help="reliance: episode pairs")
    p.add_argument("--frame-pairs", type=int, default=5000, help="misalignment: frame pairs")
    p.add_argument("--windows", type=int, default=60, help="agreement: held-out windows")
    p.add_argument("--results", default=RESULTS_DIR)
    p.add_argument("--report-to", default="RESULTS.md")
    p.add_argument("--small", action="store_true", help="a task, two variants, a few steps")
    p.add_argument("--ckpt", help="reliance, endings, offline, attention, proxy-floor: the "
                   "checkpoint")
    p.add_argument("--out", help="reliance, endings, offline, attention, proxy-floor, "
                   "by-hidden: the JSON to write")
    p.add_argument("--episodes", type=int, default=30,
                   help="offline, attention, proxy-floor: held-out demos")
    p.add_argument("--touch", choices=("observed", "rest", "future-truth", "future-held"),
                   default="observed", help="offline: the observed touch, or an intervention")
    p.add_argument("--ablations", default=",".join(TOUCH_ABLATIONS),
                   type=ablation_list,
                   help="touch-ablation: which of " + ", ".join(TOUCH_ABLATIONS) + " to run")
    p.add_argument("--steps", type=int, help="train this many steps, not the preset's 6000: a "
                   "recipe under test, with its own runs/rep-*-steps<n> and results/steps-<n>/")
    opts = p.parse_args(argv)
    if opts.small and opts.steps:  # --small brings its own 3 steps and folders
        p.error("--small excludes --steps: --small trains 3 steps into runs/rep-*-small")
    opts.train_args, opts.demo_episodes, opts.suffix = [], 200, ""
    names, folders = [], []  # kept apart: the preset's records never mix with another recipe's
    if opts.steps:
        opts.train_args += ["--steps", str(opts.steps)]
        names += [f"steps{opts.steps}"]
        folders += [f"steps-{opts.steps}"]
    if names:
        opts.suffix = "-" + "-".join(names)
        if opts.results == RESULTS_DIR:
            opts.results = os.path.join(RESULTS_DIR, "-".join(folders))
        if opts.report_to == "RESULTS.md":
            opts.report_to = os.path.join(opts.results, "RESULTS.md")
    if opts.small:
        opts.tasks = opts.tasks or "peg"
        opts.variants, opts.seeds, opts.workers = "rgb,full", [42], 1
        opts.trials, opts.val_trials, opts.pairs = 2, 1, 1
        opts.windows, opts.frame_pairs, opts.demo_episodes = 3, 40, 4
        opts.train_args = ["--steps", "3", "--episodes", "4", "--vae-steps", "2",
                           "--ckpt-every", "3", "--log-every", "1"]
        opts.suffix = "-small"
    return opts


def main(argv=None):
    opts = options(argv)
    if opts.command == "reliance":
        res = reliance(opts.ckpt, opts.pairs)
        with open(opts.out, "w") as f:
            json.dump(res, f)
        print(res)
    elif opts.command == "endings":
        rows = endings(opts.ckpt, opts.val_trials)
        for r in rows:
            print(" ".join(f"{k} {v}" for k, v in r.items()))
        if opts.out:
            with open(opts.out, "w") as f:
                json.dump(rows, f, indent=1)
    elif opts.command in ("offline", "attention", "grip-by-noise", "proxy-floor"):
        res = (offline(opts.ckpt, opts.episodes, touch=opts.touch) if opts.command == "offline"
               else attention_mass(opts.ckpt, opts.episodes) if opts.command == "attention"
               else proxy_floor(opts.ckpt, opts.episodes) if opts.command == "proxy-floor"
               else grip_by_noise(opts.ckpt, opts.episodes))
        if opts.out:
            os.makedirs(os.path.dirname(opts.out) or ".", exist_ok=True)
            with open(opts.out, "w") as f:
                json.dump(res, f, indent=1)
        print(json.dumps(res))
    elif opts.command == "by-hidden":
        res = {task: by_hidden(task, opts.results, opts.trials)
               for task in (opts.tasks or "peg").split(",")}
        for task, variables in res.items():
            for name, v in variables.items():
                print(f"{task}: evaluation successes by {name}, of " +
                      " / ".join(map(str, v["trials"])) + " trials: " + " / ".join(v["bins"]))
                rows, seeds = dict(v["runs"]), {}
                for run_, counts in v["runs"].items():
                    seeds.setdefault(re.sub(r"-s\d+", "", run_), []).append(counts)
                rows |= {f"{k} (all seeds)": np.sum(c, 0).tolist() for k, c in seeds.items()
                         if len(c) > 1}
                for run_, counts in rows.items():
                    print(f"  {run_:24s} " + " ".join(f"{c:3d}" for c in counts) +
                          f"  = {sum(counts)}")
        if opts.out:
            with open(opts.out, "w") as f:
                json.dump(res, f, indent=1)
    elif opts.command == "touch-ablation":
        res = touch_ablation(opts)
        text = "\n".join(touch_ablation_lines(res))
        print(text)
        if opts.out:
            with open(opts.out, "w") as f:
                f.write(text + "\n")
    elif opts.command == "misalignment":
        from tasks import TASKS

        tasks = opts.tasks.split(",") if opts.tasks else list(TASKS)
        res = misalignment(tasks, opts.frame_pairs)
        os.makedirs(opts.results, exist_ok=True)
        with open(os.path.join(opts.results, "misalignment.json"), "w") as f:
            json.dump(res, f, indent=1)
        print(json.dumps(res, indent=1))
    elif opts.command == "agreement":
        os.makedirs(opts.results, exist_ok=True)
        for task in (opts.tasks or "peg").split(","):
            for seed in opts.seeds:
                res = agreement(task, seed, opts.windows, suffix=opts.suffix)
                with open(os.path.join(opts.results, f"agreement-{task}-s{seed}.json"), "w") as f:
                    json.dump(res, f, indent=1)
                print(json.dumps({k: v for k, v in res.items() if k != "scores"}, indent=1))
    elif opts.command == "report":
        report(opts.results, opts.report_to)
    else:
        sweep(opts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
