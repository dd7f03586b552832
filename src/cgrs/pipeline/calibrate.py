"""Fitting the fusion of an (encoder, captioner, sentence encoder) triple: k-fold cross-validation.

``cgrs calibrate`` runs ``calibrate`` on a captions JSONL split (for caption transfer, the split of
its reference set, each fold's images held out of it), and ``cgrs.fusion.calibration`` stores the
result and resolves it as the default alpha (``Pipeline.fusion_settings``). Fitting lives here, above
the ranking core it drives; storing and resolving live in ``cgrs.fusion``, which imports no pipeline.
"""

from __future__ import annotations

import datetime as _dt
import math
from collections import defaultdict
from dataclasses import asdict
from typing import Callable, Sequence

import numpy as np

from ..errors import DataError
from ..fusion import NORMALIZERS
from ..fusion.calibration import (
    NORMALIZATIONS,
    OBJECTIVE,
    PAPER_ALPHA,
    CalibrationResult,
    CalibrationSettings,
    calibration_key,
)


def image_class(image_id: str) -> str:
    """The class an image id names by its prefix (UCM: ``harbor12`` -> ``harbor``)."""
    return image_id.rstrip("0123456789_-") or image_id


def assign_folds(image_ids: Sequence[str], folds: int, seed: int = 0) -> list[list[str]]:
    """Image ids dealt into ``folds`` folds, stratified by the id's class prefix (so each fold has the
    class mix of the split, as the val split does); deterministic for a seed."""
    if folds < 2:
        raise DataError(f"--folds must be at least 2, got {folds}")
    if len(image_ids) < folds:
        raise DataError(f"--folds {folds} is more than the {len(image_ids)} images of the split")
    rng = np.random.default_rng(seed)
    by_class: dict[str, list[str]] = defaultdict(list)
    for image_id in sorted(image_ids):
        by_class[image_class(image_id)].append(image_id)
    out: list[list[str]] = [[] for _ in range(folds)]
    turn = 0
    for cls in sorted(by_class):
        members = by_class[cls]
        for i in rng.permutation(len(members)):
            out[turn % folds].append(members[int(i)])
            turn += 1
    return out


def restrict(dataset, image_ids: Sequence[str], name: str):
    """The sub-dataset of these gallery images and the queries written for them (relevance cut to them)."""
    from ..data.dataset import Dataset

    keep = set(image_ids)
    images = [image for image in dataset.images if image.image_id in keep]
    picks = [i for i, q in enumerate(dataset.queries) if q.source_image in keep]
    if any(q.source_image is None for q in dataset.queries):
        raise DataError(f"dataset {dataset.name!r}: calibration needs queries written for gallery images "
                        "(a captions JSONL split)")
    return Dataset(name, images, [dataset.queries[i] for i in picks],
                   {p: [sets[i] & keep for i in picks] for p, sets in dataset.relevance.items()},
                   dataset.default_protocol)


def _fold_pipeline(base, fold_keys: Sequence[str] | None):
    """A pipeline for one fold: the base pipeline's loaded models and stores, and (caption transfer) a
    captioner with the fold's images taken out of its reference set."""
    from .core import Pipeline

    if fold_keys is None:
        return base
    options = dict(base.config.captioner_options)
    options["exclude"] = sorted(fold_keys)
    pipe = Pipeline(base.config.model_copy(update={"captioner_options": options}))
    for name in ("encoder", "text_encoder", "rescorer", "caption_store", "embedding_store"):
        if name in base.__dict__:          # share what the base already loaded (cached_property slots)
            pipe.__dict__[name] = base.__dict__[name]
    return pipe


def _uses_reference(pipeline) -> bool:
    """Whether the captioner transfers captions from a reference set (so folds must be held out of it)."""
    return hasattr(pipeline.captioner, "reference") and hasattr(pipeline.captioner, "exclude")


def _recalls(stages: dict, ks: Sequence[int]) -> dict[str, float]:
    return {f"R@{k}": round(float(stages.recalls[k]), 4) for k in ks}


def _objective(result, ks: Sequence[int]) -> float:
    return float(np.mean([result.recalls[k] for k in ks]))


