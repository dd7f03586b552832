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

import functools
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

from ..encoders.lite import without_precision
from ..errors import DataError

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
    normalization: str       # none | minmax | zscore | auto (auto: resolved per candidate list by the ranking core)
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
def calibration_key(config, captioner, encoder_id: str, text_encoder_id: str) -> dict[str, Any]:
    """What a calibration is valid for: the triple's ids plus the settings that change the fused lists. The
    encoder id drops its compute-precision tag: the precision ``auto`` picks depends on the CPU, and the
    reduced-precision embeddings stay within cosine 0.999 of fp32, so a calibration holds for each."""
    captioner_id = captioner if isinstance(captioner, str) else captioner.id
    prompt_hash = None if isinstance(captioner, str) else getattr(captioner, "prompt_hash", None)
    return {"encoder": without_precision(encoder_id), "captioner": _base_captioner_id(captioner_id), "text_encoder": text_encoder_id,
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
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON in the calibration file ({exc.msg} at line {exc.lineno}); "
                        "rerun `cgrs calibrate` or delete the file") from exc
    entries = doc.get("entries") if isinstance(doc, dict) else None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and isinstance(e.get("key"), dict) for e in entries):
        raise DataError(f"{path}: field 'entries' must be a list of calibrations with a 'key'; rerun `cgrs calibrate`")
    return tuple(entries)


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
        ``FusionSettings(alpha, normalization, source)``; ``normalization`` may be ``auto``, which the ranking
        core resolves per candidate list (min-max for rescored candidates, none for cosines).

    Example:
        >>> from cgrs.pipeline import PipelineConfig
        >>> resolve_fusion(PipelineConfig(alpha=0.5), "openai:gpt-4o", "lite:x", "minilm:y").source
        '--alpha/config'
    """
    if config.alpha is not None:
        return FusionSettings(float(config.alpha), config.normalization, "--alpha/config")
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
    return FusionSettings(PAPER_ALPHA, config.normalization, source)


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
