"""Calibrated fusion: alpha and the coarse-score normalisation fitted per (encoder, captioner, sentence
encoder) triple by k-fold cross-validation (``fit``), stored in a calibration file (``write_calibration``),
and used as the triple's default (``resolve_fusion``).

The paper's alpha = 0.3 was chosen for GPT-4o captions. Another captioner (caption transfer, a small
local VLM) is weaker or stronger, and the right weight of its caption score differs. ``resolve_fusion``
is what every command uses to pick it:

1. an explicit alpha (flag, config, request, argument) always wins, with the configured normalisation;
2. else the calibration of the triple, from ``config.calibration`` when set, else from the cache folder's
   ``calibration.json`` (``cgrs calibrate`` writes there), else beside the captioner's reference set
   (the shipped calibration of caption transfer);
3. else the paper's 0.3.

Cross-validation for caption transfer (``retrieval``): the reference set *is* the train split, so each
fold's held-out images are taken out of it (``RetrievalCaptioner(exclude=...)``): no held-out image ever
receives its own captions or those of another held-out image. The folds are prepared by
``cgrs.pipeline.evaluate.calibrate``; this module only fits, stores and resolves.

Objective: the mean of R@1, R@5 and R@10, text-to-image, ``strict`` protocol (only the query's own image
counts), averaged over the folds; the per-fold numbers are kept in the file.
"""

from __future__ import annotations

import datetime as _dt
import functools
import json
import math
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import DataError
from ..io import atomic_write
from ..metrics import recall_at_k
from . import NORMALIZATIONS, PAPER_ALPHA, Candidates, FusionSettings, rank_candidates

CALIBRATION_FILE = "calibration.json"
DEFAULT_ALPHAS = tuple(round(i * 0.05, 2) for i in range(21))
OBJECTIVE = "mean of R@1/5/10, text-to-image, strict protocol, mean over folds"
FORMAT = 1
_CARD_START, _CARD_END = "<!-- calibration:start -->", "<!-- calibration:end -->"


@dataclass
class CalibrationSettings:
    """How ``fit`` fits: the folds, the alpha grid and the normalisations tried."""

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


@dataclass
class Fold:
    """One prepared fold: its text-to-image candidates (caption scores set, as deep as the largest K), the
    coarse rows (the stage-1 ranking) and the relevant rows of each query per protocol."""

    candidates: Candidates
    deep_rows: np.ndarray
    relevant: dict[str, list[list[int]]]
    images: int
    captioner: str
    extra: dict[str, Any] = field(default_factory=dict)


# -- folds -------------------------------------------------------------------------------------------------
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
    if any(q.source_image is None for q in dataset.queries):
        raise DataError(f"dataset {dataset.name!r}: calibration needs queries written for gallery images "
                        "(a captions JSONL split)")
    picks = [i for i, q in enumerate(dataset.queries) if q.source_image in keep]
    return Dataset(name, [image for image in dataset.images if image.image_id in keep], [dataset.queries[i] for i in picks],
                   {p: [sets[i] & keep for i in picks] for p, sets in dataset.relevance.items()}, dataset.default_protocol,
                   dataset.root)


# -- fitting -----------------------------------------------------------------------------------------------
def _recalls(fold: Fold, alpha: float, normalization: str, ks: Sequence[int]) -> dict[str, dict[str, dict[str, float]]]:
    """{stage: {protocol: {R@K: ..}}} of the coarse and the fused ranking of one fold."""
    fused = rank_candidates(fold.candidates, alpha, normalization).rows
    out: dict[str, dict[str, dict[str, float]]] = {"coarse": {}, "reranked": {}}
    for protocol, relevant in fold.relevant.items():
        for stage, rows in (("coarse", fold.deep_rows), ("reranked", fused)):
            result = recall_at_k(rows, relevant, ks)
            out[stage][protocol] = {f"R@{k}": round(float(result.recalls[k]), 4) for k in ks}
    return out


def _objective(recalls: dict[str, float]) -> float:
    return float(np.mean(list(recalls.values())))