def calibrate(pipeline, dataset, settings: CalibrationSettings | None = None,
              progress: Callable[[str, int], Callable[[int], None]] | None = None,
              log: Callable[[str], None] | None = None) -> CalibrationResult:
    """Fit alpha and the normalisation of ``pipeline``'s triple by k-fold cross-validation on ``dataset``.

    Args:
        pipeline: a ``Pipeline`` whose config names the encoder, captioner and sentence encoder.
        dataset: the split to fit on (a captions JSONL split; for caption transfer, the reference split).
        settings: folds, alpha grid, normalisations, Ks, protocol, seed.
        progress: a progress-bar factory as ``prepare`` takes (``cli.common.progress_bars``).
        log: called with one line per fold.

    Returns:
        the ``CalibrationResult`` (write it with ``write_calibration``).

    Example:
        >>> result = calibrate(Pipeline(PipelineConfig(cache_dir=cache)), read_captions_jsonl(ucm, "train"))  # doctest: +SKIP
        >>> result.alpha, result.normalization  # doctest: +SKIP
    """
    from .evaluate import prepare, score

    settings = settings or CalibrationSettings()
    for norm in settings.normalizations:
        if norm not in NORMALIZERS.names():
            raise DataError(f"--normalizations: unknown normalisation {norm!r}; known: {', '.join(NORMALIZATIONS)}")
    if settings.protocol not in dataset.protocols:
        raise DataError(f"dataset {dataset.name!r} has no {settings.protocol!r} protocol (has: "
                        f"{', '.join(dataset.protocols) or 'none'}); calibrate on a captions JSONL split")
    alphas = [float(a) for a in settings.alphas]
    if not alphas or min(alphas) < 0 or max(alphas) > 1:
        raise DataError("--alpha-step: alphas must lie in [0, 1]")
    ks = tuple(settings.ks)
    top_k = pipeline.config.top_k
    held_out = _uses_reference(pipeline)
    if held_out:
        reference_keys = set(pipeline.captioner.reference.keys)
        outside = sum(1 for image in dataset.images if image.key not in reference_keys)
        if outside:
            raise DataError(f"dataset {dataset.name!r}: {outside} of {len(dataset.images)} images are not in the "
                            f"captioner's reference set {pipeline.captioner.reference.folder}; calibrate caption "
                            "transfer on the split its reference set was built from (--split train)")
    fold_ids = assign_folds([image.image_id for image in dataset.images], settings.folds, settings.seed)
    key_of = {image.image_id: image.key for image in dataset.images}
    progress = progress or (lambda _label, _total: (lambda _n: None))
    grid = {norm: np.zeros((settings.folds, len(alphas))) for norm in settings.normalizations}
    fold_preps = []
    for f, ids in enumerate(fold_ids):
        fold = restrict(dataset, ids, f"{dataset.name}:fold{f + 1}of{settings.folds}")
        pipe = _fold_pipeline(pipeline, [key_of[i] for i in ids] if held_out else None)
        prep = prepare(pipe, fold, ks, progress, directions=("text_to_image",))
        for norm in settings.normalizations:
            for j, alpha in enumerate(alphas):
                stages = score(prep, alpha, norm, top_k)["text_to_image"][settings.protocol]
                grid[norm][f, j] = _objective(stages["reranked"], ks)
        fold_preps.append((fold, prep, pipe.captioner.id))
        if log:
            best = max(settings.normalizations, key=lambda n: grid[n][f].max())
            log(f"fold {f + 1}/{settings.folds}: {len(fold.images)} images, {len(fold.queries)} queries, captioner "
                f"{pipe.captioner.id}; best here {best} alpha {alphas[int(grid[best][f].argmax())]:g} "
                f"({grid[best][f].max():.2f})")
        if pipe is not pipeline:
            pipe.captioner.close()

    means = {norm: grid[norm].mean(axis=0) for norm in settings.normalizations}
    best_norm = max(settings.normalizations, key=lambda n: (means[n].max(), -settings.normalizations.index(n)))
    best_j = int(np.argmax(means[best_norm]))
    alpha = alphas[best_j]
    by_norm = {n: {"alpha": alphas[int(np.argmax(means[n]))], "objective": round(float(means[n].max()), 4)}
               for n in settings.normalizations}

    folds_out, paper_obj, coarse_obj, chosen_obj = [], [], [], []
    paper_norm = pipeline.config.normalization  # "auto" resolves per candidate list in the ranking core
    for f, (fold, prep, captioner_id) in enumerate(fold_preps):
        chosen = score(prep, alpha, best_norm, top_k)["text_to_image"]
        paper = score(prep, PAPER_ALPHA, paper_norm, top_k)["text_to_image"]
        record = {"fold": f + 1, "images": len(fold.images), "queries": len(fold.queries), "captioner": captioner_id,
                  "coarse": {p: _recalls(s["coarse"], ks) for p, s in chosen.items()},
                  "chosen": {p: _recalls(s["reranked"], ks) for p, s in chosen.items()},
                  "paper_alpha": {p: _recalls(s["reranked"], ks) for p, s in paper.items()}}
        folds_out.append(record)
        coarse_obj.append(_objective(chosen[settings.protocol]["coarse"], ks))
        chosen_obj.append(_objective(chosen[settings.protocol]["reranked"], ks))
        paper_obj.append(_objective(paper[settings.protocol]["reranked"], ks))

    def stats(values: list[float]) -> dict[str, float]:
        arr = np.asarray(values, dtype=float)
        se = float(arr.std(ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else 0.0
        return {"mean": round(float(arr.mean()), 4), "se_over_folds": round(se, 4)}

    summary = {
        "objective": OBJECTIVE,
        "coarse": stats(coarse_obj), "chosen": stats(chosen_obj), "paper_alpha": stats(paper_obj),
        "chosen_minus_coarse": stats([c - b for c, b in zip(chosen_obj, coarse_obj)]),
        "chosen_minus_paper_alpha": stats([c - b for c, b in zip(chosen_obj, paper_obj)]),
        "mean_recall": {stage: {p: {f"R@{k}": round(float(np.mean([r[stage][p][f"R@{k}"] for r in folds_out])), 4)
                                    for k in ks} for p in folds_out[0][stage]}
                        for stage in ("coarse", "chosen", "paper_alpha")},
    }
    key = calibration_key(pipeline.config, pipeline.captioner, pipeline.encoder.id, pipeline.text_encoder.id)
    return CalibrationResult(
        key=key, alpha=alpha, normalization=best_norm, objective=round(float(means[best_norm][best_j]), 4),
        by_normalization=by_norm, grid={n: [round(float(v), 4) for v in means[n]] for n in settings.normalizations},
        alphas=alphas, folds=folds_out, summary=summary, data=dataset.name.rpartition(":")[0] or dataset.name,
        split=dataset.name.rpartition(":")[2] if ":" in dataset.name else "all",
        settings={**asdict(settings), "held_out_from_reference": held_out},
        created=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))


# -- storing ---------------------------------------------------------------------------------------------------
