"""Fill a ``ReportData`` from ``prepare()``'s output, and the one-call report of ``cgrs evaluate --report``."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from ..data import normalize_sentence
from ..fusion.calibration import image_class
from ..metrics import first_hit_ranks, recall_at_k
from .html import write_report
from .model import QueryExample, RankedImage, ReportData

SHOW = 5                      # thumbnails per row (the paper's qualitative figure shows five)
MAX_CLASSES = 60              # per-class recall only when the ids name few classes (UCM: 21)


def pick_queries(coarse_rank: np.ndarray, final_rank: np.ndarray, sample: int, seed: int = 0,
                 groups: Sequence[str] | None = None) -> list[tuple[int, str]]:
    """Up to ``sample`` query numbers with a note each: a third where reranking moved the first relevant
    image up, a third where it moved it down, the rest at random; deterministic for a seed.

    ``coarse_rank`` / ``final_rank``: 0-based first-relevant rank of each query (-1: not in the list);
    ``groups``: e.g. each query's source image: queries of a group not yet shown are preferred."""
    rng = np.random.default_rng(seed)
    depth = 1 + int(max(coarse_rank.max(initial=0), final_rank.max(initial=0)))
    c = np.where(coarse_rank < 0, depth, coarse_rank)
    f = np.where(final_rank < 0, depth, final_rank)
    up, down = np.flatnonzero(f < c), np.flatnonzero(f > c)
    chosen: list[int] = []
    seen: set[str] = set()

    def take(pool: np.ndarray, n: int) -> None:
        order = [int(q) for q in rng.permutation(pool) if int(q) not in chosen]
        for _ in range(min(n, len(order))):
            q = next((q for q in order if groups is None or groups[q] not in seen), order[0])
            order.remove(q)
            chosen.append(q)
            if groups is not None:
                seen.add(groups[q])

    take(up, sample // 3)
    take(down, sample // 3)
    take(np.arange(len(c)), max(0, min(sample, len(c)) - len(chosen)))

    def note(q: int) -> str:
        name = lambda r: "not in the list" if r == depth else f"rank {r + 1}"  # noqa: E731
        if f[q] != c[q]:
            return f"reranking moved the first relevant image {'up' if f[q] < c[q] else 'down'}: {name(c[q])} -> {name(f[q])}"
        return f"first relevant image unchanged at {name(c[q])}" if c[q] < depth else "no relevant image in the candidates"

    return [(int(q), note(int(q))) for q in sorted(chosen)]


def per_class_recall(hit_ranks: Mapping[str, np.ndarray], query_classes: Sequence[str],
                     ks: Sequence[int]) -> dict[str, dict[str, dict[str, float]]]:
    """class -> stage -> ``{"R@K": percent}`` from each stage's 0-based first-hit ranks (-1: missed)."""
    classes = np.asarray(query_classes, dtype=object)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for cls in dict.fromkeys(query_classes):
        members = {stage: ranks[classes == cls] for stage, ranks in hit_ranks.items()}
        out[cls] = {stage: {f"R@{k}": float(100 * np.mean((r >= 0) & (r < k))) for k in ks} for stage, r in members.items()}
    return out


def unique_sentences(dataset) -> np.ndarray:
    """Per query: whether its sentence is the caption of one image only (a sentence shared by several
    images makes each of them an equally right answer, while the strict protocol counts one)."""
    keys = [normalize_sentence(q.text) for q in dataset.queries]
    owners: dict[str, set[str]] = defaultdict(set)
    for key, query in zip(keys, dataset.queries):
        owners[key].add(query.source_image or query.query_id)
    return np.array([len(owners[key]) == 1 for key in keys], dtype=bool)


def report_data_from_prepared(pipeline, prep, sweep=None, sample: int = 12, title: str | None = None,
                              classes: Mapping[str, str] | None = None, seed: int = 0) -> ReportData:
    """The report's data from ``prepare()``'s ``Prepared``, at the pipeline's fusion (``report_from``).

    Args:
        pipeline: the ``Pipeline`` that prepared ``prep`` (its captions come from its store).
        prep: ``cgrs.pipeline.evaluate.prepare(...)``'s result (image to text too when it holds that direction).
        sweep: an alpha ``SweepResult`` to plot, or None.
        sample: how many queries to show.
        title: the page title (default: the dataset's name).
        classes: image id -> class (default: the id's prefix, e.g. UCM's ``harbor12`` -> ``harbor``).
        seed: the query sample's seed.

    Returns:
        a ``ReportData`` for ``write_report``.
    """
    from ..pipeline.evaluate import report_from

    dataset, gallery = prep.dataset, prep.gallery
    evaluation = report_from(pipeline, prep)
    ranked = prep.rank_t2i(evaluation.fusion["alpha"], evaluation.fusion["normalization"])
    deep = prep.t2i_itc.rows    # reranked: the re-ranked top-K, then the rest in coarse order
    stages_rows = {"coarse": deep, **({"rescored": prep.t2i.rows} if prep.t2i.rescored else {}), "reranked": ranked.rows}

    curve_ks = list(range(1, deep.shape[1] + 1))
    curves = {protocol: {stage: [float(v) for v in recall_at_k(rows, dataset.relevant_indices(protocol), curve_ks).recalls.values()]
                         for stage, rows in stages_rows.items()} for protocol in dataset.protocols}

    protocol = dataset.default_protocol or (dataset.protocols[0] if dataset.protocols else "")
    relevant = dataset.relevant_indices(protocol) if protocol else [[] for _ in dataset.queries]
    hit_ranks = {stage: first_hit_ranks(rows, relevant) for stage, rows in stages_rows.items()}

    class_of = dict(classes) if classes else {i: image_class(i) for i in gallery.ids}
    per_class: dict[str, dict[str, dict[str, float]]] = {}
    if protocol and 1 < len(set(class_of.values())) <= MAX_CLASSES:
        sources = [query.source_image or (gallery.ids[rel[0]] if rel else None) for query, rel in zip(dataset.queries, relevant)]
        per_class = per_class_recall(hit_ranks, [class_of.get(source, "?") for source in sources], prep.ks)

    unique = unique_sentences(dataset)
    pool = np.flatnonzero(unique) if unique.sum() >= min(sample, len(unique)) else np.arange(len(unique))
    base = "rescored" if prep.t2i.rescored else "coarse"
    sources = [q.source_image or q.query_id for q in dataset.queries]
    examples = []
    for i, note in pick_queries(hit_ranks[base][pool], hit_ranks["reranked"][pool], sample, seed, [sources[q] for q in pool]):
        q = int(pool[i])
        rel, rows = set(relevant[q]), ranked.rows[q].tolist()
        shown = [j for j in range(len(rows)) if j < SHOW or ranked.coarse_rank[q, j] <= SHOW]
        captions = dict(zip(shown, pipeline.captions_for([gallery.images[rows[j]] for j in shown])))
        hits = ranked.hits(q, gallery.ids, [captions.get(j) for j in range(len(rows))])
        items = [RankedImage(hit, row in rel, Path(gallery.images[row].path)) for hit, row in zip(hits, rows)]
        examples.append(QueryExample(dataset.queries[q].query_id, dataset.queries[q].text, [gallery.ids[r] for r in relevant[q]],
                                     sorted(items, key=lambda item: item.hit.coarse_rank)[:SHOW], items[:SHOW], note))
    among = (f"the {len(pool)} of {len(unique)} queries whose sentence is the caption of one image only (a sentence "
             "several images share makes each of them a right answer)" if len(pool) < len(unique) else f"all {len(unique)} queries"
             + ("" if unique.all() else f" (only {int(unique.sum())} have a sentence that is the caption of one image only)"))
    moved = bool((hit_ranks[base][pool] != hit_ranks["reranked"][pool]).any())
    sampling = (f"{len(examples)} queries drawn from {among}" + (": a third where reranking moved the first relevant image up, "
                "a third where it moved it down, the rest" if moved else ",") + f" at random (seed {seed}), one per source image where possible.")
    cfg = pipeline.config
    return ReportData(
        title=title or f"cgrs report: {dataset.name}", evaluation=evaluation,
        models={"encoder": pipeline.encoder.id, "captioner": pipeline.captioner.id, "sentence encoder": pipeline.text_encoder.id,
                **({"rescorer": cfg.rescorer} if cfg.rescorer else {})},
        top_k=int(prep.t2i.reranked or prep.t2i.rows.shape[1]), curve_ks=curve_ks, curves=curves, per_class=per_class,
        per_class_protocol=protocol if per_class else "", sweep=sweep, examples=examples, relevance_protocol=protocol,
        sampling=sampling)


def report_from_prepared(pipeline, prep, out_dir: str | Path, sweep=None, sample: int = 12, **options) -> Path:
    """Write the HTML report of ``prepare()``'s output into ``out_dir``; returns ``out_dir/index.html``.

    Example:
        >>> prep = prepare(pipe, dataset, directions=("text_to_image",))  # doctest: +SKIP
        >>> report_from_prepared(pipe, prep, "report/")  # doctest: +SKIP
    """
    return write_report(report_data_from_prepared(pipeline, prep, sweep, sample, **options), out_dir)


def sweep_for(pipeline, prep, alphas: Sequence[float] | None = None):
    """The alpha sweep (a ``SweepResult``) over prepared candidates, at the pipeline's normalisation."""
    from ..pipeline.evaluate import sweep_alpha

    alphas = [round(i * 0.05, 2) for i in range(21)] if alphas is None else [float(a) for a in alphas]
    return sweep_alpha(pipeline, prep.dataset, alphas, prep.ks, prepared=prep)


def write_evaluation_report(pipeline, prep, out_dir: str | Path, sample: int = 12) -> Path:
    """``cgrs evaluate --report DIR``: the report of the evaluation's ``Prepared`` result (no second
    preparation), with the alpha sweep at the fusion's normalisation."""
    return report_from_prepared(pipeline, prep, out_dir, sweep_for(pipeline, prep), sample)
