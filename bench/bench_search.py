"""Stage-1 search speed: FAISS IndexFlatIP vs cgrs ``exact`` in fp32 and at ``auto`` precision, in one run.

Galleries: random unit vectors of 51,355 x 256 (GeoText-1652's drone test gallery) and 1,000,000 x 256
with 1,000 random unit queries; real ``lite`` embeddings of the demo gallery with 1,000 of its captions
as text queries; the shipped UCM-Captions reference set (lite image embeddings, 1,000 caption
embeddings). k = 10. "batched": all queries in one call; "one query": a loop of single-query calls.
The methods are interleaved over rounds (bench/harness.py) and the speed-ups are medians of per-round
ratios. Every method's top-10 is compared with fp32 brute force (numpy float64 products rounded to
float32, equal scores the higher row first): "identical" is the share of queries whose ordered top-10
is the same. The run is marked "not idle" when the load average exceeds half the cores; only idle
runs are quoted in the README.

    python bench/bench_search.py            # all galleries (about 5-10 minutes on 2 idle cores)
    python bench/bench_search.py --quick    # a smoke run: small galleries, 2 rounds (about a minute)

Writes bench/results/search.md and bench/results/search.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _search_common import random_gallery, table  # noqa: E402
from cgrs.index import ExactIndex  # noqa: E402
from cgrs.index.exact import DEFAULT_GALLERY_BLOCK, DEFAULT_QUERY_BATCH, GROUP, REDUCED_MIN_VALUES  # noqa: E402
from common import RESULTS, stamp  # noqa: E402
from harness import header_markdown, interleaved, load_average, machine_info, ratio  # noqa: E402

K = 10
ROOT = HERE.parent
REFERENCE = ROOT / "src" / "cgrs" / "assets" / "reference"
DEMO = ROOT / "src" / "cgrs" / "assets" / "demo"


def fp32_brute_force(queries: np.ndarray, gallery: np.ndarray, k: int, block: int = 65_536,
                     chunk: int = 200) -> np.ndarray:
    """The reference top-k: float64 products rounded to float32, score descending, equal scores the higher
    gallery row first (the order exact search promises). The gallery is read in blocks of ``block`` rows
    (each converted to float64 once); each block keeps its best ``4k + 64`` per query, so the answer is
    exact unless more rows than that tie at the k-th place inside one block."""
    width = 4 * k + 64
    kept_s = np.empty((len(queries), 0), dtype=np.float32)
    kept_i = np.empty((len(queries), 0), dtype=np.int64)
    q64 = queries.astype(np.float64)
    for start in range(0, len(gallery), block):
        g64 = gallery[start:start + block].astype(np.float64)
        take = min(width, len(g64))
        part_s = np.empty((len(queries), take), dtype=np.float32)
        part_i = np.empty((len(queries), take), dtype=np.int64)
        for s in range(0, len(queries), chunk):
            scores = (q64[s:s + chunk] @ g64.T).astype(np.float32)
            idx = np.argpartition(-scores, take - 1, axis=1)[:, :take]
            part_s[s:s + chunk] = np.take_along_axis(scores, idx, axis=1)
            part_i[s:s + chunk] = idx + start
        kept_s, kept_i = np.concatenate([kept_s, part_s], 1), np.concatenate([kept_i, part_i], 1)
    out = np.empty((len(queries), k), dtype=np.int64)
    for q in range(len(queries)):
        order = np.lexsort((-kept_i[q], -kept_s[q]))[:k]
        out[q] = kept_i[q][order]
    return out


def identical(rows: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean(np.all(rows == truth, axis=1)))


def methods_for(gallery: np.ndarray):
    import faiss

    flat = faiss.IndexFlatIP(gallery.shape[1])
    flat.add(gallery)
    auto = ExactIndex(precision="auto")  # what users get: fp32, or a reduced copy on large galleries
    auto.build(gallery)
    scan = auto.describe()["scan"]
    name = f"cgrs exact auto (batch {scan['batch']}, one query {scan['1 query']})"
    methods = {"FAISS IndexFlatIP": lambda q: flat.search(q, K)[1], name: lambda q: auto.search(q, K)[1]}
    if set(scan.values()) != {"fp32"}:  # auto scans a reduced copy somewhere: plain fp32 beside it
        exact32 = ExactIndex(precision="fp32")
        exact32.build(gallery)
        methods["cgrs exact fp32"] = lambda q: exact32.search(q, K)[1]
    single_only = {}
    if scan["1 query"] == "bf16":  # where auto scans one query in bf16 (native): the fp16 copy beside it
        exact16 = ExactIndex(precision="fp16")
        exact16.build(gallery)
        single_only["cgrs exact fp16 copy (one query only)"] = lambda q: exact16.search(q, K)[1]
    return methods, single_only, auto


def bench_gallery(label: str, gallery: np.ndarray, queries: np.ndarray, single: int, rounds: int) -> dict:
    print(f"{label}: {len(gallery):,} x {gallery.shape[1]}, {len(queries):,} queries", flush=True)
    truth = fp32_brute_force(queries, gallery, K)
    methods, single_only, auto = methods_for(gallery)
    agree = {name: identical(fn(queries), truth) for name, fn in methods.items()}
    fallback = dict(auto.last_stats)
    ones = queries[:single]
    agree.update({name: identical(np.concatenate([fn(ones[i:i + 1]) for i in range(len(ones))]), truth[:len(ones)])
                  for name, fn in single_only.items()})
    batched = interleaved({name: (lambda fn=fn: fn(queries)) for name, fn in methods.items()}, rounds=rounds)
    one = interleaved({name: (lambda fn=fn: [fn(ones[i:i + 1]) for i in range(len(ones))])
                       for name, fn in {**methods, **single_only}.items()}, rounds=rounds)
    rows = []
    for name in {**methods, **single_only}:
        both = name in methods
        rows.append({"method": name, "batched_ms": batched["medians"][name] * 1e3 if both else None,
                     "batched_qps": len(queries) / batched["medians"][name] if both else None,
                     "single_ms": one["medians"][name] * 1e3 / len(ones),
                     "speedup_batched": ratio(batched, name, "FAISS IndexFlatIP") if both else None,
                     "speedup_single": ratio(one, name, "FAISS IndexFlatIP"),
                     "identical_top10": agree[name]})
        r = rows[-1]
        part = f"batched {r['batched_ms']:9.1f} ms ({r['speedup_batched']:.2f}x FAISS), " if both else ""
        print(f"  {name:<28} {part}one query {r['single_ms']:.3f} ms ({r['speedup_single']:.2f}x), "
              f"identical top-10 {r['identical_top10']:.4f}", flush=True)
    return {"label": label, "n": len(gallery), "d": int(gallery.shape[1]), "queries": len(queries),
            "single_queries": len(ones), "rounds": rounds, "rows": rows, "bf16_fallback": fallback,
            "times_batched": batched["times"], "times_single": one["times"]}


def demo_embeddings(cache: Path, n_queries: int, n_images: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """lite embeddings of the demo gallery (its first ``n_images``; cached in ``cache``) and of its first
    ``n_queries`` captions."""
    from cgrs.data import open_dataset
    from cgrs.pipeline import Pipeline, PipelineConfig

    dataset = open_dataset(DEMO, "val")
    pipe = Pipeline(PipelineConfig(encoder="lite", cache_dir=cache))
    vectors = np.ascontiguousarray(pipe.embed_gallery(dataset.images[:n_images]), dtype=np.float32)
    texts = [q.text for q in dataset.queries][:n_queries]
    return vectors, np.ascontiguousarray(pipe.encoder.encode_texts(texts), dtype=np.float32)


def unit(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def render(info: dict, before, after, results: list[dict]) -> str:
    lines = header_markdown(info, before, after) + [
        "",
        f"k = {K}. Methods interleaved over rounds (median of per-round ratios; x FAISS > 1 = faster than FAISS "
        "IndexFlatIP). cgrs exact: query batches of "
        f"{DEFAULT_QUERY_BATCH}, gallery blocks of {DEFAULT_GALLERY_BLOCK:,} rows, groups of {GROUP} columns; fp32: "
        "numpy BLAS products, the answer itself; auto: galleries of at least "
        f"{REDUCED_MIN_VALUES:,} values keep a reduced copy (bf16 where native, scanning every batch; else fp16, "
        "scanning one or two queries), whose candidates are certified by the error bound and re-scored exactly "
        "(cgrs/index/exact.py). Forced bf16 is left out where bf16 is not native (emulated: about 7x slower "
        "than fp32). "
        "\"identical\": share of queries whose ordered top-10 equals fp32 brute force (float64 products rounded "
        "to float32, ties: higher row first); fp32 products (FAISS's, cgrs's) may order near-equal scores differently.",
        "",
        table(["gallery", "method", "batched ms", "batched q/s", "x FAISS (batched)", "one query ms",
               "x FAISS (one query)", "identical top-10"],
              [[f"{r['label']}: {r['n']:,} x {r['d']}, {r['queries']:,} q", m["method"], *(
                  "-" if x is None else x for x in (m["batched_ms"], m["batched_qps"], m["speedup_batched"])),
                m["single_ms"], m["speedup_single"], m["identical_top10"]]
               for r in results for m in r["rows"]]),
        "",
        "auto queries that fell back to the fp32 scan (the bound could not certify their k-th place), in the "
        "batched call: " + "; ".join(f"{r['label']} {r['bf16_fallback'].get('fallback_fp32', 0)} of {r['queries']:,} "
                                    f"(scan {r['bf16_fallback'].get('precision', '?')})" for r in results) + ".",
    ]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: small galleries (24 demo images embedded), 200 queries, 2 rounds")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "cgrs-bench-search",
                        help="where the demo gallery's lite embeddings are kept between runs")
    parser.add_argument("--out", type=Path, default=RESULTS / "search", help="results path without suffix")
    args = parser.parse_args()
    info, before = machine_info(), load_average()
    rounds = 2 if args.quick else args.rounds
    n_queries = 200 if args.quick else 1000
    queries = random_gallery(n_queries, 256, seed=2)
    plan = [("random", 20_000 if args.quick else 51_355, 20 if args.quick else 200)]
    if not args.quick:
        plan.append(("random", 1_000_000, 20))
    results = []
    for _, n, single in plan:
        results.append(bench_gallery("random", random_gallery(n, 256, seed=1), queries, single,
                                     rounds if n < 500_000 else min(rounds, 3)))
    vectors, texts = demo_embeddings(args.cache, n_queries, 24 if args.quick else None)
    results.append(bench_gallery("demo gallery, lite, caption queries", vectors, texts, 20 if args.quick else 200,
                                 rounds))
    images = unit(np.load(REFERENCE / "image_emb.npy"))
    captions = unit(np.load(REFERENCE / "caption_lite.npy"))[:n_queries]
    results.append(bench_gallery("UCM train reference set, lite, caption queries", images, captions,
                                 20 if args.quick else 200, rounds))
    after = load_average()
    body = render(info, before, after, results)
    title = f"## Stage-1 search speed (issue 12), {info['cpu']}" + (" -- quick smoke run" if args.quick else "")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(f"{title}\n\nDate: {stamp()}.\n\n{body}\n")
    args.out.with_suffix(".json").write_text(json.dumps(
        {"date": stamp(), "quick": args.quick, "machine": info, "load_before": before, "load_after": after,
         "results": results}, indent=1))
    print(body)
    print(f"wrote {args.out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
