"""Evaluation: Recall@K of each stage (coarse, rescored, caption-reranked), both directions, every
relevance protocol of the dataset; and the sweep of the fusion weight alpha."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..data.dataset import Dataset
from ..errors import DataError
from ..fusion import MISSING_CAPTION_SCORE, NORMALIZATIONS, Candidates, Ranked, rank_candidates
from ..fusion.calibration import CalibrationResult, CalibrationSettings, Fold, assign_folds, calibration_key, fit, restrict
from ..index.exact import exact_search
from ..metrics import DEFAULT_KS, RecallResult, recall_at_k, write_per_query
from ..metrics.ceiling import strict_ceiling
from .core import GalleryIndex, Pipeline

ProgressFactory = Callable[[str, int], Callable[[int], None]]


def _no_progress(_label: str, _total: int) -> Callable[[int], None]:
    return lambda _n: None


@dataclass
class Prepared:
    """Everything fusion needs, computed once: a sweep over alpha only re-ranks these arrays.

    ``t2i`` (text to image) and ``i2t`` (image to text) are the candidate lists fusion re-ranks (the first
    ``top_k`` of each, caption scores set; the rest fills ranks beyond ``top_k`` in coarse order), as deep
    as the largest K; ``t2i_itc`` is the ITC list the coarse stage is measured on (``t2i`` itself without
    a rescorer).
    """

    dataset: Dataset
    gallery: GalleryIndex
    ks: tuple[int, ...]
    t2i_itc: Candidates                     # deep ITC list (coarse stage)
    t2i: Candidates                         # what fusion re-ranks (ITC or ITC+rescorer), captions scored
    i2t: Candidates | None = None           # image -> query candidates (ITC), captions scored
    timings: dict[str, float] = field(default_factory=dict)

    def rank_t2i(self, alpha: float, normalization: str) -> Ranked:
        """The text-to-image ranking for one alpha (through the ranking core)."""
        return rank_candidates(self.t2i, alpha, normalization)


@dataclass
class EvalReport:
    dataset: str
    config: dict
    ks: tuple[int, ...]
    results: dict[str, dict[str, dict[str, RecallResult]]]  # direction -> protocol -> stage -> recall
    ceiling: dict[str, dict[str, float]] = field(default_factory=dict)  # protocol -> R@K ceiling (t2i)
    timings: dict[str, float] = field(default_factory=dict)
    queries: int = 0
    images: int = 0
    fusion: dict = field(default_factory=dict)  # alpha, normalization and where the alpha came from

    def summary(self, direction: str = "text_to_image") -> dict:
        """``{protocol: {stage: {"R@1": .., ...}}}``: the format of ``cgrs evaluate --output-json``."""
        return {protocol: {stage: r.as_dict() for stage, r in stages.items()}
                for protocol, stages in self.results[direction].items()}

    def to_json(self) -> dict:
        return {
            "dataset": self.dataset, "images": self.images, "queries": self.queries, "ks": list(self.ks),
            "config": self.config,
            "results": {d: self.summary(d) for d in self.results},
            "mean_recall": {d: {p: {s: round(r.mean_recall, 4) for s, r in st.items()} for p, st in ps.items()}
                            for d, ps in self.results.items()},
            "ceiling_text_to_image": self.ceiling, "fusion": self.fusion, "timings_s": self.timings,
        }

    def markdown(self) -> str:
        lines = [f"Dataset `{self.dataset}`: {self.images} images, {self.queries} queries.", ""]
        head = "| direction | protocol | stage | " + " | ".join(f"R@{k}" for k in self.ks) + " | mR |"
        lines += [head, "|" + "---|" * (4 + len(self.ks))]
        for direction, protocols in self.results.items():
            for protocol, stages in protocols.items():
                for stage, r in stages.items():
                    cells = " | ".join(f"{r.recalls[k]:.2f}" for k in self.ks)
                    lines.append(f"| {direction} | {protocol} | {stage} | {cells} | {r.mean_recall:.2f} |")
                if direction == "text_to_image" and protocol in self.ceiling:
                    cells = " | ".join(f"{self.ceiling[protocol].get(f'R@{k}', float('nan')):.2f}" for k in self.ks)
                    lines.append(f"| {direction} | {protocol} | maximum achievable (duplicate captions) | {cells} | |")
        return "\n".join(lines)


def prepare(pipeline: Pipeline, dataset: Dataset, ks: Sequence[int] = DEFAULT_KS,
            progress: ProgressFactory = _no_progress, directions: Sequence[str] = ("text_to_image", "image_to_text")) -> Prepared:
    """Embed, search, caption and score captions once for the dataset (both directions by default).

    Args:
        pipeline: the configured pipeline.
        dataset: gallery, queries and relevance.
        ks: the K of Recall@K (the coarse list is kept ``max(ks)`` deep).
        progress: ``progress(label, total)`` returns an ``advance(n)`` callback.
        directions: ``text_to_image`` and/or ``image_to_text``.

    Returns:
        The ``Prepared`` candidates; ``score`` ranks them for any alpha.
    """
    cfg = pipeline.config
    timings: dict[str, float] = {}
    texts = [q.text for q in dataset.queries]
    t = time.perf_counter()
    gallery = pipeline.build_index(dataset.images, progress("embed gallery", pipeline.pending_embeddings(dataset.images)))
    timings["embed_gallery"] = time.perf_counter() - t

    t = time.perf_counter()
    step = progress("encode queries", len(texts))
    qv, sv = [], []
    for start in range(0, len(texts), 256):  # both encoders on one chunk in turn: the default shares MiniLM's pass
        qv.append(pipeline.encode_queries(texts[start:start + 256]))
        sv.append(pipeline.text_encoder.encode(texts[start:start + 256]))
        step(len(texts[start:start + 256]))
    query_vectors = np.concatenate(qv) if qv else np.zeros((0, gallery.vectors.shape[1]), np.float32)
    sem_queries = np.concatenate(sv) if sv else None
    timings["encode_queries"] = time.perf_counter() - t

    t = time.perf_counter()
    depth = max(max(ks), cfg.top_k)
    t2i = pipeline.candidates(gallery, texts, depth, captions=False, query_vectors=query_vectors)
    itc = pipeline.coarse(gallery, query_vectors, texts, depth, use_rescorer=False) if t2i.rescored else t2i
    i2t = None
    if "image_to_text" in directions and len(texts):
        i2t_itc, i2t_rows = exact_search(gallery.vectors, query_vectors, min(depth, len(texts)))
        i2t = Candidates(i2t_rows, i2t_itc, i2t_itc, reranked=min(cfg.top_k, i2t_rows.shape[1]))
    timings["stage1_search"] = time.perf_counter() - t

    t = time.perf_counter()
    # image to text: every image's caption scores its candidate texts, so every image needs one
    needed = gallery.images if i2t is not None else [gallery.images[r] for r in np.unique(t2i.rows[:, :t2i.reranked])]
    report = pipeline.caption(needed, progress("caption", pipeline.missing_captions(needed)))
    timings["caption"] = time.perf_counter() - t
    timings["captions_new"] = report.captioned
    timings["captions_failed"] = report.failed

    t = time.perf_counter()
    pipeline.add_caption_scores(gallery, texts, t2i, sentence_vectors=sem_queries)
    if i2t is not None:
        i2t.caption = np.full(i2t.rows.shape, MISSING_CAPTION_SCORE, np.float32)
        for i, vec in enumerate(pipeline.caption_vectors(gallery.images)):
            if vec is not None:
                i2t.caption[i, :i2t.reranked] = (sem_queries[i2t.rows[i, :i2t.reranked]] @ vec.T).max(axis=1)
    timings["semantic_scores"] = time.perf_counter() - t
    return Prepared(dataset, gallery, tuple(ks), itc, t2i, i2t, timings)


def score(prep: Prepared, alpha: float, normalization: str) -> dict[str, dict[str, dict[str, RecallResult]]]:
    """Recall of every stage for one alpha, from prepared candidates. Returns
    ``{direction: {protocol: {stage: RecallResult}}}``."""
    data, ks = prep.dataset, prep.ks
    results: dict[str, dict[str, dict[str, RecallResult]]] = {"text_to_image": {}}
    reranked = prep.rank_t2i(alpha, normalization).rows
    for protocol in data.protocols:
        relevant = data.relevant_indices(protocol)
        stages = {"coarse": recall_at_k(prep.t2i_itc.rows, relevant, ks)}
        if prep.t2i.rescored:
            stages["rescored"] = recall_at_k(prep.t2i.rows, relevant, ks)
        stages["reranked"] = recall_at_k(reranked, relevant, ks)
        results["text_to_image"][protocol] = stages
    if prep.i2t is not None:
        results["image_to_text"] = {}
        # no rescorer runs in this direction: "auto" resolves as for cosines
        reranked = rank_candidates(prep.i2t, alpha, normalization).rows
        for protocol in data.protocols:
            relevant = data.image_to_text_relevance(protocol)
            results["image_to_text"][protocol] = {"coarse": recall_at_k(prep.i2t.rows, relevant, ks),
                                                  "reranked": recall_at_k(reranked, relevant, ks)}
    return results


def _ceiling(dataset: Dataset, ks: Sequence[int]) -> dict[str, dict[str, float]]:
    if "strict" not in dataset.protocols:
        return {}
    return {"strict": {f"R@{k}": round(float(v), 4) for k, v in strict_ceiling(dataset, ks).items()}}


def report_from(pipeline: Pipeline, prep: Prepared) -> EvalReport:
    """The report of the pipeline's fusion (``Pipeline.fusion_settings``) over prepared candidates."""
    cfg, dataset = pipeline.config, prep.dataset
    fusion = pipeline.fusion_settings()
    results = score(prep, fusion.alpha, fusion.normalization)
    return EvalReport(dataset.name, json.loads(cfg.model_dump_json()), prep.ks, results, _ceiling(dataset, prep.ks),
                      prep.timings, len(dataset.queries), len(dataset.images),
                      {"alpha": fusion.alpha, "normalization": fusion.normalization, "source": fusion.source})