def fit(folds: Sequence[Fold], settings: CalibrationSettings, key: dict[str, Any], data: str,
        paper_normalization: str = "auto") -> CalibrationResult:
    """Choose alpha and normalisation by the mean objective over ``folds`` (ties: the earlier normalisation
    of ``settings.normalizations``, then the smaller alpha).

    Args:
        folds: the prepared folds (``cgrs.pipeline.evaluate.calibrate`` makes them).
        settings: alpha grid, normalisations, Ks, protocol.
        key: what the calibration is valid for (``calibration_key``).
        data: ``<dataset>:<split>``, for the record.
        paper_normalization: the normalisation the paper's alpha is reported with.
    Returns:
        the ``CalibrationResult`` (write it with ``write_calibration``).
    """
    alphas, ks, protocol = [float(a) for a in settings.alphas], tuple(settings.ks), settings.protocol
    grid = {n: np.array([[_objective(_recalls(f, a, n, ks)["reranked"][protocol]) for a in alphas] for f in folds])
            for n in settings.normalizations}
    means = {n: grid[n].mean(axis=0) for n in settings.normalizations}
    best_norm = max(settings.normalizations, key=lambda n: (means[n].max(), -settings.normalizations.index(n)))
    best_j = int(np.argmax(means[best_norm]))
    alpha = alphas[best_j]
    records, objectives = [], defaultdict(list)
    for f, fold in enumerate(folds):
        chosen, paper = _recalls(fold, alpha, best_norm, ks), _recalls(fold, PAPER_ALPHA, paper_normalization, ks)
        record = {"fold": f + 1, "images": fold.images, "queries": len(fold.candidates), "captioner": fold.captioner,
                  "coarse": chosen["coarse"], "chosen": chosen["reranked"], "paper_alpha": paper["reranked"]}
        records.append(record)
        for stage in ("coarse", "chosen", "paper_alpha"):
            objectives[stage].append(_objective(record[stage][protocol]))

    def stats(values: list[float]) -> dict[str, float]:
        arr = np.asarray(values, dtype=float)
        se = float(arr.std(ddof=1) / math.sqrt(len(arr))) if len(arr) > 1 else 0.0
        return {"mean": round(float(arr.mean()), 4), "se_over_folds": round(se, 4)}

    diff = (lambda a, b: stats([x - y for x, y in zip(objectives[a], objectives[b])]))
    summary = {
        "objective": OBJECTIVE, **{stage: stats(values) for stage, values in objectives.items()},
        "chosen_minus_coarse": diff("chosen", "coarse"), "chosen_minus_paper_alpha": diff("chosen", "paper_alpha"),
        "mean_recall": {stage: {p: {f"R@{k}": round(float(np.mean([r[stage][p][f"R@{k}"] for r in records])), 4)
                                    for k in ks} for p in records[0][stage]}
                        for stage in ("coarse", "chosen", "paper_alpha")},
    }
    name, _, split = data.rpartition(":")
    return CalibrationResult(
        key=key, alpha=alpha, normalization=best_norm, objective=round(float(means[best_norm][best_j]), 4),
        by_normalization={n: {"alpha": alphas[int(np.argmax(means[n]))], "objective": round(float(means[n].max()), 4)}
                          for n in settings.normalizations},
        grid={n: [round(float(v), 4) for v in means[n]] for n in settings.normalizations}, alphas=alphas,
        folds=records, summary=summary, data=name or data, split=split if name else "all",
        settings={**asdict(settings), "held_out_from_reference": any(f.extra.get("held_out") for f in folds)},
        created=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))


# -- resolving the fusion a command uses ---------------------------------------------------------------
def calibration_key(config, captioner, encoder, text_encoder_id: str) -> dict[str, Any]:
    """What a calibration is valid for: the triple's model ids plus the settings that change the fused lists.
    ``encoder``: the stage-1 encoder (``DualEncoder.model_id`` names its weights, not the compute precision,
    which ``auto`` picks per CPU) or that id."""
    prompt_hash = None if isinstance(captioner, str) else getattr(captioner, "prompt_hash", None)
    return {"encoder": encoder if isinstance(encoder, str) else encoder.model_id or encoder.id,
            "captioner": getattr(captioner, "id", captioner),
            "text_encoder": text_encoder_id, "rescorer": config.rescorer, "top_k": int(config.top_k),
            "caption_pooling": config.caption_pooling, "prompt_hash": prompt_hash}


