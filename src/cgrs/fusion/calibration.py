"""Calibrated fusion: alpha and the coarse-score normalisation fitted per (encoder, captioner,
sentence encoder) triple by k-fold cross-validation, stored with the captioner, used as its default.

The paper's alpha = 0.3 was chosen for GPT-4o captions. Another captioner (caption transfer, a small
local VLM) is weaker or stronger, and the right weight of its caption score differs: at 0.3 the
embedded default's reranking lowers recall. ``calibrate`` fits the weight on data the evaluation
never sees (the train split, in folds); ``resolve_fusion`` is what every command uses to pick it:

1. an explicit ``--alpha`` or config ``alpha`` always wins (source ``--alpha/config``);
2. else the calibration of the triple, read from ``calibration.json`` beside the captioner's
   reference set (caption transfer) or in the cache folder (any captioner; source ``calibrated: <file>``);
3. else the paper's 0.3 (source ``paper default 0.3 (uncalibrated captioner)``).

Cross-validation for caption transfer (``retrieval``): the reference set *is* the train split, so each
fold's held-out images are taken out of it (``RetrievalCaptioner(exclude=...)``): no held-out image ever
receives its own captions or those of another held-out image. Those captions are stored under a
captioner id that names the exclusion, never mixed with the normal ones.

Objective: the mean of R@1, R@5 and R@10, text-to-image, ``strict`` protocol (only the query's own image
counts), averaged over the folds; the per-fold numbers are kept in the file.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import re
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import DataError
from . import NORMALIZERS

PAPER_ALPHA = 0.3
CALIBRATION_FILE = "calibration.json"
NORMALIZATIONS = ("none", "minmax", "zscore")
DEFAULT_ALPHAS = tuple(round(i * 0.05, 2) for i in range(21))
OBJECTIVE = "mean of R@1/5/10, text-to-image, strict protocol, mean over folds"
FORMAT = 1
_CARD_START, _CARD_END = "<!-- calibration:start -->", "<!-- calibration:end -->"


@dataclass(frozen=True)
class FusionSettings:
    """The fusion a command uses, and where it came from (printed by ``cgrs demo`` and ``evaluate``)."""

    alpha: float
    normalization: str       # none | minmax | zscore (never auto)
    source: str              # "--alpha/config" | "calibrated: <file>" | "paper default 0.3 (uncalibrated captioner)"

    def describe(self) -> str:
        return f"alpha {self.alpha:g}, coarse normalisation {self.normalization!r} ({self.source})"


@dataclass
class CalibrationSettings:
    """How ``calibrate`` fits: the folds, the alpha grid and the normalisations tried."""

    folds: int = 8                       # UCM train: 8 folds of 210 images, the size of the val gallery
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    normalizations: tuple[str, ...] = NORMALIZATIONS
    ks: tuple[int, ...] = (1, 5, 10)
    protocol: str = "strict"
    seed: int = 0


@dataclass
class CalibrationResult:
    """The chosen fusion of one triple with everything that chose it (what ``calibration.json`` holds)."""

    key: dict[str, Any]                  # encoder, captioner, text_encoder, rescorer, top_k, caption_pooling, prompt_hash
    alpha: float
    normalization: str
    objective: float                     # mean over folds of the objective at the chosen setting
    by_normalization: dict[str, dict[str, float]]   # norm -> {"alpha": best alpha, "objective": its value}
    grid: dict[str, list[float]]         # norm -> objective (mean over folds) at each alpha
    alphas: list[float]
    folds: list[dict[str, Any]]          # per fold: images, queries, recall of coarse / chosen / paper alpha
    summary: dict[str, Any]              # means over folds, fold-to-fold standard errors
    data: str
    split: str
    settings: dict[str, Any]
    command: str = ""
    created: str = ""
    objective_name: str = OBJECTIVE

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


# -- resolving the fusion a command uses ---------------------------------------------------------------
def _concrete(normalization: str, rescored: bool) -> str:
    if normalization == "auto":
        return "minmax" if rescored else "none"
    return normalization


_PRECISION_TAG = re.compile(r"\+(?:image|text)-(?:fp32|fp16|bf16)")


def model_id(encoder_id: str) -> str:
    """An encoder id without its compute-precision tag (``lite:default+image-fp16+text-bf16@h`` ->
    ``lite:default@h``): the same weights in reduced precision stay within cosine 0.999 of fp32, and
    the precision ``auto`` picks depends on the CPU, so a calibration holds for every precision."""
    return _PRECISION_TAG.sub("", encoder_id)


def calibration_key(config, captioner, encoder_id: str, text_encoder_id: str) -> dict[str, Any]:
    """What a calibration is valid for: the triple's ids plus the settings that change the fused lists."""
    captioner_id = captioner if isinstance(captioner, str) else captioner.id
    prompt_hash = None if isinstance(captioner, str) else getattr(captioner, "prompt_hash", None)
    return {"encoder": model_id(encoder_id), "captioner": _base_captioner_id(captioner_id), "text_encoder": text_encoder_id,
            "rescorer": config.rescorer, "top_k": int(config.top_k), "caption_pooling": config.caption_pooling,
            "prompt_hash": prompt_hash}


