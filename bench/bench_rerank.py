"""Rerank cost per query, excluding the query's own encoding (target: under 1 ms).

What is timed is the rerank step of the ranking core: for each query, the caption-score lookup over its top 20
(``Pipeline.semantic_scores``) and the fusion + re-sort (``cgrs.fusion.rank_candidates``)
candidates (cached caption embeddings, cosine with the query's sentence embedding; max over lines
with ``caption_pooling = max``), the fusion ``a * s_coarse + (1 - a) * s_sem`` and the re-sort. The
stage-1 candidates come from a real exact search over a random 51,355 x 256 gallery; caption
embeddings are random unit 384-d vectors (MiniLM's size), all cached before timing, as they are
after the first query touches an image. Writes bench/results/rerank.md.

    python bench/bench_rerank.py
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _search_common import load_average, random_gallery, software, table, timeit  # noqa: E402
from cgrs.data.dataset import GalleryImage  # noqa: E402
from cgrs.fusion import rank_candidates  # noqa: E402
from cgrs.index import ExactIndex  # noqa: E402
from cgrs.pipeline import Pipeline, PipelineConfig  # noqa: E402
from cgrs.pipeline.core import GalleryIndex  # noqa: E402
from common import write_section  # noqa: E402

N, D, D_TEXT, TOP_K, N_QUERIES = 51_355, 256, 384, 20, 1000


def setup(pooling: str, lines: int, normalization: str):
    gallery_vectors = random_gallery(N, D, seed=1)
    images = []
    for i in range(N):
        image = GalleryImage(f"img{i:06d}", Path(f"/nonexistent/{i}.jpg"))
        image.__dict__["key"] = f"key{i:06d}"  # content hash stand-in (no file to hash)
        images.append(image)
    index = ExactIndex()
    index.build(gallery_vectors)
    gallery = GalleryIndex(images, gallery_vectors, index)
    pipe = Pipeline(PipelineConfig(caption_pooling=pooling, normalization=normalization, top_k=TOP_K))
    rng = np.random.default_rng(3)
    for image in images:
        v = rng.standard_normal((lines, D_TEXT)).astype(np.float32)
        pipe._caption_vectors[image.key] = v / np.linalg.norm(v, axis=1, keepdims=True)
    query_image = random_gallery(N_QUERIES, D, seed=4)
    candidates = pipe.coarse(gallery, query_image, [""] * N_QUERIES, use_rescorer=False)
    query_text = random_gallery(N_QUERIES, D_TEXT, seed=5)
    return pipe, gallery, candidates, query_text


def rerank(pipe, query_text, gallery, candidates, normalization: str):
    """What the ranking core does after stage 1 and captioning: caption scores, fusion, re-sort."""
    candidates.caption = pipe.semantic_scores(query_text, gallery, candidates.rows)
    return rank_candidates(candidates, 0.3, normalization)


def measure(pooling: str, lines: int, normalization: str) -> dict:
    pipe, gallery, candidates, query_text = setup(pooling, lines, normalization)
    batched = timeit(lambda: rerank(pipe, query_text, gallery, candidates, normalization), repeat=5)
    singles = [candidates.select(slice(q, q + 1)) for q in range(200)]

    def one_at_a_time():
        for q, c in enumerate(singles):
            rerank(pipe, query_text[q:q + 1], gallery, c, normalization)

    one = timeit(one_at_a_time, repeat=5)
    t0 = time.perf_counter()
    for _ in range(3):
        pipe.semantic_scores(query_text, gallery, candidates.rows)
    lookup = (time.perf_counter() - t0) / 3
    return {"pooling": f"{pooling} ({lines} line{'s' if lines > 1 else ''})", "normalization": normalization,
            "batched_ms": batched["median"] * 1e3 / N_QUERIES, "single_ms": one["median"] * 1e3 / len(singles),
            "lookup_ms": lookup * 1e3 / N_QUERIES}


def main() -> None:
    parser = argparse.ArgumentParser(description="rerank cost per query")
    parser.add_argument("--name", default="rerank", help="results section bench/results/NAME.md "
                                                         "(e.g. rerank-epyc for a run on another machine)")
    name = parser.parse_args().name
    load_start = load_average()
    rows = []
    for pooling, lines, normalization in [("whole", 1, "none"), ("max", 3, "none"), ("whole", 1, "minmax")]:
        r = measure(pooling, lines, normalization)
        print(r, flush=True)
        rows.append([r["pooling"], r["normalization"], r["batched_ms"], r["single_ms"], r["lookup_ms"],
                     "yes" if max(r["batched_ms"], r["single_ms"]) < 1.0 else "NO"])
    load_end = load_average()
    from harness import idle_verdict, machine_info

    verdict = idle_verdict(tuple(float(x) for x in load_start.split("/")), tuple(float(x) for x in load_end.split("/")))
    body = "\n".join([
        f"Software: {software()}. Load average {load_start} at start, {load_end} at the end: **{verdict}**.",
        "",
        f"Caption scores + fusion + re-sort (`rank_candidates`) over the top {TOP_K} stage-1 candidates of each of {N_QUERIES:,} queries on a "
        f"{N:,}-image gallery; cached {D_TEXT}-d caption embeddings; alpha 0.3. Batched: all queries in one "
        "call; one at a time: 200 single-query calls. The query's own encoding (sentence encoder) is not "
        "included; the caption-score lookup is also shown alone.",
        "",
        table(["caption pooling", "coarse normalisation", "ms / query (batched)", "ms / query (one at a time)",
               "of which caption-score lookup (batched)", "< 1 ms"], rows),
    ])
    cpu = machine_info()["cpu"]
    path = write_section(name, "Rerank cost per query (issue 2)" + ("" if name == "rerank" else f", {cpu}"), body)
    print(body)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
