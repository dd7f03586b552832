"""Every PNG cgrs draws (matplotlib, Agg): recall@K curves, per-class recall, the alpha sweep, recall under
corruption. Functions take the result objects; the pipeline package imports no matplotlib."""

from __future__ import annotations

from pathlib import Path

import numpy as np

STAGE_STYLE = {"coarse": dict(color="#7f7f7f", ls="--"), "rescored": dict(color="#9467bd", ls="-."),
               "reranked": dict(color="#1f77b4", ls="-")}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return Path(path)


def _grouped_bars(ax, labels: list[str], series: dict[str, list[float]], colours: bool = True, **ticks) -> None:
    """One group of bars per label, one bar per series (a stage) side by side, stage colours with ``colours``."""
    width = 0.8 / max(1, len(series))
    for i, (stage, values) in enumerate(series.items()):
        ax.bar(np.arange(len(labels)) + (i - (len(series) - 1) / 2) * width, values, width, label=stage,
               color=STAGE_STYLE.get(stage, {}).get("color") if colours else None)
    ax.set_xticks(np.arange(len(labels)), labels, **ticks)


def recall_curves(ks: list[int], curves: dict[str, dict[str, list[float]]], path: str | Path, title: str = "") -> Path:
    """Recall@K over K (integer ticks), one panel per protocol, one line per stage (coarse dashed, reranked solid)."""
    from matplotlib.ticker import MaxNLocator

    fig, axes = _pyplot().subplots(1, len(curves), figsize=(5.2 * len(curves), 3.8), squeeze=False)
    for ax, (protocol, stages) in zip(axes[0], curves.items()):
        for stage, values in stages.items():
            ax.plot(ks, values, marker="o", ms=2.5, label=stage, **STAGE_STYLE.get(stage, {}))
        ax.set(xlabel="K", ylabel="recall@K (%)", title=f"{title} [{protocol}]".strip(), xlim=(min(ks), max(ks)), ylim=(0, 100))
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)


def per_class_bars(per_class: dict[str, dict[str, dict[str, float]]], metric: str, path: str | Path, title: str = "") -> Path:
    """Grouped bars: ``metric`` (e.g. ``R@5``) of each class, coarse beside reranked; the legend above the axes."""
    classes = sorted(per_class)
    stages = [s for s in ("coarse", "rescored", "reranked") if any(s in per_class[c] for c in classes)]
    fig, ax = _pyplot().subplots(figsize=(max(6.0, 0.42 * len(classes) + 2), 3.8))
    _grouped_bars(ax, classes, {s: [per_class[c].get(s, {}).get(metric, 0.0) for c in classes] for s in stages},
                  rotation=60, ha="right", fontsize=8)
    ax.set(ylabel=f"{metric} (%)", ylim=(0, 100))
    ax.set_title(title, loc="left", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=len(stages), loc="lower right", bbox_to_anchor=(1, 1), frameon=False)
    return _save(fig, path)


def alpha_sweep(sweep, path: str | Path, title: str = "", chosen: float | None = None) -> Path:
    """Reranked recall over alpha of a ``SweepResult`` (dotted: coarse), with the alpha in use marked when given."""
    table = sweep.table
    fig, axes = _pyplot().subplots(1, len(table), figsize=(5.2 * len(table), 3.8), squeeze=False)
    for ax, (protocol, values) in zip(axes[0], table.items()):
        for key, series in values.items():
            line, = ax.plot(sweep.alphas, series, marker="o", ms=2.5, label=f"reranked {key}")
            if key in sweep.coarse.get(protocol, {}):
                ax.axhline(sweep.coarse[protocol][key], color=line.get_color(), ls=":", lw=1)
        if chosen is not None:
            ax.axvline(chosen, color="#d62728", lw=1, label=f"alpha in use ({chosen:g})")
        ax.set(xlabel="alpha (weight of the coarse score)", ylabel="recall (%)", title=f"{title} [{protocol}]  dotted: coarse".strip())
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def robustness(report, path: str | Path, protocol: str | None = None, title: str = "") -> Path:
    """A ``RobustnessReport``. Top: R@K over severity, one panel per K (solid: the last stage, reranked;
    dashed: coarse). Bottom: the mean relative drop of each corruption (over its severities), stage by stage."""
    plt = _pyplot()
    protocol = protocol or report.protocols[0]
    stages = report.stages(protocol)
    first, last = stages[0], stages[-1]
    names = list(dict.fromkeys(c.name for c in report.corrupted))
    colours = plt.get_cmap("tab10")
    fig = plt.figure(figsize=(4.6 * len(report.ks), 8))
    grid = fig.add_gridspec(2, len(report.ks))
    for column, k in enumerate(report.ks):
        ax = fig.add_subplot(grid[0, column])
        for i, name in enumerate(names):
            picks = sorted((c for c in report.corrupted if c.name == name), key=lambda c: c.severity)
            xs = [0] + [c.severity for c in picks]
            for stage, style in ((last, "-"), (first, "--")):
                ys = [report.clean[protocol][stage][k]] + [report.corrupted[c][protocol][stage][k] for c in picks]
                ax.plot(xs, ys, style, marker="o", ms=3, color=colours(i % 10),
                        label=name if stage == last else None, lw=1.5 if stage == last else 1)
        ax.set(xlabel="severity (0 = clean)", ylabel=f"R@{k} (%)")
        ax.set_title(f"{title} [{protocol}] R@{k}: solid {last}, dashed {first}", fontsize=9)
        ax.grid(alpha=0.3)
        if column == len(report.ks) - 1:
            ax.legend(fontsize=7, loc="best")
    bars = fig.add_subplot(grid[1, :])
    _grouped_bars(bars, names, {s: [report.drop(protocol, s, [c for c in report.corrupted if c.name == n]) for n in names]
                                for s in stages}, colours=False, fontsize=8)
    bars.set_ylabel("mean relative drop from clean (%)")
    bars.set_title(f"[{protocol}] relative drop per corruption, mean over severities and K "
                   f"(all: {', '.join(f'{s} {report.drop(protocol, s):.1f}%' for s in stages)})", fontsize=9)
    bars.axhline(0, color="black", lw=0.8)
    bars.grid(axis="y", alpha=0.3)
    bars.legend(fontsize=8)
    _save(fig, path)
    from PIL import Image

    with Image.open(path) as image:  # a palette PNG: a quarter of the bytes, the same picture to the eye
        palette = image.convert("RGB").quantize(colors=256)
    palette.save(path, optimize=True)
    return Path(path)
