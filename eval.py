"""Evaluate a policy on a task with a fixed trial count and fixed seeds: success k/N.

    python eval.py --task peg                    # newest checkpoint trained on peg, 50 trials
    python eval.py --task peg --policy expert    # reference rows: expert, blind, random
    python eval.py --task peg --dim --trials 20 --ckpt runs/peg-full-tiny/ckpt.pt

The model policy predicts a block (video, touch, action chunk), executes the chunk (or its first
--execute actions) and replans, with the clean past of its window as context (paper Sec. 5).
Writes a JSON of per-trial outcomes next to the checkpoint, and of the first trial an MP4 (real
above predicted), its frame of peak contact force as a PNG and its contact timeline.

The file reads in the order of `main`: the checkpoint, the policy, the trials, the video. How
the trials run side by side comes last: in one worker process per core, their envs in lockstep
with one batched model call per replanning step; every trial ends as it would alone.
"""

import argparse
import glob
import json
import os
import sys
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

import cli
import plots
from proxy import phi
from tactile_wam import normalize
from data import tokenize
from train import DEFAULT_WEIGHTS, RUN_DIR, load_checkpoint, model_from_checkpoint

TOUCH_INPUTS = ("observed", "frozen", "swapped", "rest")  # what the model is shown (--touch)
EVAL_SEED_BASE = 7_000_000  # trial i resets with seed EVAL_SEED_BASE + i; demos never use these
VALIDATION_SEED_BASE = 8_000_000  # for choices such as EMA or raw weights, never the eval seeds
SWAP_SEED_SHIFT = 500_000  # touch="swapped": trial i shows the first touch of seed + this + i
REFERENCE_SIZE = (32, 64)  # camera and touch pixels of the reference policies' envs


def main(argv=None):
    args, model, ckpt_path = setup(argv)
    if args.policy == "model" and model is None:
        print(f"no checkpoint trained on {args.task!r} under {RUN_DIR}/: run\n"
              f"    python train.py --tiny --tasks {args.task}\n"
              f"or pass --ckpt PATH (or --policy expert|blind|random)", file=sys.stderr)
        return 1
    # Batched calls of a few trials are overhead-bound: a process per core beats threads.
    torch.set_num_threads(1)
    seed_base = VALIDATION_SEED_BASE if args.validation else EVAL_SEED_BASE

    # The checkpoint's model (the reference policies read the simulator instead).
    out_dir, size, name = RUN_DIR, REFERENCE_SIZE, args.policy
    if model is not None:
        out_dir, size, name = os.path.dirname(ckpt_path), model.cfg.image_size, args.weights
    suffix = (f"{args.task}-{name}{'-dim' if args.dim else ''}"
              f"{f'-x{args.execute}' if args.execute else ''}"
              f"{f'-noise{args.noise_scale:g}' if args.noise_scale != 1 else ''}"
              f"{f'-touch-{args.touch}' if args.touch != 'observed' else ''}"
              f"{'-val' if args.validation else ''}")
    video = None if args.no_video else os.path.join(out_dir, f"rollout-{suffix}.mp4")
    os.makedirs(out_dir, exist_ok=True)

    # N trials, each with its policy built for its seed; the first one filmed (the MP4).
    results = run_trials(args.task, args.policy, args.trials, args.dim, model, args.execute,
                         args.steps, video, size, seed_base, args.parallel, args.noise_scale,
                         args.workers, args.touch)

    # k/N with its Wilson interval, and the JSON of every trial.
    k, n = sum(r["success"] for r in results), len(results)
    lo, hi = plots.wilson(k, n)
    line = f"{args.task}: {k}/{n} ({100 * k / n:.0f}%, 95% CI {100 * lo:.0f}-{100 * hi:.0f}%)"
    print(line)
    out = args.out or os.path.join(out_dir, f"eval-{suffix}.json")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        execute = (args.execute or model.cfg.execute) if model else None
        json.dump({"task": args.task, "policy": args.policy, "dim": args.dim, "summary": line,
                   "execute": execute, "validation": args.validation,
                   "noise_scale": args.noise_scale, "touch": args.touch,
                   "successes": k, "trials": n, "ckpt": args.ckpt, "results": results}, f,
                  indent=1)
    print(f"wrote {out}" + (f" and {video}" if video else ""))
    return 0