def _base_captioner_id(captioner_id: str) -> str:
    """A retrieval captioner id without its held-out exclusion (``-excl<n>-<hash>``)."""
    head, sep, tail = captioner_id.rpartition("-excl")
    return head if sep and "@ref-" in head else captioner_id


def calibration_files(config, captioner) -> list[Path]:
    """Where a calibration of this captioner may live: beside its reference set, then in the cache folder."""
    files = []
    folder = getattr(getattr(captioner, "reference", None), "folder", None)
    if folder is not None:
        files.append(Path(folder) / CALIBRATION_FILE)
    files.append(Path(config.cache_dir) / CALIBRATION_FILE)
    return files


def default_calibration_path(config, captioner) -> Path:
    """Where ``cgrs calibrate`` writes: the reference folder for caption transfer, else the cache folder."""
    return calibration_files(config, captioner)[0]


def load_calibrations(path: str | Path) -> list[dict[str, Any]]:
    """The entries of a calibration file ([] when it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON in the calibration file ({exc.msg} at line {exc.lineno}); "
                        "rerun `cgrs calibrate` or delete the file") from exc
    entries = doc.get("entries") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and isinstance(e.get("key"), dict) for e in entries):
        raise DataError(f"{path}: field 'entries' must be a list of calibrations with a 'key'; rerun `cgrs calibrate`")
    return entries


def _matching(entries: list[dict[str, Any]], key: dict[str, Any]) -> dict[str, Any] | None:
    for entry in entries:
        if entry["key"] == key:
            return entry
    return None


def resolve_fusion(config, captioner, encoder_id: str, text_encoder_id: str) -> FusionSettings:
    """The alpha and normalisation to fuse with, and their source.

    Args:
        config: the ``PipelineConfig`` (``alpha`` None means: calibrated, else the paper's 0.3).
        captioner: the ``Captioner`` (its id, prompt hash and reference folder), or its id.
        encoder_id, text_encoder_id: ids of the stage-1 encoder and the sentence encoder.

    Returns:
        ``FusionSettings(alpha, normalization, source)``; ``normalization`` is concrete (never ``auto``).

    Example:
        >>> from cgrs.pipeline import PipelineConfig
        >>> resolve_fusion(PipelineConfig(alpha=0.5), "openai:gpt-4o", "lite:x", "minilm:y").source
        '--alpha/config'
    """
    rescored = bool(config.rescorer)
    if config.alpha is not None:
        return FusionSettings(float(config.alpha), _concrete(config.normalization, rescored), "--alpha/config")
    key = calibration_key(config, captioner, encoder_id, text_encoder_id)
    unmatched = []
    for path in calibration_files(config, captioner):
        entries = load_calibrations(path)
        if not entries:
            continue
        entry = _matching(entries, key)
        if entry is None:
            unmatched.append(str(path))
            continue
        if config.normalization == "auto":
            return FusionSettings(float(entry["alpha"]), str(entry["normalization"]), f"calibrated: {path}")
        best = entry.get("by_normalization", {}).get(config.normalization)
        if best is not None:
            return FusionSettings(float(best["alpha"]), config.normalization,
                                  f"calibrated: {path} (best alpha for --normalization {config.normalization})")
    source = f"paper default {PAPER_ALPHA} (uncalibrated captioner)"
    if unmatched:
        source += f"; {', '.join(unmatched)} holds no entry for this triple"
    return FusionSettings(PAPER_ALPHA, _concrete(config.normalization, rescored), source)


# -- fitting ---------------------------------------------------------------------------------------------------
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
    from ..pipeline import Pipeline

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
    from ..pipeline.evaluate import prepare, score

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
    paper_norm = _concrete(pipeline.config.normalization, bool(pipeline.config.rescorer))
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
def write_calibration(result: CalibrationResult, path: str | Path, card: str | Path | None = None) -> Path:
    """Add ``result`` to the calibration file (replacing an entry with the same key) and update the
    calibration section of the model card beside it (``MODEL_CARD.md`` next to a reference set, else
    ``<file>.md``). Returns the file written."""
    path = Path(path)
    entries = [e for e in load_calibrations(path) if e["key"] != result.key]
    entries.append(result.to_json())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"format": FORMAT, "entries": entries}, indent=1) + "\n", encoding="utf-8")
    card = Path(card) if card else (path.parent / "MODEL_CARD.md" if (path.parent / "reference.json").is_file()
                                    else path.with_suffix(".md"))
    update_card(card, [CalibrationResult(**e) for e in entries], path.name)
    return path


def card_section(results: Sequence[CalibrationResult], file_name: str = CALIBRATION_FILE) -> str:
    """Markdown: for each calibrated triple, the choice, the command, and the per-fold numbers."""
    lines = [_CARD_START, "## Calibrated fusion", "",
             f"Written by `cgrs calibrate` into `{file_name}` (the numbers below are copied from it). The choice "
             "becomes the default alpha of the triple; an explicit `--alpha` or config `alpha` wins.", ""]
    for r in results:
        k = r.key
        s = r.summary
        ks = [f"R@{x}" for x in r.settings["ks"]]
        lines += [f"### `{k['encoder']}` + `{k['captioner']}` + `{k['text_encoder']}` (top-{k['top_k']})", "",
                  f"- chosen: **alpha {r.alpha:g}, normalisation `{r.normalization}`**; objective: {r.objective_name}",
                  f"- data: `{r.data}` split `{r.split}`, {r.settings['folds']} folds stratified by class (seed "
                  f"{r.settings['seed']}); held out of the reference set: {'yes' if r.settings['held_out_from_reference'] else 'no (not caption transfer)'}",
                  f"- objective over folds (mean ± s.e.): coarse {s['coarse']['mean']:.2f} ± {s['coarse']['se_over_folds']:.2f}, "
                  f"chosen {s['chosen']['mean']:.2f} ± {s['chosen']['se_over_folds']:.2f}, paper alpha {PAPER_ALPHA} "
                  f"{s['paper_alpha']['mean']:.2f} ± {s['paper_alpha']['se_over_folds']:.2f}; paired, chosen - coarse "
                  f"{s['chosen_minus_coarse']['mean']:+.2f} ± {s['chosen_minus_coarse']['se_over_folds']:.2f}",
                  "- best alpha per normalisation: " + ", ".join(f"`{n}` {v['alpha']:g} ({v['objective']:.2f})"
                                                                 for n, v in r.by_normalization.items()),
                  f"- command: `{r.command}` ({r.created})", "",
                  "| fold | images | queries | coarse strict " + " / ".join(ks) + " | chosen strict " + " / ".join(ks)
                  + f" | alpha {PAPER_ALPHA} strict " + " / ".join(ks) + " |", "|---|---|---|---|---|---|"]
        for fold in r.folds:
            cell = lambda stage: " / ".join(f"{fold[stage]['strict'][m]:.2f}" for m in ks)  # noqa: E731
            lines.append(f"| {fold['fold']} | {fold['images']} | {fold['queries']} | {cell('coarse')} | {cell('chosen')} | "
                         f"{cell('paper_alpha')} |")
        mean = s["mean_recall"]
        cells = [" / ".join(f"{mean[stage]['strict'][m]:.2f}" for m in ks) for stage in ("coarse", "chosen", "paper_alpha")]
        lines += [f"| mean | | | {cells[0]} | {cells[1]} | {cells[2]} |", ""]
    lines.append(_CARD_END)
    return "\n".join(lines)


def update_card(card: str | Path, results: Sequence[CalibrationResult], file_name: str = CALIBRATION_FILE) -> Path:
    """Replace (or append) the calibration section of a model card, leaving the rest as written."""
    card = Path(card)
    section = card_section(results, file_name)
    text = card.read_text(encoding="utf-8") if card.is_file() else "# Calibrated fusion\n"
    if _CARD_START in text and _CARD_END in text:
        head, _, rest = text.partition(_CARD_START)
        _, _, tail = rest.partition(_CARD_END)
        text = head + section + tail
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    card.write_text(text, encoding="utf-8")
    return card
