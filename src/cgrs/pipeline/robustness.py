"""Retrieval under corrupted gallery images: coarse and caption-reranked recall per corruption and severity.

Each corrupted gallery (``cgrs.data.corrupt``) has its own image files and so its own content keys:
the pipeline embeds and captions the corrupted images as new images (its stores keep clean and
corrupted apart, and a rerun reuses both). The question answered: does caption reranking make text
retrieval more or less robust than the coarse stage alone? The measure is the relative drop from
clean, ``(clean - corrupted) / clean``, averaged over K and over the corruptions and severities.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..data.corrupt import Corruption, corrupt_dataset
from ..data.dataset import Dataset
from ..metrics import DEFAULT_KS
from .core import Pipeline
from .evaluate import evaluate

ProgressFactory = Callable[[str, int], Callable[[int], None]]
Recalls = dict[str, dict[str, dict[int, float]]]   # protocol -> stage -> K -> percent


def _no_progress(_label: str, _total: int) -> Callable[[int], None]:
    return lambda _n: None


def relative_drop(clean: dict[int, float], corrupted: dict[int, float]) -> float:
    """Mean over K of ``(clean - corrupted) / clean`` in percent (K where clean is 0 are left out)."""
    drops = [(clean[k] - corrupted[k]) / clean[k] for k in clean if clean[k] > 0 and k in corrupted]
    return 100.0 * float(np.mean(drops)) if drops else float("nan")


@dataclass
class RobustnessReport:
    """Text-to-image recall of every stage on the clean gallery and on each corrupted one."""

    dataset: str
    ks: tuple[int, ...]
    clean: Recalls
    corrupted: dict[Corruption, Recalls]
    queries: int = 0
    images: int = 0
    config: dict = field(default_factory=dict)

    @property
    def protocols(self) -> list[str]:
        return list(self.clean)

    def stages(self, protocol: str) -> list[str]:
        return list(self.clean[protocol])

    def drop(self, protocol: str, stage: str, corruptions: Sequence[Corruption] | None = None) -> float:
        """Mean relative drop from clean (percent) of one stage, over ``corruptions`` (default: all run)."""
        picks = list(self.corrupted) if corruptions is None else list(corruptions)
        values = [relative_drop(self.clean[protocol][stage], self.corrupted[c][protocol][stage]) for c in picks]
        return float(np.nanmean(values)) if values else float("nan")

    def to_json(self) -> dict:
        def fmt(recalls: dict[int, float]) -> dict[str, float]:
            return {f"R@{k}": round(v, 4) for k, v in recalls.items()}

        return {
            "dataset": self.dataset, "images": self.images, "queries": self.queries, "ks": list(self.ks),
            "direction": "text_to_image", "config": self.config,
            "clean": {p: {s: fmt(r) for s, r in st.items()} for p, st in self.clean.items()},
            "corrupted": {c.label: {p: {s: fmt(r) for s, r in st.items()} for p, st in res.items()}
                          for c, res in self.corrupted.items()},
            "relative_drop_percent": {
                p: {s: {"mean": round(self.drop(p, s), 4),
                        **{c.label: round(relative_drop(self.clean[p][s], self.corrupted[c][p][s]), 4)
                           for c in self.corrupted}}
                    for s in self.stages(p)}
                for p in self.protocols},
        }

    def markdown(self) -> str:
        lines = [f"Dataset `{self.dataset}`: {self.images} images, {self.queries} queries; text-to-image; "
                 "drop = mean over K of (clean - corrupted) / clean.", ""]
        for protocol in self.protocols:
            stages = self.stages(protocol)
            head = ["corruption", "severity"] + [f"{s} R@{k}" for s in stages for k in self.ks] + \
                   [f"{s} drop %" for s in stages]
            lines += [f"Protocol `{protocol}`:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            clean = [f"{self.clean[protocol][s][k]:.2f}" for s in stages for k in self.ks]
            lines.append("| clean | - | " + " | ".join(clean) + " |" + " |" * len(stages))
            for c, res in self.corrupted.items():
                cells = [f"{res[protocol][s][k]:.2f}" for s in stages for k in self.ks]
                drops = [f"{relative_drop(self.clean[protocol][s], res[protocol][s]):.1f}" for s in stages]
                lines.append(f"| {c.name} | {c.severity} | " + " | ".join(cells + drops) + " |")
            lines.append("")
            names = list(dict.fromkeys(c.name for c in self.corrupted))
            lines += ["Mean relative drop from clean (percent), per corruption over its severities:", "",
                      "| corruption | " + " | ".join(stages) + " |", "|" + "---|" * (len(stages) + 1)]
            for name in names:
                picks = [c for c in self.corrupted if c.name == name]
                lines.append(f"| {name} | " + " | ".join(f"{self.drop(protocol, s, picks):.1f}" for s in stages) + " |")
            lines.append("| **all** | " + " | ".join(f"**{self.drop(protocol, s):.1f}**" for s in stages) + " |")
            lines.append("")
        return "\n".join(lines).rstrip() + "\n"


def _recalls(report) -> Recalls:
    return {protocol: {stage: dict(r.recalls) for stage, r in stages.items()}
            for protocol, stages in report.results["text_to_image"].items()}


def evaluate_corruptions(pipeline: Pipeline, dataset: Dataset, corruptions: Sequence[Corruption],
                         ks: Sequence[int] = DEFAULT_KS, progress: ProgressFactory = _no_progress,
                         out_dir: str | Path | None = None, seed: int = 0) -> RobustnessReport:
    """Text-to-image recall of each stage on the clean gallery and under each corruption.

    Args:
        pipeline: the configured pipeline (its stores keep clean and corrupted images apart).
        dataset: the clean dataset; queries and relevance are the same for every corruption.
        corruptions: from ``cgrs.data.corrupt.parse_corruptions``.
        ks: the K of Recall@K.
        progress: ``progress(label, total)`` returns an ``advance(n)`` callback.
        out_dir: where corrupted images are written (default ``<cache dir>/corrupted``).
        seed: the corruption seed (with each image's key).

    Returns:
        A RobustnessReport (``markdown()``, ``to_json()``, ``cgrs.report.plots.robustness``).

    Example:
        >>> report = evaluate_corruptions(pipe, data, parse_corruptions("fog:3,jpeg:5"))
        >>> print(report.markdown())
    """
    if not dataset.protocols:
        from ..errors import DataError

        raise DataError(f"dataset {dataset.name!r} has no relevance judgements: nothing to evaluate")
    root = Path(out_dir) if out_dir is not None else Path(pipeline.config.cache_dir) / "corrupted"
    clean = evaluate(pipeline, dataset, ks, progress, directions=("text_to_image",))
    corrupted: dict[Corruption, Recalls] = {}
    for corruption in corruptions:
        noisy = corrupt_dataset(dataset, corruption, root, seed, progress(f"corrupt {corruption.label}", len(dataset.images)))
        corrupted[corruption] = _recalls(evaluate(pipeline, noisy, ks, progress, directions=("text_to_image",)))
    return RobustnessReport(dataset.name, tuple(int(k) for k in ks), _recalls(clean), corrupted,
                            len(dataset.queries), len(dataset.images), clean.config)
