"""The report's PNGs (matplotlib, Agg): recall@K curves, per-class recall, the alpha sweep."""

from __future__ import annotations

from pathlib import Path

STAGE_STYLE = {"coarse": dict(color="#7f7f7f", ls="--"), "rescored": dict(color="#9467bd", ls="-."),
               "reranked": dict(color="#1f77b4", ls="-")}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def recall_curves(ks: list[int], curves: dict[str, dict[str, list[float]]], path: str | Path, title: str = "") -> Path:
    """Recall@K over K, one panel per protocol, one line per stage (coarse dashed, reranked solid)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 3.8), squeeze=False)
    for ax, (protocol, stages) in zip(axes[0], curves.items()):
        for stage, values in stages.items():
            ax.plot(ks, values, marker="o", ms=2.5, label=stage, **STAGE_STYLE.get(stage, {}))
        ax.set_xlabel("K")
        ax.set_ylabel("recall@K (%)")
        ax.set_title(f"{title} [{protocol}]".strip())
        ax.set_xlim(min(ks), max(ks))
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def per_class_bars(per_class: dict[str, dict[str, dict[str, float]]], metric: str, path: str | Path, title: str = "") -> Path:
    """Grouped bars: ``metric`` (e.g. ``R@5``) of each class, coarse beside reranked."""
    import numpy as np

    plt = _pyplot()
    classes = sorted(per_class)
    stages = [s for s in ("coarse", "rescored", "reranked") if any(s in per_class[c] for c in classes)]
    x = np.arange(len(classes))
    width = 0.8 / max(1, len(stages))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.42 * len(classes) + 2), 3.8))
    for i, stage in enumerate(stages):
        values = [per_class[c].get(stage, {}).get(metric, 0.0) for c in classes]
        ax.bar(x + (i - (len(stages) - 1) / 2) * width, values, width, label=stage,
               color=STAGE_STYLE.get(stage, {}).get("color"))
    ax.set_xticks(x, classes, rotation=60, ha="right", fontsize=8)
    ax.set_ylabel(f"{metric} (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def alpha_sweep(sweep, path: str | Path, title: str = "", chosen: float | None = None) -> Path:
    """The sweep's own plot (``SweepResult.plot``), with the alpha in use marked when given."""
    plt = _pyplot()
    table = sweep.table
    fig, axes = plt.subplots(1, len(table), figsize=(5.2 * len(table), 3.8), squeeze=False)
    for ax, (protocol, values) in zip(axes[0], table.items()):
        for key, series in values.items():
            line, = ax.plot(sweep.alphas, series, marker="o", ms=2.5, label=f"reranked {key}")
            if key in sweep.coarse.get(protocol, {}):
                ax.axhline(sweep.coarse[protocol][key], color=line.get_color(), ls=":", lw=1)
        if chosen is not None:
            ax.axvline(chosen, color="#d62728", lw=1, label=f"alpha in use ({chosen:g})")
        ax.set_xlabel("alpha (weight of the coarse score)")
        ax.set_ylabel("recall (%)")
        ax.set_title(f"{title} [{protocol}]  dotted: coarse".strip())
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
