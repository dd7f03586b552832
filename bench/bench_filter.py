"""Filtered stage-1 search: a 1% row mask against the unfiltered search, beside FAISS IndexFlatIP with an
ID selector (issue 22: "a filtered search on 1,000,000 x 256 rows with a 1% mask is no slower than an
unfiltered one").

Random unit rows (1,000,000 x 256) and 1,000 random unit queries, k = 10; the mask allows a random 1% of
the rows. cgrs ``exact`` (precision auto) searches with ``mask=`` (the allowed rows gathered and
searched as a gallery of their own); FAISS IndexFlatIP with ``SearchParameters(sel=IDSelectorBitmap)``.
"batched": the 1,000 queries in one call; "one query": a loop of single-query calls. The four methods are
interleaved over rounds (bench/harness.py); "filtered / unfiltered" is the median of per-round ratios
(> 1: the filtered search is faster). Both filtered answers are checked against brute force over the
allowed rows.

    python bench/bench_filter.py            # the idle run (1,000,000 rows; about 5 minutes on 2 cores)
    python bench/bench_filter.py --quick    # a smoke run: 100,000 rows, 200 queries, 2 rounds

Writes bench/results/filter.md and bench/results/filter.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _search_common import random_gallery, table  # noqa: E402
from cgrs.index import ExactIndex  # noqa: E402
from common import RESULTS, stamp  # noqa: E402
from harness import header_markdown, interleaved, load_average, machine_info, ratio  # noqa: E402

K = 10


def allowed_top_k(queries: np.ndarray, gallery: np.ndarray, mask: np.ndarray, k: int) -> np.ndarray:
    """Brute force over the allowed rows: their k best per query (float64 products)."""
    rows = np.flatnonzero(mask)
    scores = queries.astype(np.float64) @ gallery[rows].astype(np.float64).T
    return rows[np.argsort(-scores, axis=1, kind="stable")[:, :k]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke run: 100,000 rows, 200 queries, 2 rounds")
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--fraction", type=float, default=0.01, help="share of rows the mask allows")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--single", type=int, default=20, help="single-query calls per round")
    parser.add_argument("--out", type=Path, default=RESULTS / "filter", help="results path without suffix")
    args = parser.parse_args()
    import faiss

    info, before = machine_info(), load_average()
    n = 100_000 if args.quick else args.rows
    n_queries, rounds = (200, 2) if args.quick else (1000, args.rounds)
    gallery = random_gallery(n, 256, seed=1)
    queries = random_gallery(n_queries, 256, seed=2)
    mask = np.random.default_rng(3).random(n) < args.fraction
    exact = ExactIndex()
    exact.build(gallery)
    flat = faiss.IndexFlatIP(gallery.shape[1])
    flat.add(gallery)
    bitmap = np.packbits(mask, bitorder="little")
    selector = faiss.IDSelectorBitmap(len(bitmap), faiss.swig_ptr(bitmap))
    params = faiss.SearchParameters(sel=selector)
    methods = {"cgrs exact": lambda q: exact.search(q, K)[1],
               "cgrs exact, mask": lambda q: exact.search(q, K, mask=mask)[1],
               "FAISS IndexFlatIP": lambda q: flat.search(q, K)[1],
               "FAISS IndexFlatIP, IDSelectorBitmap": lambda q: flat.search(q, K, params=params)[1]}
    truth = allowed_top_k(queries, gallery, mask, K)
    agree = {name: float(np.mean([set(a) == set(b) for a, b in zip(methods[name](queries).tolist(), truth.tolist())]))
             for name in ("cgrs exact, mask", "FAISS IndexFlatIP, IDSelectorBitmap")}
    ones = queries[:args.single]
    batched = interleaved({name: (lambda fn=fn: fn(queries)) for name, fn in methods.items()}, rounds=rounds)
    single = interleaved({name: (lambda fn=fn: [fn(ones[i:i + 1]) for i in range(len(ones))])
                          for name, fn in methods.items()}, rounds=rounds)
    after = load_average()
    rows = []
    for name, plain in (("cgrs exact, mask", "cgrs exact"), ("FAISS IndexFlatIP, IDSelectorBitmap", "FAISS IndexFlatIP")):
        for label, timing, per in (("batched", batched, 1), ("one query", single, len(ones))):
            rows.append([name, label, timing["medians"][plain] * 1e3 / per, timing["medians"][name] * 1e3 / per,
                         ratio(timing, name, plain), ratio(timing, name, "FAISS IndexFlatIP, IDSelectorBitmap"),
                         agree[name]])
    body = "\n".join(header_markdown(info, before, after) + [
        "",
        f"{n:,} x 256 random unit rows, {n_queries:,} random unit queries, k = {K}; the mask allows "
        f"{int(mask.sum()):,} rows ({args.fraction:.0%}, at random). batched: all queries in one call; one query: "
        f"{len(ones)} single-query calls (ms per call). Methods interleaved over {rounds} rounds; ratios are "
        "medians of per-round ratios. cgrs exact: precision auto (" + ", ".join(
            f"{k} {v}" for k, v in exact.describe()["scan"].items()) + "); a mask allowing at most 1/8 of the rows "
        "gathers them. \"same set\": share of queries whose filtered top-10 set equals brute force over the "
        "allowed rows.",
        "",
        table(["filtered method", "calls", "unfiltered ms", "filtered ms", "filtered / unfiltered (> 1: faster)",
               "x FAISS filtered", "same set"], rows),
    ])
    title = f"## Filtered stage-1 search (issue 22), {info['cpu']}" + (" -- quick smoke run" if args.quick else "")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(f"{title}\n\nDate: {stamp()}.\n\n{body}\n")
    args.out.with_suffix(".json").write_text(json.dumps(
        {"date": stamp(), "quick": args.quick, "machine": info, "load_before": before, "load_after": after,
         "rows": n, "queries": n_queries, "allowed": int(mask.sum()), "times_batched": batched["times"],
         "times_single": single["times"], "same_set": agree}, indent=1))
    print(body)
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