def calibration_files(config, captioner) -> list[Path]:
    """Where a calibration of this captioner is looked up, first match wins: ``config.calibration`` alone
    when set; else the cache folder's file, then the one beside the captioner's reference set."""
    if getattr(config, "calibration", None) is not None:
        return [Path(config.calibration)]
    files = [Path(config.cache_dir) / CALIBRATION_FILE]
    folder = getattr(getattr(captioner, "reference", None), "folder", None)
    return files + ([Path(folder) / CALIBRATION_FILE] if folder is not None else [])


def load_calibrations(path: str | Path) -> list[dict[str, Any]]:
    """The entries of a calibration file ([] when it does not exist); parsed once per file version, so a
    server resolving the fusion per request reads nothing but the file's stat."""
    path = Path(path)
    try:
        stat = path.stat()
    except OSError:
        return []
    if not path.is_file():
        return []
    return [dict(e) for e in _parse(str(path), stat.st_mtime_ns, stat.st_size)]


@functools.lru_cache(maxsize=32)
def _parse(file: str, _mtime_ns: int, _size: int) -> tuple[dict[str, Any], ...]:
    path = Path(file)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not a calibration file ({exc}); rerun `cgrs calibrate` or delete the file") from exc
    entries = doc.get("entries") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and isinstance(e.get("key"), dict) for e in entries):
        raise DataError(f"{path}: field 'entries' must be a list of calibrations with a 'key'; rerun `cgrs calibrate`")
    return tuple(entries)


def resolve_fusion(config, captioner, encoder, text_encoder_id: str, alpha: float | None = None) -> FusionSettings:
    """The alpha and normalisation to fuse with, and where they came from.

    Args:
        config: the ``PipelineConfig`` (its ``alpha``, ``normalization``, ``calibration``, ``cache_dir``).
        captioner: the ``Captioner`` (its id, prompt hash and reference folder), or its id.
        encoder: the stage-1 encoder (or its model id); text_encoder_id: the sentence encoder's id.
        alpha: an explicit alpha (a call's or a request's); None: ``config.alpha``, else calibrated.

    Returns:
        ``FusionSettings``: an explicit alpha comes with ``config.normalization``; a calibrated alpha with the
        normalisation it was fitted with (or, for a configured normalisation other than ``auto``, the best
        alpha of that one); else the paper's 0.3. ``auto`` is resolved per candidate list by the ranking core.

    Example:
        >>> from cgrs.pipeline import PipelineConfig
        >>> resolve_fusion(PipelineConfig(alpha=0.5), "openai:gpt-4o", "lite:x", "minilm:y").source
        'set explicitly'
    """
    alpha = config.alpha if alpha is None else alpha
    if alpha is not None:
        return FusionSettings(float(alpha), config.normalization, "set explicitly")
    key = calibration_key(config, captioner, encoder, text_encoder_id)
    other_top_k = set()
    for path in calibration_files(config, captioner):
        for entry in load_calibrations(path):
            if entry["key"] == key:
                name = "caption transfer" if key["captioner"].startswith("retrieval:") else key["captioner"].split("?")[0]
                if config.normalization == "auto":
                    return FusionSettings(float(entry["alpha"]), str(entry["normalization"]), f"calibrated for {name}", str(path))
                best = entry.get("by_normalization", {}).get(config.normalization)
                if best is not None:
                    return FusionSettings(float(best["alpha"]), config.normalization,
                                          f"calibrated for {name} with normalisation {config.normalization}", str(path))
            elif {**entry["key"], "top_k": key["top_k"]} == key:
                other_top_k.add(int(entry["key"]["top_k"]))
    why = (f"calibrated only for top_k {', '.join(map(str, sorted(other_top_k)))}, not {key['top_k']}" if other_top_k
           else "no calibration for this captioner")
    return FusionSettings(PAPER_ALPHA, config.normalization, f"the paper's default: {why}")


def write_calibration(result: CalibrationResult, path: str | Path, card: str | Path | None = None) -> Path:
    """Add ``result`` to the calibration file (replacing an entry with the same key) and update the
    calibration section of the model card beside it (``MODEL_CARD.md`` next to a reference set, else
    ``<file>.md``). Returns the file written."""
    path = Path(path)
    entries = [e for e in load_calibrations(path) if e["key"] != result.key]
    entries.append(result.to_json())
    atomic_write(path, json.dumps({"format": FORMAT, "entries": entries}, indent=1) + "\n")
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
