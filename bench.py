"""Speed of the model on this machine: prints medians and ratios, asserts nothing.

    python bench.py                # tiny: train step (fp32, bf16), policy call with/without cache
    python bench.py --repeats 50

Figures for the whole default run (wall time, peak memory) come from timing the run itself:
    /usr/bin/time -v python train.py --tiny     # 'Maximum resident set size'
"""

import argparse
import statistics
import time

import torch

from tactile_wam import Config, TactileWAM, count_parameters, example_batch


def median_ms(fn, repeats: int, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--batch-size", type=int, default=8)
    args = p.parse_args()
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


if __name__ == "__main__":
    main()
