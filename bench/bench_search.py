"""Stage-1 search throughput: cgrs exact search vs numpy brute force vs FAISS flat, in one run.

Random unit galleries of 51,355 x 256 (GeoText-1652's drone test gallery) and 1,000,000 x 256;
1,000 random unit queries, k = 10. Batched: all 1,000 queries in one call. One at a time: a loop
of single-query calls. The cgrs exact time is also split into its two parts, the similarity
product and the top-k selection (the same blocks, timed separately), which must not cost more than
the product. Writes bench/results/search.md.

    python bench/bench_search.py              # both galleries (about 3-4 minutes on 2 cores)
    python bench/bench_search.py --quick      # 51,355 only
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _search_common import load_average, random_gallery, software, table, timeit  # noqa: E402
from cgrs.index import ExactIndex  # noqa: E402
from cgrs.index.exact import DEFAULT_GALLERY_BLOCK, DEFAULT_QUERY_BATCH  # noqa: E402
from common import write_section  # noqa: E402

K = 10


def numpy_brute_force(queries: np.ndarray, gallery: np.ndarray, k: int, chunk: int = 1000) -> np.ndarray:
    """The textbook reference: full score matrix (``chunk`` queries at a time), argpartition, sort."""
    out = np.empty((len(queries), k), dtype=np.int64)
    for start in range(0, len(queries), chunk):
        scores = queries[start:start + chunk] @ gallery.T
        part = np.argpartition(-scores, k - 1, axis=1)[:, :k]
        order = np.argsort(-np.take_along_axis(scores, part, axis=1), axis=1)
        out[start:start + chunk] = np.take_along_axis(part, order, axis=1)
    return out


def split_product_topk(queries: np.ndarray, gallery: np.ndarray, k: int) -> tuple[float, float]:
    """Seconds spent in the similarity products and in the top-k selections of cgrs exact search
    (the same blocks and preallocated buffers as ``exact_search``, each part timed on its own)."""
    q = torch.from_numpy(queries)
    g = torch.from_numpy(gallery)
    product = select = 0.0
    rows = min(len(q), DEFAULT_QUERY_BATCH)
    buffer = torch.empty(rows * DEFAULT_GALLERY_BLOCK)
    with torch.inference_mode():
        for qs in range(0, len(q), DEFAULT_QUERY_BATCH):
            qb = q[qs:qs + DEFAULT_QUERY_BATCH]
            parts = []
            for start in range(0, len(g), DEFAULT_GALLERY_BLOCK):
                block = g[start:start + DEFAULT_GALLERY_BLOCK]
                scores = buffer[:len(qb) * len(block)].view(len(qb), len(block))
                t0 = time.perf_counter()
                torch.matmul(qb, block.T, out=scores)
                t1 = time.perf_counter()
                parts.append(torch.topk(scores, k, dim=1, sorted=False))
                t2 = time.perf_counter()
                product += t1 - t0
                select += t2 - t1
            t0 = time.perf_counter()
            torch.topk(torch.cat([p.values for p in parts], 1), k, dim=1)
            select += time.perf_counter() - t0
    return product, select


def bench_gallery(n: int, d: int, n_queries: int, single: int, repeat: int, warmup: int = 1) -> dict:
    import faiss

    gallery = random_gallery(n, d, seed=1)
    queries = random_gallery(n_queries, d, seed=2)
    exact = ExactIndex()
    exact.build(gallery)
    flat = faiss.IndexFlatIP(d)
    flat.add(gallery)
    methods = {
        "cgrs exact": lambda qs: exact.search(qs, K)[1],
        "FAISS IndexFlatIP": lambda qs: flat.search(qs, K)[1],
        "numpy brute force": lambda qs: numpy_brute_force(qs, gallery, K, chunk=1000 if n < 200_000 else 100),
    }
    truth = methods["numpy brute force"](queries)
    result = {"n": n, "d": d, "rows": []}
    for name, fn in methods.items():
        agree = float(np.mean([len(set(a) & set(b)) / K for a, b in zip(fn(queries), truth)]))
        batched = timeit(lambda: fn(queries), repeat=repeat, warmup=warmup)
        singles = queries[:single]
        one = timeit(lambda: [fn(singles[i:i + 1]) for i in range(len(singles))], repeat=repeat, warmup=warmup)
        result["rows"].append({"method": name, "batched_s": batched["median"], "batched_best_s": batched["best"],
                               "batched_qps": n_queries / batched["median"],
                               "single_ms": one["median"] * 1e3 / len(singles),
                               "single_qps": len(singles) / one["median"], "agree": agree})
        print(f"  {n:>9,} {name:<20} batched {n_queries / batched['median']:9.0f} q/s "
              f"(median {batched['median'] * 1e3:.0f} ms, best {batched['best'] * 1e3:.0f} ms); "
              f"one at a time {one['median'] * 1e3 / len(singles):.2f} ms/query; agreement {agree:.4f}", flush=True)
    splits = [split_product_topk(queries, gallery, K) for _ in range(repeat)]
    result["product_s"] = float(np.median([p for p, _ in splits]))
    result["topk_s"] = float(np.median([s for _, s in splits]))
    by = {r["method"]: r for r in result["rows"]}
    result["ratio_faiss_over_cgrs"] = by["FAISS IndexFlatIP"]["batched_s"] / by["cgrs exact"]["batched_s"]
    result["ratio_best"] = by["FAISS IndexFlatIP"]["batched_best_s"] / by["cgrs exact"]["batched_best_s"]
    print(f"  product {result['product_s'] * 1e3:.0f} ms, top-k {result['topk_s'] * 1e3:.0f} ms; "
          f"FAISS flat time / cgrs exact time = {result['ratio_faiss_over_cgrs']:.2f}", flush=True)
    return result


def render(results: list[dict], n_queries: int, single: dict[int, int], load_start: str, load_end: str) -> str:
    rows = []
    for r in results:
        for m in r["rows"]:
            rows.append([f"{r['n']:,} x {r['d']}", m["method"], m["batched_qps"], m["batched_s"] * 1e3,
                         m["single_qps"], m["single_ms"], m["agree"]])
    parts = [
        f"Software: {software()}. Load average (1/5/15 min) {load_start} at start, {load_end} at the end: "
        "**the 2 CPUs were shared with other jobs during the run**, so absolute numbers are noisy; the methods "
        "were measured alternately in the same run, so their ratios are the comparable figure.",
        "",
        f"Random unit galleries, {n_queries:,} random unit queries, k = {K}; median of 3 runs after a warm-up "
        "(51,355), one run (1,000,000). "
        "\"batched\": all queries in one call; \"one at a time\": a loop of single-query calls "
        f"({', '.join(f'{v} queries at {k:,}' for k, v in single.items())}). \"agreement\" is the overlap of the "
        "top-10 with numpy's (1.0 = same sets). cgrs exact: torch matmul over gallery blocks of "
        f"{DEFAULT_GALLERY_BLOCK:,} rows and query batches of {DEFAULT_QUERY_BATCH}, top-k per block, one merge.",
        "",
        table(["gallery", "method", "batched q/s", "batched ms (1,000 q)", "one-at-a-time q/s", "ms / query",
               "agreement"], rows),
        "",
        "Where the cgrs exact time goes (batched, the same blocks timed separately):",
        "",
        table(["gallery", "similarity product ms", "top-k selection ms", "top-k / product",
               "FAISS flat time / cgrs exact time (median)", "same, best runs"],
              [[f"{r['n']:,} x {r['d']}", r["product_s"] * 1e3, r["topk_s"] * 1e3, r["topk_s"] / r["product_s"],
                r["ratio_faiss_over_cgrs"], r["ratio_best"]] for r in results]),
        "",
        "A ratio above 1 means cgrs exact search is faster than FAISS flat.",
    ]
    return "\n".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="only the 51,355-image gallery")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    load_start = load_average()
    # The 1M gallery: one timed run per method (each takes tens of seconds), to keep the run near 5 minutes.
    sizes = [(51_355, 200, args.repeat, 1)] + ([] if args.quick else [(1_000_000, 10, 1, 0)])
    results = []
    for n, single, repeat, warmup in sizes:
        print(f"gallery {n:,} x 256", flush=True)
        results.append(bench_gallery(n, 256, 1000, single, repeat, warmup))
    body = render(results, 1000, {n: single for n, single, *_ in sizes}, load_start, load_average())
    path = write_section("search", "Stage-1 search throughput (issue 2)", body)
    print(body)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
