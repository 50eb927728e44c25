"""Figures as PNGs: training losses, a rollout's contact timeline, success rates with their
Wilson intervals (`wilson`, which eval.py and reproduce.py print too), the attention mask.

    python plots.py mask [--preset tiny] [--variant full] [--out results/attention-mask-tiny.png]

Each function draws on its own matplotlib Figure with the Agg canvas (no display, no pyplot
state shared between calls), writes the PNG and returns the Figure, so callers and tests can
read its axes.
"""

import argparse
import math
import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

import cli

LOSS_TERMS = ("loss", "video", "tactile", "action", "proxy")  # keys of train.py's log rows
PAD_COLOURS = {"left": "tab:red", "right": "tab:blue"}


def wilson(k: int, n: int, z: float = 1.96) -> tuple:
    """95 % Wilson score interval of a success rate k / n."""
    if n == 0:
        return 0.0, 0.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _figure(size_px: tuple, dpi: int, rows: int = 1) -> Figure:
    fig = Figure(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    fig.subplots(rows, 1, sharex=True, squeeze=False)
    return fig


def to_rgb(fig: Figure) -> np.ndarray:
    """The figure as drawn by Agg: (H, W, 3) uint8."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def loss_curves(history: list, path: str, terms=LOSS_TERMS) -> Figure:
    """One line per loss term over the training step, log y (terms span decades)."""
    fig = _figure((800, 480), 100)
    ax = fig.axes[0]
    for term in terms:
        rows = [r for r in history if term in r and r[term] > 0]  # log scale: drop zeros
        if rows:
            ax.plot([r["step"] for r in rows], [r[term] for r in rows], label=term, lw=1.2)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (log scale)")
    ax.set_title(f"training losses, step {history[-1]['step'] if history else 0}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best")
    fig.savefig(path)
    return fig


def _column(records: list, key: str, width: int) -> np.ndarray:
    """records[i][key] stacked to (T, width), NaN where it is None (gaps in the lines)."""
    return np.array([np.full(width, np.nan) if r.get(key) is None
                     else np.asarray(r[key], dtype=float).reshape(width) for r in records])


def contact_timeline(records: list, path: str, title: str = "", size_px=(900, 760),
                     dpi: int = 100) -> Figure:
    """Four panels over control steps: normal force and slip of both pads, ||Phi|| observed and
    predicted, and the touch bias.

    records: one dict per control step with t (int), normal_force (2,) N, slip (2,) m/s,
    phi_obs (6,) or None, phi_pred (6,) or None, bias (float) or None. A panel whose values are
    all None says so instead of drawing nothing.
    """
    fig = _figure(size_px, dpi, rows=4)
    ax_force, ax_slip, ax_phi, ax_bias = fig.axes
    t = np.array([r["t"] for r in records])
    for ax, key, label in ((ax_force, "normal_force", "normal force [N]"),
                           (ax_slip, "slip", "slip [m/s]")):
        values = _column(records, key, 2)
        for k, (pad, colour) in enumerate(PAD_COLOURS.items()):
            ax.plot(t, values[:, k], color=colour, label=f"{pad} pad", lw=1.2)
        ax.set_ylabel(label)
        ax.legend(loc="upper right")
    for key, label, style in (("phi_obs", "observed", "-"), ("phi_pred", "predicted", "--")):
        phi = _column(records, key, 6)
        if np.isfinite(phi).any():
            ax_phi.plot(t, np.linalg.norm(phi, axis=1), style, marker=".", label=label, lw=1.2)
    ax_phi.set_ylabel("||Phi||")
    if ax_phi.lines:
        ax_phi.legend(loc="upper right")
    bias = _column(records, "bias", 1)[:, 0]
    if np.isfinite(bias).any():
        ax_bias.plot(t, bias, color="tab:green", marker=".", lw=1.2)
    ax_bias.set_ylabel("touch bias")
    for ax in (ax_phi, ax_bias):
        if not ax.lines:
            ax.text(0.5, 0.5, "not recorded for this policy", transform=ax.transAxes,
                    ha="center", va="center", color="grey")
    for ax in fig.axes:
        ax.grid(True, alpha=0.3)
    ax_bias.set_xlabel("control step")
    ax_bias.xaxis.set_major_locator(MaxNLocator(integer=True))
    if len(t):
        ax_bias.set_xlim(t.min(), max(t.max(), t.min() + 1))
    fig.suptitle(title)
    fig.savefig(path)
    return fig


def results_bars(rows: list, path: str, title: str = "") -> Figure:
    """Success rates as bars with 95 % Wilson intervals; bars coloured by rows' optional group.

    rows: [{"label": str, "successes": int, "trials": int, "group": str (optional)}].
    """
    rates = np.array([r["successes"] / r["trials"] for r in rows])
    bounds = np.array([wilson(r["successes"], r["trials"]) for r in rows]).reshape(-1, 2)
    groups = list(dict.fromkeys(r.get("group") for r in rows))
    colours = {g: f"C{i}" for i, g in enumerate(groups)}
    fig = _figure((max(480, 70 * len(rows) + 160), 480), 100)
    ax = fig.axes[0]
    x = np.arange(len(rows))
    bars = ax.bar(x, rates, color=[colours[r.get("group")] for r in rows],
                  yerr=[rates - bounds[:, 0], bounds[:, 1] - rates], capsize=4)
    for bar, r in zip(bars, rows):
        ax.annotate(f"{r['successes']}/{r['trials']}", (bar.get_x() + bar.get_width() / 2, 0),
                    xytext=(0, 3), textcoords="offset points", ha="center", fontsize=8)
    ax.set_xticks(x, [r["label"] for r in rows], rotation=30, ha="right")
    ax.set_ylim(0, 1)
    ax.set_ylabel("success rate (95 % Wilson interval)")
    ax.set_title(title)
    ax.grid(True, axis="y", alpha=0.3)
    if groups != [None]:
        ax.legend(handles=[Patch(color=colours[g], label=str(g)) for g in groups])
    fig.savefig(path)
    return fig


def misalignment_scatter(pixel, phi, force, tasks, path: str) -> Figure:
    """Pixel change and ||Phi|| against the change of the pads' summed normal force, one dot
    per frame pair, coloured by task."""
    fig = Figure(figsize=(10, 4.4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    names = list(dict.fromkeys(tasks))
    for ax, y, label in zip(axes, (pixel, phi), ("RGB pixel change (mean |dI|)", "||Phi||")):
        for i, name in enumerate(names):
            keep = np.array([t == name for t in tasks])
            ax.scatter(force[keep], y[keep], s=4, alpha=0.4, color=f"C{i}", label=name)
        ax.set_xscale("symlog", linthresh=1e-2)
        ax.set_xlabel("normal-force change |dN|, both pads (N)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    axes[0].legend(markerscale=3, fontsize=8)
    fig.savefig(path)
    return fig


def attention_cells(model) -> dict:
    """What `attention_mask` draws of a TactileWAM's training sequence (`model.layout`).

    allowed: (N, N) bool, True where query row q may read key column k (`model.allowed`);
    biased: (N, N) bool, where the touch-aware bias b_c is added to the logits
    (eq:biased_attention): the cells that attention.logit_mask changes for b = 1, none where
    the variant has no bias; block: (N,) each token's block; runs: [(label, slice)], the token
    groups in sequence order, "clean" / "noisy" for a group that has both copies.
    """
    import torch

    import attention as attn

    layout = model.layout
    allowed = model.allowed.cpu().numpy()
    biased = np.zeros_like(allowed)
    if model.cfg.parts.touch_bias:
        plain = attn.logit_mask(layout, model.allowed.cpu())
        with_bias = attn.logit_mask(layout, model.allowed.cpu(), torch.ones(1, model.cfg.blocks))
        biased = (with_bias != plain)[0, 0].numpy()
    clean = {g for g, c, _ in layout.runs if c}
    both = clean & {g for g, c, _ in layout.runs if not c}
    runs = [(("clean " if c else "noisy ") * (g in both) + attn.GROUP_NAMES[g], s)
            for g, c, s in layout.runs]
    return {"allowed": allowed, "biased": biased, "block": layout.block.numpy(), "runs": runs}


def attention_mask(cells: dict, path: str, title: str = "", size_px=(760, 760),
                   dpi: int = 100) -> Figure:
    """The allowed-matrix of `attention_cells`, query rows against key columns: cells that may
    be read grey, those the touch bias is also added to orange; solid lines between token
    groups, dotted ones between blocks inside a group; each group labelled with its blocks."""
    allowed, biased, block = cells["allowed"], cells["biased"], cells["block"]
    fig = _figure(size_px, dpi)
    ax = fig.axes[0]
    colours = ("white", "0.55", "tab:orange")  # masked, may read, may read with the bias
    ax.imshow(np.where(biased, 2, allowed.astype(int)), cmap=ListedColormap(colours), vmin=0,
              vmax=2, interpolation="nearest")
    starts = {s.start for _, s in cells["runs"]}
    for i in range(1, len(block)):
        if i in starts or block[i] != block[i - 1]:
            style = dict(color="k", lw=1.2) if i in starts else dict(color="0.3", lw=0.6, ls=":")
            ax.axhline(i - 0.5, **style)
            ax.axvline(i - 0.5, **style)
    centres, labels = [], []
    for label, s in cells["runs"]:
        first, last = block[s.start], block[s.stop - 1]
        blocks = f"block {first}" if first == last else f"blocks {first}-{last}"
        centres.append((s.start + s.stop - 1) / 2)
        labels.append(f"{label}, {blocks} ({s.stop - s.start})")
    ax.set_yticks(centres, labels, fontsize=8)
    ax.set_xticks(centres, labels, fontsize=8, rotation=90)
    ax.set_ylabel("query (tokens per group)")
    ax.set_xlabel("key (tokens per group)")
    fig.legend(handles=[Patch(facecolor=c, edgecolor="0.3", label=label) for c, label in
                        zip(colours, ("masked", "may read", "may read, touch bias b_c added"))],
               loc="outside lower center", ncols=3, fontsize=8)
    ax.set_title(title)
    fig.savefig(path)
    return fig


def main(argv=None) -> str:
    import torch

    from tactile_wam import PRESETS, VARIANTS, Config, TactileWAM

    p = argparse.ArgumentParser(description="Figures drawn from the code alone, no run needed.")
    figures = p.add_subparsers(dest="figure", required=True)
    mask = figures.add_parser("mask", help="a preset's attention mask: token groups labelled, "
                              "the cells of the touch-aware bias marked")
    mask.add_argument("--preset", default="tiny", type=cli.one_of(PRESETS, "preset"))
    mask.add_argument("--variant", default="full", type=cli.one_of(VARIANTS, "variant"))
    mask.add_argument("--out", help="default: results/attention-mask-<preset>[-<variant>].png")
    args = p.parse_args(argv)

    with torch.device("meta"):  # the weights stay unallocated; the mask and layout are real
        model = TactileWAM(Config.preset(args.preset, variant=args.variant))
    variant = "" if args.variant == "full" else f"-{args.variant}"
    out = args.out or os.path.join("results", f"attention-mask-{args.preset}{variant}.png")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    attention_mask(attention_cells(model), out, f"attention mask: {args.preset} preset, variant "
                   f"{args.variant}, {len(model.layout)} tokens")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
