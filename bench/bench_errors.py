"""Where the strict text-to-image misses of the embedded default come from (UCM-Captions val).

    python bench/bench_errors.py [--data ../shared/data/ucm_captions] [--split val]

UCM-Captions has 21 land-use classes (the ``class`` field of its captions JSONL), about 10 images
each in val. A strict miss at rank 1 is either the wrong class or another image of the right
class; the split between the two says which stage can still gain: a wrong class is a stage-1
failure, another image of the same class needs instance detail (counts, colours, surroundings),
which is what the paper's per-image VLM captions add.
"""

from __future__ import annotations

import json
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from cgrs.data import read_captions_jsonl
from cgrs.metrics.ceiling import ceiling_shares, strict_ceiling
from cgrs.pipeline import Pipeline, PipelineConfig
from cgrs.pipeline.evaluate import prepare
from common import ucm_split_args, write_section


def image_classes(data_dir: Path, dataset) -> list[str]:
    """The land-use class of each gallery image, in gallery order (from the JSONL's ``class`` field)."""
    path = data_dir / "captions.jsonl" if data_dir.is_dir() else data_dir
    by_file = {}
    with open(path, encoding="utf-8") as handle:
        for line in handle:
            if line.strip():
                record = json.loads(line)
                by_file[Path(record["image"]).stem] = record.get("class") or Path(record["image"]).stem.rstrip("0123456789")
    return [by_file[Path(image.path).stem] for image in dataset.images]


def per_query_ceiling(dataset) -> np.ndarray:
    """Each query's share of the maximum achievable strict R@1 (``cgrs.metrics.ceiling.ceiling_shares``).

    For each sentence the best system ranks first the image with the most copies of it; its mean over
    any set of queries (a class) is that set's share of the maximum.
    """
    return ceiling_shares(dataset, 1)


def breakdown(top1: np.ndarray, own: np.ndarray, classes: np.ndarray) -> dict[str, float]:
    """Percent of queries: hit, miss in the right class, miss in another class."""
    hit = top1 == own
    same = classes[top1] == classes[own]
    return {"hit": 100 * hit.mean(), "same class": 100 * (same & ~hit).mean(), "other class": 100 * (~same).mean()}


def main() -> None:
    args = ucm_split_args(__doc__)
    data = read_captions_jsonl(args.data, split=args.split)
    classes = np.array(image_classes(args.data, data))
    own = np.array([data.image_index[q.source_image] for q in data.queries])
    with tempfile.TemporaryDirectory() as cache:
        pipe = Pipeline(PipelineConfig(cache_dir=Path(cache)))
        prep = prepare(pipe, data, directions=("text_to_image",))
        fusion = pipe.fusion_settings()
        reranked = prep.rank_t2i(fusion.alpha, fusion.normalization).rows
        stages = {"coarse": prep.t2i_itc.rows[:, 0], f"reranked (alpha {fusion.alpha})": reranked[:, 0]}
        encoder_id, captioner_id = pipe.encoder.id, pipe.captioner.id
    ceiling = strict_ceiling(data, (1,))[1]
    assert abs(100 * per_query_ceiling(data).mean() - ceiling) < 1e-6
    rows = ["| stage | R@1 (hit) | miss, same class | miss, other class |", "|---|---|---|---|"]
    for name, top1 in stages.items():
        b = breakdown(top1, own, classes)
        rows.append(f"| {name} | {b['hit']:.2f} | {b['same class']:.2f} | {b['other class']:.2f} |")

    best = per_query_ceiling(data)
    per_class: dict[str, list[int]] = defaultdict(list)
    for q, row in enumerate(own):
        per_class[classes[row]].append(q)
    table = ["| class | queries | R@1 coarse | R@1 reranked | top-1 in class (coarse) | max. achievable R@1 |",
             "|---|---|---|---|---|---|"]
    coarse1, rerank1 = stages["coarse"], list(stages.values())[1]
    for name in sorted(per_class):
        qs = np.array(per_class[name])
        cap = 100 * best[qs].mean()
        table.append(f"| {name} | {len(qs)} | {100 * (coarse1[qs] == own[qs]).mean():.1f} | "
                     f"{100 * (rerank1[qs] == own[qs]).mean():.1f} | "
                     f"{100 * (classes[coarse1[qs]] == classes[own[qs]]).mean():.1f} | {cap:.1f} |")
    body = "\n".join([
        f"Embedded default (encoder `{encoder_id}`, captioner `{captioner_id}`), {len(data.queries)} queries, "
        f"{len(data.images)} images, {len(per_class)} classes; strict protocol, text-to-image, rank 1. "
        f"The maximum achievable strict R@1 is {ceiling:.2f} (duplicate captions).",
        "", *rows, "",
        "Nearly every miss is another image of the right class: stage 1 already finds the class, and what is "
        "left is instance detail inside it. Caption transfer gives an image the captions of similar *training* "
        "images, mostly of the same class, so it cannot separate images within a class; per-image captions "
        "from a VLM (the `openai` and `transformers` captioners) are what can.",
        "", "Per class:", "", *table,
    ])
    print(write_section("errors", f"Where the misses are: UCM-Captions {args.split}", body))


if __name__ == "__main__":
    main()
