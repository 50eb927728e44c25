"""Figures as PNGs: training losses, a rollout's contact timeline, success rates with intervals.

Each function draws on its own matplotlib Figure with the Agg canvas (no display, no pyplot
state shared between calls), writes the PNG and returns the Figure, so callers and tests can
read its axes.
"""

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

LOSS_TERMS = ("loss", "video", "tactile", "action", "proxy")  # keys of train.py's log rows
PAD_COLOURS = {"left": "tab:red", "right": "tab:blue"}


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
    from eval import wilson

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