def parser() -> argparse.ArgumentParser:
    """eval.py's flags, each value checked as it is parsed (cli.py)."""
    from tasks import TASKS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="peg", type=cli.one_of(TASKS, "task"))
    p.add_argument("--policy", default="model", choices=["model", "expert", "blind", "random"],
                   help="blind: the expert with nominal values for what only touch reveals")
    p.add_argument("--ckpt", type=cli.existing_path,
                   help="default: the newest runs/*/ckpt.pt trained on --task")
    p.add_argument("--trials", type=cli.positive_int, default=50)
    p.add_argument("--dim", action="store_true", help="dim light and camera noise")
    p.add_argument("--execute", type=cli.positive_int,
                   help="actions executed per chunk before replanning (default: the preset's)")
    p.add_argument("--steps", type=cli.positive_int,
                   help="Euler steps per block (default: the preset's)")
    p.add_argument("--noise-scale", type=cli.number(float, 0), default=1.0,
                   help="times the sampler's initial noise (0: deterministic); 1 won on the "
                        "validation seeds (README)")
    p.add_argument("--weights", default=DEFAULT_WEIGHTS, choices=["raw", "ema"],
                   help="raw weights or their EMA; raw won on the validation seeds (README)")
    p.add_argument("--out", help="JSON path (default: beside the checkpoint, or runs/)")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--parallel", type=cli.positive_int, default=50,
                   help="environments run in lockstep, one batched model call per step, "
                        "shared by the workers (at least one each); every trial's outcome is "
                        "the same at any value")
    p.add_argument("--workers", type=cli.positive_int, default=len(os.sched_getaffinity(0)),
                   help="processes of one thread each, the trials dealt out between them "
                        "(default: one per core); outcomes are the same at any value")
    p.add_argument("--touch", default="observed", choices=TOUCH_INPUTS,
                   help="what the model is shown as touch (a test-time ablation): frozen at "
                        "the episode's first frame, another episode's first frame, or the "
                        "resting gel")
    p.add_argument("--validation", action="store_true",
                   help=f"seeds {VALIDATION_SEED_BASE} + i instead of the evaluation seeds")
    return p


def setup(argv=None) -> tuple:
    """The flags and the model they ask for, checked before any trial runs: (args, model,
    checkpoint path), model and path None for a reference policy or where no checkpoint was
    found. A bad value or a checkpoint that cannot be used is answered as argparse answers a
    bad flag: usage, one line, exit status 2."""
    p = parser()
    args = p.parse_args(argv)
    if args.touch != "observed" and args.policy != "model":
        p.error(f"argument --touch: {args.touch} ablates a model's input; --policy "
                f"{args.policy} reads the simulator, not touch images")
    path = (args.ckpt or newest_checkpoint(args.task)) if args.policy == "model" else None
    if path is None:
        return args, None, None
    seeds = [(VALIDATION_SEED_BASE if args.validation else EVAL_SEED_BASE) + i
             for i in range(args.trials)]
    try:
        model = load_model(path, args.task, args.weights, seeds)
    except ValueError as err:  # truncated, of another task, or trained on these seeds
        cli.refuse(p, err)
    chunk = model.cfg.actions_per_block
    if args.execute and args.execute > chunk:
        p.error(f"argument --execute: expected an integer in [1, {chunk}] (the actions per "
                f"chunk of {path}), got {args.execute}")
    return args, model, path

# ----------------------------------------------------------------------------- checkpoint


def newest_checkpoint(task: str) -> str | None:
    """The most recently written runs/*/ckpt.pt that was trained on `task` (a run stopped
    before its first checkpoint has none, and is not one)."""
    found = []
    for path in glob.glob(os.path.join(RUN_DIR, "*", "ckpt.pt")):
        cfg_path = os.path.join(os.path.dirname(path), "config.json")
        try:
            with open(cfg_path) as f:
                tasks = json.load(f)["args"]["tasks"].split(",")
        except (OSError, KeyError, ValueError):
            continue
        if task in tasks:
            found.append((os.path.getmtime(path), path))
    return max(found)[1] if found else None