def evaluate(pipeline: Pipeline, dataset: Dataset, ks: Sequence[int] = DEFAULT_KS,
             progress: ProgressFactory = _no_progress, per_query: str | Path | None = None,
             directions: Sequence[str] = ("text_to_image", "image_to_text"), prepared: Prepared | None = None) -> EvalReport:
    """Run both stages over the dataset (or take ``prepared``, ``prepare``'s result) and measure every stage;
    ``per_query``: a JSON-lines file of each query's top results and first-hit ranks."""
    if not dataset.protocols:
        raise DataError(f"dataset {dataset.name!r} has no relevance judgements: nothing to evaluate")
    prep = prepared or prepare(pipeline, dataset, ks, progress, directions)
    report = report_from(pipeline, prep)
    results = report.results
    if per_query:
        ids = prep.gallery.ids
        reranked = prep.rank_t2i(report.fusion["alpha"], report.fusion["normalization"]).rows
        flat = {f"{stage}/{protocol}": r for protocol, stages in results["text_to_image"].items()
                for stage, r in stages.items()}
        write_per_query(per_query, [q.query_id for q in dataset.queries], [q.text for q in dataset.queries],
                        [[ids[r] for r in row] for row in reranked], flat)
    return report


@dataclass
class SweepResult:
    alphas: list[float]
    table: dict[str, dict[str, list[float]]]  # protocol -> "R@K" -> values over alphas (t2i reranked)
    coarse: dict[str, dict[str, float]]

    def best(self, protocol: str, metric: str = "mean") -> float:
        values = self.table[protocol]
        series = np.mean([values[k] for k in values], axis=0) if metric == "mean" else np.asarray(values[metric])
        return self.alphas[int(np.argmax(series))]

    def markdown(self) -> str:
        lines = []
        for protocol, values in self.table.items():
            keys = list(values)
            lines += [f"Protocol `{protocol}` (text-to-image, reranked; alpha = 1 is the coarse ranking):", "",
                      "| alpha | " + " | ".join(keys) + " | mean |", "|" + "---|" * (len(keys) + 2)]
            for i, a in enumerate(self.alphas):
                row = [values[k][i] for k in keys]
                lines.append(f"| {a:.2f} | " + " | ".join(f"{v:.2f}" for v in row) + f" | {np.mean(row):.2f} |")
            lines += ["", f"Best alpha by mean recall: {self.best(protocol):.2f}", ""]
        return "\n".join(lines)


def sweep_alpha(pipeline: Pipeline, dataset: Dataset, alphas: Sequence[float], ks: Sequence[int] = DEFAULT_KS,
                progress: ProgressFactory = _no_progress, prepared: Prepared | None = None) -> SweepResult:
    """Recall of the re-ranked ranking at each alpha (each with the normalisation ``fusion_settings(alpha)``
    gives, the same as a search with that alpha)."""
    prep = prepared or prepare(pipeline, dataset, ks, progress, directions=("text_to_image",))
    table: dict[str, dict[str, list[float]]] = {}
    coarse: dict[str, dict[str, float]] = {}
    for alpha in alphas:
        fusion = pipeline.fusion_settings(float(alpha))
        for protocol, stages in score(prep, fusion.alpha, fusion.normalization)["text_to_image"].items():
            row = table.setdefault(protocol, {f"R@{k}": [] for k in ks})
            for k in ks:
                row[f"R@{k}"].append(stages["reranked"].recalls[k])
            coarse[protocol] = {f"R@{k}": stages["coarse"].recalls[k] for k in ks}
    return SweepResult([float(a) for a in alphas], table, coarse)


def calibrate(pipeline: Pipeline, dataset: Dataset, settings: CalibrationSettings | None = None,
              progress: ProgressFactory = _no_progress, log: Callable[[str], None] | None = None) -> CalibrationResult:
    """Fit alpha and the normalisation of ``pipeline``'s triple by k-fold cross-validation on ``dataset``
    (``cgrs.fusion.calibration.fit``); for caption transfer each fold's images are held out of the
    reference set (the fold's pipeline shares every model and store but the captioner).

    Args:
        pipeline: a ``Pipeline`` whose config names the encoder, captioner and sentence encoder.
        dataset: the split to fit on (a captions JSONL split; for caption transfer, the reference split).
        settings: folds, alpha grid, normalisations, Ks, protocol, seed.
        progress: a progress-bar factory as ``prepare`` takes; log: called with one line per fold.

    Returns:
        the ``CalibrationResult`` (write it with ``write_calibration``).
    """
    settings = settings or CalibrationSettings()
    unknown = [n for n in settings.normalizations if n not in NORMALIZATIONS]
    if unknown:
        raise DataError(f"--normalizations: unknown normalisation {unknown[0]!r}; known: {', '.join(NORMALIZATIONS)}")
    if settings.protocol not in dataset.protocols:
        raise DataError(f"dataset {dataset.name!r} has no {settings.protocol!r} protocol (has: "
                        f"{', '.join(dataset.protocols) or 'none'}); calibrate on a captions JSONL split")
    if not settings.alphas or min(settings.alphas) < 0 or max(settings.alphas) > 1:
        raise DataError("--alpha-step: alphas must lie in [0, 1]")
    captioner = pipeline.captioner
    held_out = hasattr(captioner, "reference") and hasattr(captioner, "exclude")
    if held_out:
        reference = set(captioner.reference.keys)
        outside = sum(1 for image in dataset.images if image.key not in reference)
        if outside:
            raise DataError(f"dataset {dataset.name!r}: {outside} of {len(dataset.images)} images are not in the "
                            f"captioner's reference set {captioner.reference.folder}; calibrate caption "
                            "transfer on the split its reference set was built from (--split train)")
    key_of = {image.image_id: image.key for image in dataset.images}
    folds, done = [], progress("folds", settings.folds)
    for f, ids in enumerate(assign_folds([image.image_id for image in dataset.images], settings.folds, settings.seed)):
        fold = restrict(dataset, ids, f"{dataset.name}:fold{f + 1}of{settings.folds}")
        pipe = pipeline
        if held_out:
            options = {**pipeline.config.captioner_options, "exclude": sorted(key_of[i] for i in ids)}
            pipe = Pipeline(pipeline.config.model_copy(update={"captioner_options": options}), share=pipeline)
        prep = prepare(pipe, fold, settings.ks, progress, directions=("text_to_image",))
        folds.append(Fold(prep.t2i, prep.t2i_itc.rows, {p: fold.relevant_indices(p) for p in fold.protocols},
                          len(fold.images), pipe.captioner.id, {"held_out": held_out}))
        if log:
            log(f"fold {f + 1}/{settings.folds}: {len(fold.images)} images, {len(fold.queries)} queries, "
                f"captioner {pipe.captioner.id}")
        if pipe is not pipeline:
            pipe.captioner.close()
        done(1)
    key = calibration_key(pipeline.config, captioner, pipeline.encoder, pipeline.text_encoder.id)
    return fit(folds, settings, key, dataset.name, pipeline.config.normalization)