def load_model(path: str, task: str, weights: str, seeds: list):
    """The model of checkpoint `path` with its raw or EMA weights. A checkpoint trained on
    another task, or on any of the evaluation `seeds`, fails before any trial runs."""
    ckpt = load_checkpoint(path)
    tasks = ckpt.get("tasks", [])
    if task not in tasks:
        raise ValueError(f"checkpoint {path} was trained on {tasks}, not on {task!r}: pass "
                         f"--task one of {tasks}, or a --ckpt trained on {task!r} "
                         f"(python train.py --tiny --tasks {task})")
    overlap = set(ckpt.get("train_seeds", [])) & set(seeds)
    if overlap:
        raise ValueError(f"evaluation seeds {sorted(overlap)} were used for training")
    model = model_from_checkpoint(ckpt, weights)
    print(f"checkpoint {path} (step {ckpt['step']}, variant {model.cfg.variant}, "
          f"{weights} weights)")
    return model

# ----------------------------------------------------------------------------- policy


def unit(img: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float64 in [0, 1], as Phi takes frames."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(img, -1, -3))).double() / 255


def chw(img: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 1, 3, H, W)."""
    return torch.from_numpy(np.ascontiguousarray(np.moveaxis(img, -1, 0)))[None, None]


class WAMPolicy:
    """Closed-loop Tactile-WAM policy: predict a block, execute a prefix of its chunk, replan.

    Each plan conditions on a window that ends at the current frame and holds as much clean
    past as training windows give: up to C - 1 blocks of 4 L frames, one frame every `stride`
    control steps (paper Sec. 5; ManiFeel executes 8 of 24 actions, then replans). Training
    windows start at every step, so each such context is one the model was trained on.

    `touch` is what the model is shown as touch, a test-time ablation: "observed"; "frozen",
    the episode's first touch at every step (what the grasp shows, none of the contacts that
    follow); "swapped", another episode's first touch at every step (a grasp as familiar, but
    not this one); "rest", the resting gel at every step (no touch at all).
    """

    def __init__(self, model, instruction: str, execute: int | None = None,
                 steps: int | None = None, decode: bool = False,
                 noise_scale: float = 1.0, touch: str = "observed"):
        if touch not in TOUCH_INPUTS:
            raise ValueError(f"touch must be one of {TOUCH_INPUTS}, got {touch!r}")
        cfg = model.cfg
        self.model, self.cfg = model, cfg
        self.k = cfg.actions_per_block
        self.execute = execute or cfg.execute
        if not 1 <= self.execute <= self.k:
            raise ValueError(f"execute must be in 1..{self.k} (actions per chunk), "
                             f"got {self.execute}")
        self.span = cfg.stride * cfg.frames_per_block  # control steps per block
        self.steps, self.decode = steps, decode
        self.noise_scale = noise_scale  # times the initial noise; 0 integrates from the mean
        self.touch = touch
        self.text = tokenize([instruction], cfg.text_len)

    def reset(self, seed: int, held_touch: np.ndarray | None = None):
        """A new trial; `held_touch` is the frame that touch="swapped" shows at every step."""
        if (self.touch == "swapped") != (held_touch is not None):
            raise ValueError('held_touch is the frame that touch="swapped" shows, and only it')
        self.obs, self.queue, self.planned_at = [], [], 0
        self.generator = torch.Generator().manual_seed(seed)
        self.predicted = None  # decoded (rgb, tactile) frames of the current block, for videos
        self.bias = 0.0  # the touch bias b of the current block
        self.phi_pred = None  # Phi of the decoded predicted touch, one row per control step
        self.held_touch = held_touch

    def __call__(self, obs: dict) -> np.ndarray:
        """One trial alone: observe, replan when the queue is empty, act."""
        self.observe(obs)
        if self.needs_plan():
            plan_together([self])
        return self.act()

    def observe(self, obs: dict):
        if self.touch == "rest" and self.held_touch is None:
            import envs

            self.held_touch = envs.resting_tactile(*obs["tactile"].shape[:2])
        elif self.touch == "frozen" and self.held_touch is None:
            self.held_touch = obs["tactile"]
        if self.touch != "observed":
            obs = {**obs, "tactile": self.held_touch}
        self.obs.append(obs)

    def needs_plan(self) -> bool:
        return not self.queue

    def act(self) -> np.ndarray:
        return self.queue.pop(0)

    def context(self) -> tuple:
        """(block, model inputs) for a window that ends at the newest observation."""
        cfg, now = self.cfg, len(self.obs) - 1
        past = min(cfg.blocks - 1, now // self.span)  # whole blocks of clean past
        start = now - past * self.span
        window = self.obs[start : now + 1 : self.cfg.stride]
        prev = self.obs[max(start - self.span, 0)]
        m = self.model
        return past + 1, {
            "video": torch.cat([chw(o["rgb"]) for o in window], dim=1),
            "tactile": torch.cat([chw(o["tactile"]) for o in window], dim=1),
            "tactile_prev": chw(prev["tactile"])[:, 0],
            "state": normalize(torch.from_numpy(self.obs[-1]["state"]).float()[None],
                               m.state_q01, m.state_q99),
            "text_tokens": self.text,
        }

    def take(self, out: dict, row: int, ctx: dict):
        """Queue the first `execute` actions of row `row` of a (batched) sample() output."""
        actions = out["action"][row, : self.execute, :7].clamp(-1, 1).numpy()
        self.queue = list(actions.astype(np.float32))
        self.planned_at, self.bias = len(self.obs) - 1, float(out["bias"][row])
        if self.decode:
            self.predicted = self._decode(ctx, {k: None if v is None else v[row : row + 1]
                                                for k, v in out.items()})

    def prediction(self) -> tuple:
        """(decoded predicted (rgb, tactile) frames, Phi-hat) of the newest step, each None
        where it was not decoded or predicted."""
        since = len(self.obs) - 1 - self.planned_at
        frames = (None if self.predicted is None else
                  tuple(None if p is None else p[min(since, len(p) - 1)] for p in self.predicted))
        return frames, None if self.phi_pred is None else self.phi_pred[since]

    @torch.no_grad()
    def _decode(self, ctx, out) -> list:
        """The predicted block decoded to frames: [(rgb, tactile) uint8 (H, W, 3)] per step."""
        m, cfg, frames = self.model, self.cfg, []
        for key, size in (("video", cfg.image_size), ("tactile", cfg.tactile_size)):
            if out[key] is None:
                frames.append(None)
                continue
            past, n = m.encode(ctx[key], size)[0], cfg.frames_per_block
            # The decoded anchor (the last observed frame), then the block's n predicted frames.
            dec = m.vae.decode(torch.cat([past, out[key]], dim=2))[0, :, -n - 1 :]
            img = ((dec.clamp(-1, 1) + 1) * 127.5).round().byte().permute(1, 2, 3, 0).numpy()
            frames.append(img)
        if out["tactile"] is not None:
            # Phi-hat of each predicted frame against the decoded one before, as eq:predicted_proxy
            # has it; against the observed anchor, the first step measured the decoder's error.
            touch = unit(frames[1])  # (1 + n, 3, H, W)
            self.phi_pred = np.repeat(phi(touch[:-1], touch[1:]).numpy(), self.cfg.stride, axis=0)
        return [None if f is None else np.repeat(f[1:], self.cfg.stride, axis=0) for f in frames]


class StepPolicy:
    """An expert or random policy behind the face the lockstep loop uses (observe, act)."""

    def __init__(self, fn):
        self.fn, self.action = fn, None

    def observe(self, obs: dict):
        self.action = self.fn(obs)

    def needs_plan(self) -> bool:
        return False

    def act(self) -> np.ndarray:
        return self.action


def random_policy(seed: int):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1, 1, 7).astype(np.float32)


@dataclass
class Trials:
    """What every trial of one evaluation shares; the worker processes are sent it."""

    task: str
    policy: str  # "model", or a reference policy: "expert", "blind" or "random"
    dim: bool  # dim light and camera noise
    model: object  # the TactileWAM of policy "model"
    execute: int | None
    steps: int | None
    film: bool  # record trial 0 for its video and contact timeline
    size: tuple  # camera and touch pixels (H, W)
    seed_base: int
    noise_scale: float
    touch: str  # one of TOUCH_INPUTS

    def policy_for(self, env, i: int, donor=None):
        """Trial i's policy, reset for its seed, after `env` was reset for it; `donor` is the
        env whose first touch touch="swapped" shows."""
        seed = self.seed_base + i
        if self.policy == "random":
            return StepPolicy(random_policy(seed))
        if self.policy != "model":
            import envs

            return StepPolicy(envs.expert_policy(env, blind=self.policy == "blind"))
        act = WAMPolicy(self.model, env.instruction, self.execute, self.steps,
                        noise_scale=self.noise_scale, touch=self.touch)
        other = (donor.reset(seed=seed + SWAP_SEED_SHIFT)[0]["tactile"]
                 if self.touch == "swapped" else None)
        act.reset(seed, other)
        act.decode = self.film and i == 0
        return act

# ----------------------------------------------------------------------------- trials


def run_trials(task: str, policy: str, trials: int, dim: bool, model=None, execute=None,
               steps=None, video_path=None, size=REFERENCE_SIZE, seed_base=EVAL_SEED_BASE,
               parallel: int = 50, noise_scale: float = 1.0, workers: int = 1,
               touch: str = "observed") -> list:
    """Run `trials` episodes on seeds seed_base + i; returns per-trial outcome dicts. With a
    `video_path`, trial 0 is filmed (`write_film`).

    `parallel` environments run in lockstep; at each control step every model trial that must
    replan joins one batched model call. A finished trial's environment takes the next seed.
    Each trial keeps its own seed and noise whatever `parallel` is, and a batched call gives
    each row bit for bit what it gives alone (`plan_together`), so every
    trial's outcome, forces and end pose equal those of running the trials one at a time
    (tested; 20 of 20 trained `lift` trials identical in every field).

    `workers` > 1 deals the trials out (trial i to worker i mod workers) to that many processes
    of one torch thread each, which share `parallel` between them: the envs step on every core
    while the model plans, and the outcomes stay those of one process (tested).
    """
    spec = Trials(task, policy, dim, model, execute, steps, video_path is not None, size,
                  seed_base, noise_scale, touch)
    workers = max(1, min(workers, trials))
    with tqdm(total=trials, desc=f"eval {task} {policy}", leave=False) as bar:
        if workers == 1:
            results, records, frames = lockstep(spec, list(range(trials)), parallel,
                                                done=bar.update)
        else:
            results, records, frames = in_processes(spec, workers, trials, parallel, bar)
    if records:
        write_film(frames, records, video_path, f"{task}: {policy}, seed {seed_base}")
    return [results[i] for i in range(trials)]


def ending(env, action: np.ndarray) -> dict:
    """How a trial ended, which its success hides: the hidden answer, the peak pad force, the
    last grip command, and where the TCP and the held object are (a box held over the right bin
    and never let go; one grip for every mass)."""
    return {**env.hidden(), "peak_force_n": round(float(env.peak_force), 2),
            "last_grip": round(float(action[6]), 2), "tcp": np.round(env.tcp(), 3).tolist(),
            "obj": np.round(env.data.body(env.task.held_body).xpos, 3).tolist()}


def contact_record(t: int, info: dict, prev_obs: dict, obs: dict, phi_pred=None,
                   bias=None) -> dict:
    """One control step for plots.contact_timeline; phi_obs is Phi of the last two frames."""
    return {"t": t, "normal_force": info["normal_force"], "slip": info["slip"],
            "phi_obs": phi(unit(prev_obs["tactile"]), unit(obs["tactile"])).numpy(),
            "phi_pred": phi_pred, "bias": bias}

# ----------------------------------------------------------------------------- video


def write_film(frames: list, records: list, video_path: str, title: str):
    """The filmed trial: the MP4 of every step (`tile`), its frame of peak summed pad force
    (where touch matters most) as `-frame.png`, and its contact timeline as `-contact.png`.

    frames: per step before its action, (real rgb, real touch, predicted or None), each image
    (H, W, 3) uint8; records: contact_record per step t = 0..T (frames cover t < T).
    """
    import cv2

    import envs

    tiles = [tile(*frame) for frame in frames]
    writer = cv2.VideoWriter(video_path, cv2.VideoWriter_fourcc(*"mp4v"), envs.CONTROL_HZ,
                             tiles[0].shape[1::-1])
    for frame in tiles:
        writer.write(frame)
    writer.release()
    peak = int(np.argmax([np.sum(r["normal_force"]) for r in records[: len(tiles)]]))
    cv2.imwrite(video_path.replace(".mp4", "-frame.png"), tiles[peak])
    plots.contact_timeline(records, video_path.replace(".mp4", "-contact.png"), title)


def tile(rgb: np.ndarray, tactile: np.ndarray, predicted: tuple | None,
         scale: int = 4) -> np.ndarray:
    """One BGR video frame: real RGB and touch on top, the model's predicted ones below (black
    where a stream is not predicted)."""
    import cv2

    def up(img):
        return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)

    real = np.concatenate([up(rgb), up(tactile)], axis=1)
    rows = [real]
    if predicted is not None:
        pred = [np.zeros_like(r) if p is None else p for p, r in zip(predicted, (rgb, tactile))]
        rows.append(np.concatenate([up(pred[0]), up(pred[1])], axis=1))
    frame = np.concatenate(rows, axis=0)
    for i, label in enumerate(["real: rgb | touch", "predicted: rgb | touch"][: len(rows)]):
        cv2.putText(frame, label, (4, 12 + i * real.shape[0]), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)

# ----------------------------------------------------------------------------- parallel trials


PLAN_ROWS = 16  # below 16 rows the CPU's GEMM takes kernels that round otherwise


def plan_together(policies: list):
    """One batched model call per window length for every policy that must replan.

    A trial plans exactly as it would alone, whichever trials share its call: it draws its
    noise from its own generator; a call of fewer than PLAN_ROWS rows is padded with copies of
    its first row, so every matrix product has at least 16 rows; and oneDNN is off, whose
    convolutions block by batch size (ATen's compute each sample on its own).
    """
    groups = {}
    for policy in policies:
        block, ctx = policy.context()
        groups.setdefault(block, []).append((policy, ctx))
    for block, members in groups.items():
        first = members[0][0]
        ctxs = [c for _, c in members]
        noises = [first.model.noise(1, generator=p.generator) for p, _ in members]
        pad = PLAN_ROWS - len(members)
        ctxs, noises = ctxs + ctxs[:1] * pad, noises + noises[:1] * pad
        ctx = {k: torch.cat([c[k] for c in ctxs]) for k in ctxs[0]}
        noise = {k: first.noise_scale * torch.cat([n[k] for n in noises]) for k in noises[0]}
        onednn, torch.backends.mkldnn.enabled = torch.backends.mkldnn.enabled, False
        try:
            out = first.model.sample(ctx, block, steps=first.steps,
                                     noise=noise)
        finally:
            torch.backends.mkldnn.enabled = onednn
        for row, (policy, c) in enumerate(members):
            policy.take(out, row, c)


def in_processes(spec: Trials, workers: int, trials: int, parallel: int, bar,
                 stall_s: float = 600) -> tuple:
    """`lockstep` over shards of the trials in `workers` processes (each keeps at least one
    env). They are forked, unless this process already holds GL (a context's threads do not
    survive a fork; `envs.Views` is checked, a `mujoco.Renderer` of the caller's is not) or
    CUDA, then spawned. A worker that fails, dies or reports nothing for `stall_s` raises."""
    import multiprocessing
    import time
    from queue import Empty

    import envs

    held = envs.Views._gl is not None or torch.cuda.is_initialized()
    ctx = multiprocessing.get_context("spawn" if held else "fork")
    messages = ctx.Queue()
    share = -(-parallel // workers)
    procs = [ctx.Process(target=shard, daemon=True,
                         args=(messages, w, spec, list(range(w, trials, workers)), share))
             for w in range(workers)]
    results, records, frames, reported, heard = {}, [], [], set(), time.monotonic()
    try:
        for proc in procs:
            proc.start()
        while len(reported) < workers:
            try:
                kind, w, payload = messages.get(timeout=5)
            except Empty:
                lost = {w for w, p in enumerate(procs) if p.exitcode is not None} - reported
                if lost:
                    raise RuntimeError(f"evaluation worker {min(lost)} exited without its "
                                       f"results; see its output above")
                if time.monotonic() - heard > stall_s:
                    raise RuntimeError(f"no evaluation worker reported for {stall_s:.0f} s")
                continue
            heard = time.monotonic()
            if kind == "error":
                raise RuntimeError(f"evaluation worker {w} failed:\n{payload}")
            if kind == "done":
                bar.update()
            else:
                results.update(payload[0])
                records += payload[1]  # only the worker of trial 0 films
                frames += payload[2]
                reported.add(w)
    finally:
        for proc in procs:
            if proc.pid is None:
                continue  # never started
            if proc.is_alive() and len(reported) < workers:
                proc.terminate()
            proc.join()
    return results, records, frames


def shard(messages, w: int, spec: Trials, indices: list, parallel: int):
    """Worker `w`: its trials in lockstep on one thread, reported through `messages`."""
    import cv2

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        out = lockstep(spec, indices, parallel, done=lambda: messages.put(("done", w, None)))
    except BaseException:
        import traceback

        messages.put(("error", w, traceback.format_exc()))
        raise
    messages.put(("result", w, out))


def lockstep(spec: Trials, indices: list, parallel: int, done) -> tuple:
    """The trials `indices` in `parallel` envs stepped side by side (see run_trials): returns
    ({i: outcome}, contact records, frames), the last two of trial 0 when it is among them and
    `spec.film` (see write_film), else empty."""
    from tasks import make

    size = spec.size
    slots = [make(spec.task, dim=spec.dim, rgb_size=size, tactile_size=size)
             for _ in range(max(1, min(parallel, len(indices))))]
    donor = (make(spec.task, rgb_size=size, tactile_size=size)
             if spec.touch == "swapped" else None)
    results, records, frames = {}, [], []
    queue, active = list(indices), []

    def start(env):
        i = queue.pop(0)
        obs, info = env.reset(seed=spec.seed_base + i)
        act = spec.policy_for(env, i, donor)
        if i == 0 and spec.film:
            records.append(contact_record(0, info, obs, obs))
        return {"i": i, "env": env, "policy": act, "obs": obs, "t": 0}

    for env in slots:
        if queue:
            active.append(start(env))
    while active:
        for trial in active:
            trial["policy"].observe(trial["obs"])
        plan_together([tr["policy"] for tr in active if tr["policy"].needs_plan()])
        for trial in list(active):
            act, obs = trial["policy"], trial["obs"]
            wam = act if isinstance(act, WAMPolicy) else None
            filmed = trial["i"] == 0 and spec.film
            if filmed:
                predicted, phi_pred = wam.prediction() if wam else (None, None)
                frames.append((obs["rgb"].copy(), obs["tactile"].copy(), predicted))
            action = act.act()
            obs, _, terminated, truncated, info = trial["env"].step(action)
            trial["t"] += 1
            if filmed:
                records.append(contact_record(trial["t"], info, trial["obs"], obs, phi_pred,
                                              wam.bias if wam else None))
            trial["obs"] = obs
            if terminated or truncated:
                results[trial["i"]] = {"seed": spec.seed_base + trial["i"],
                                       "success": bool(info["success"]), "steps": trial["t"],
                                       **ending(trial["env"], action)}
                done()
                active.remove(trial)
                if queue:
                    active.append(start(trial["env"]))
    for env in slots + [donor] * (donor is not None):
        env.close()
    return results, records, frames


if __name__ == "__main__":
    sys.exit(main())
