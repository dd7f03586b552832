"""Scale-out benchmarks (issue 6): executors and large-gallery search.

Parts (all by default; each writes its table into bench/results/scale.md, keeping the others):

- ``executors``: images/s embedded by ``lite`` with ``--executor local`` and ``--executor ray`` on
  this machine (a local Ray cluster on the same CPUs: the ratio is Ray's overhead, not a speed-up).
- ``random``: search latency, recall@10 and RAM of exact (memory-mapped gallery matrix from the
  embedding store), IVF and HNSW (default parameters for the size) on 1,000,000 x 256 random unit
  vectors. Each method runs in its own process so its peak RSS is its own. Needs ``prepare``.
- ``real``: the same on real ``lite`` embeddings of the demo gallery (and of the UCM-Captions
  train+val images when ../shared/data is there), queried with the datasets' captions.
- ``prepare``: writes the 1M gallery into an embedding store under ``--cache`` (default
  /tmp/cgrs-bench), assembles its gallery matrix, computes the exact top-10 of 1,000 queries and
  builds + saves the IVF and HNSW indexes, timing each build. The HNSW build of 1M vectors takes
  many minutes on 2 cores: run it once (``nice``), later runs reuse it.

    python bench/bench_scale.py prepare                 # once: about 25 minutes on 2 cores (HNSW build)
    python bench/bench_scale.py executors random real   # about 15 minutes on 2 shared cores
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _search_common import load_average, memory_kb, random_gallery, software, table  # noqa: E402
from common import RESULTS, machine, stamp  # noqa: E402

N_RANDOM, D, N_QUERIES, K = 1_000_000, 256, 1000, 10
ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "src" / "cgrs" / "assets" / "demo"
UCM = ROOT.parent / "shared" / "data" / "ucm_captions"
SECTIONS = ["executors", "random", "real"]


# -- results file: one markdown section per part, the others kept ------------------------------------------
def write_part(part: str, body: str) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "scale.md"
    text = path.read_text() if path.exists() else ""
    parts = dict(re.findall(r"<!-- part:(\w+) -->\n(.*?)<!-- /part -->\n", text, flags=re.S))
    parts[part] = f"Machine: {machine()}. Date: {stamp()}.\n\n{body.strip()}\n"
    out = ["## Scale-out: executors and large galleries (issue 6)", ""]
    for name in SECTIONS:
        if name in parts:
            out += [f"<!-- part:{name} -->", parts[name].rstrip() + "\n", "<!-- /part -->", ""]
    path.write_text("\n".join(out))
    print(f"wrote {path} ({part})")
    return path


# -- prepare -----------------------------------------------------------------------------------------
def random_keys(n: int) -> list[str]:
    return [f"r{i:07d}" for i in range(n)]


def prepare(cache: Path, only: set[str]) -> None:
    from cgrs.index import INDEXES, EmbeddingStore, exact_search

    cache.mkdir(parents=True, exist_ok=True)
    builds_file = cache / "builds.json"
    builds = json.loads(builds_file.read_text()) if builds_file.exists() else {}
    store = EmbeddingStore(cache / "store", "bench-random-1m", shard_rows=65_536)
    keys = random_keys(N_RANDOM)
    if store.missing(keys[-1:]) or len(store) < N_RANDOM:
        print("writing 1M random vectors into the embedding store", flush=True)
        vectors = random_gallery(N_RANDOM, D, seed=1)
        t = time.perf_counter()
        store.fill(keys, lambda pos: vectors[pos[0]:pos[-1] + 1], batch=65_536)
        builds["store_write_s"] = time.perf_counter() - t
        del vectors
    t = time.perf_counter()
    matrix = store.matrix(keys)
    builds.setdefault("assemble_s", time.perf_counter() - t)
    queries_path, truth_path = cache / "queries.npy", cache / "truth.npy"
    if not truth_path.exists():
        queries = random_gallery(N_QUERIES, D, seed=2)
        np.save(queries_path, queries)
        _, truth = exact_search(queries, matrix, K)
        np.save(truth_path, truth)
    for name in ("faiss-ivf", "faiss-hnsw"):
        path = cache / f"{name}-1m.index"
        if (only and name not in only) or path.exists():
            continue
        print(f"building {name} over {N_RANDOM:,} vectors (default parameters)", flush=True)
        index = INDEXES.create(name)
        t = time.perf_counter()
        index.build(matrix)
        builds[name] = {"build_s": time.perf_counter() - t, "params": index.describe(),
                        "load_average_after": load_average()}
        index.save(path)
        builds_file.write_text(json.dumps(builds, indent=2))
        print(f"  {name}: {builds[name]}", flush=True)
    builds_file.write_text(json.dumps(builds, indent=2))


# -- one method in its own process ---------------------------------------------------------------------
def worker(method: str, cache: Path, single: int) -> dict:
    base = memory_kb()
    from cgrs.index import INDEXES, EmbeddingStore, ExactIndex, recall_at_k

    queries = np.load(cache / "queries.npy")
    truth = np.load(cache / "truth.npy")
    imported = memory_kb()
    t = time.perf_counter()
    if method.startswith("exact"):
        store = EmbeddingStore(cache / "store", "bench-random-1m")
        matrix = store.matrix(random_keys(N_RANDOM))
        index = ExactIndex(release_pages=method == "exact")
        index.build(matrix)
    else:
        name, _, knob = method.partition("@")   # e.g. faiss-ivf@nprobe=500: the saved index, another search knob
        index = INDEXES.create(name)
        index.load(cache / f"{name}-1m.index")
        if knob:
            key, _, value = knob.partition("=")
            index.set_search(**{key: int(value)})
    load_s = time.perf_counter() - t
    times = []
    for _ in range(2):
        t = time.perf_counter()
        _, found = index.search(queries, K)
        times.append(time.perf_counter() - t)
    t = time.perf_counter()
    for i in range(single):
        index.search(queries[i:i + 1], K)
    single_ms = (time.perf_counter() - t) * 1e3 / single
    after = memory_kb()
    return {"method": method, "load_s": load_s, "batched_ms_per_query": min(times) * 1e3 / len(queries),
            "single_ms": single_ms, "recall": recall_at_k(found, truth, K), "params": index.describe(),
            "peak_rss_mb": after.get("VmHWM", 0) / 1024, "import_rss_mb": imported.get("VmRSS", 0) / 1024,
            "rss_anon_mb": after.get("RssAnon", 0) / 1024, "rss_file_mb": after.get("RssFile", 0) / 1024,
            "base_mb": base.get("VmRSS", 0) / 1024}


def run_random(cache: Path) -> None:
    if not (cache / "truth.npy").exists():
        raise SystemExit(f"no prepared 1M gallery in {cache}: run `python bench/bench_scale.py prepare` first")
    builds = json.loads((cache / "builds.json").read_text())
    rows = []
    load_start = load_average()
    methods = ["exact", "exact-keep-pages"]
    for name, knobs in (("faiss-ivf", ["", "@nprobe=500"]), ("faiss-hnsw", ["", "@ef_search=512", "@ef_search=2048"])):
        if (cache / f"{name}-1m.index").exists():
            methods += [name + knob for knob in knobs]
    for method in methods:
        out = subprocess.run([sys.executable, __file__, "worker", method, "--cache", str(cache)],
                             capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(r, flush=True)
        build = builds.get(method, {}).get("build_s") if "@" not in method else None
        label = {"exact": "exact (memory-mapped, pages released)",
                 "exact-keep-pages": "exact (memory-mapped, pages kept)"}.get(method, method.split("@")[0])
        if "@" in method:
            label += f" (search knob changed: {method.split('@')[1]})"
        params = {k: v for k, v in r["params"].items() if k not in {"name", "size"} and v is not None}
        rows.append([label, ", ".join(f"{k} {v}" for k, v in params.items()), r["batched_ms_per_query"], r["single_ms"],
                     r["recall"], f"{r['peak_rss_mb']:,.0f}", f"{r['rss_anon_mb']:,.0f} + {r['rss_file_mb']:,.0f}",
                     f"{r['import_rss_mb']:,.0f}", "-" if build is None else f"{build:,.0f}"])
    from cgrs.index.exact import DEFAULT_GALLERY_BLOCK, DEFAULT_MAX_CANDIDATES, DEFAULT_QUERY_BATCH, GROUP, MAX_BLOCK_BYTES

    # exact search's scratch memory, an upper bound: one fp32 score tile plus the kept groups (at most
    # DEFAULT_MAX_CANDIDATES groups of GROUP scores and their indices per query of a batch)
    batch = min(N_QUERIES, DEFAULT_QUERY_BATCH)
    bound = (4 * batch * DEFAULT_GALLERY_BLOCK + batch * DEFAULT_MAX_CANDIDATES * (4 * GROUP + 32)) / 2**20
    body = "\n".join([
        f"Software: {software()}. Load average {load_start} at start, {load_average()} at the end "
        "(the CPUs were shared with other jobs: latencies are noisy).",
        "",
        f"1,000,000 x 256 random unit vectors (1 GiB of float32) in the embedding store "
        f"(65,536-row shards, assembled once into a gallery-ordered memory-mapped matrix in "
        f"{builds.get('assemble_s', float('nan')):.0f} s); {N_QUERIES:,} random unit queries, k = {K}; recall@10 "
        "against exact search. Batched: the 1,000 queries in one call (best of 2); one at a time: 20 "
        "single-query calls; \"build s\" is the one-off build (IVF: k-means training + adding; HNSW: graph "
        "construction), measured by `prepare` under `nice` while other jobs ran, so an upper bound. Each method in a fresh process: peak RSS is the process's VmHWM, including "
        "the Python + torch + faiss imports (the \"imports\" column); \"RSS after\" is anonymous + file-backed "
        "(memory-mapped pages).",
        "",
        table(["index", "parameters (from the gallery size)", "ms / query (batched)", "ms / query (one at a time)",
               "recall@10", "peak RSS MiB", "RSS after MiB (anon + file)", "imports MiB", "build s"], rows),
        "",
        f"Exact search's own scratch memory is bounded by one score matrix and the per-block survivors, "
        f"about {bound:.0f} MiB for 1,000 queries, plus at most one block ({MAX_BLOCK_BYTES >> 20} MiB) of "
        "mapped gallery pages when pages are released: the gallery itself never has to fit in RAM. With "
        "pages kept, the kernel keeps the mapped file resident while memory allows (reclaimable page cache). "
        "FAISS indexes hold every vector in RAM (plus the HNSW graph or IVF lists).",
        "",
        "Random unit vectors in 256 dimensions are the hardest case for approximate search (no cluster "
        "structure: nearest neighbours are barely nearer than anything else), so IVF and HNSW recall here is a "
        "floor, not what real embeddings get (see the real-embedding table).",
    ])
    write_part("random", body)


# -- real embeddings -----------------------------------------------------------------------------------
def lite_encoder(cache: Path):
    """The shipped ``lite`` model, or (not shipped yet) a stand-in with random heads and the same backbone."""
    from cgrs.encoders import ENCODERS
    from cgrs.errors import ModelLoadError

    try:
        return ENCODERS.create("lite"), "lite (shipped weights)"
    except ModelLoadError:
        from cgrs.encoders.lite import LiteHeadConfig, build_heads, save_heads

        folder = cache / "lite-random-heads"
        if not (folder / "config.json").exists():
            save_heads(build_heads(LiteHeadConfig()), LiteHeadConfig(), folder)
        return ENCODERS.create(f"lite:{folder}"), "lite backbone with random heads (shipped weights not there yet)"


def run_real(cache: Path) -> None:
    from cgrs.data import open_dataset
    from cgrs.index import INDEXES, check_recall  # noqa: F401
    from cgrs.pipeline import Pipeline, PipelineConfig

    encoder, encoder_note = lite_encoder(cache)
    galleries = []
    dataset = open_dataset(DEMO, "val")
    pipe = Pipeline(PipelineConfig(encoder=encoder.id, cache_dir=cache / "real"))
    pipe.__dict__["encoder"] = encoder  # the instance above (a stand-in folder is not a registry name)
    t = time.perf_counter()
    vectors = np.asarray(pipe.embed_gallery(dataset.images))
    print(f"demo gallery: {len(vectors)} vectors in {time.perf_counter() - t:.1f}s (store hits are free)", flush=True)
    texts = [q.text for q in dataset.queries][:N_QUERIES]
    galleries.append(("demo gallery (UCM-Captions val images)", vectors, encoder.encode_texts(texts)))
    reference = ROOT / "src" / "cgrs" / "assets" / "reference"
    meta = json.loads((reference / "reference.json").read_text()) if (reference / "reference.json").exists() else {}
    if meta and meta.get("encoder", "").split("@")[-1] == encoder.id.split("@")[-1]:
        # The retrieval captioner's reference set: lite embeddings of the UCM-Captions train images and of
        # their distinct captions, computed by the same heads (same weights digest), shipped in the package.
        images = np.load(reference / "image_emb.npy").astype(np.float32)
        captions = np.load(reference / "caption_lite.npy").astype(np.float32)
        galleries.append(("UCM-Captions train images (shipped reference set)", images, captions[:N_QUERIES]))
    rows = []
    for label, vectors, queries in galleries:
        for name, options in (("exact", {}), ("faiss-ivf", {}), ("faiss-ivf", {"nprobe": 4}), ("faiss-hnsw", {}),
                              ("faiss-hnsw", {"ef_search": 16})):
            index = INDEXES.create(name, **options)
            t = time.perf_counter()
            index.build(vectors)
            build_ms = (time.perf_counter() - t) * 1e3
            report = check_recall(index, vectors, queries, k=K, n_queries=N_QUERIES)
            t = time.perf_counter()
            for i in range(min(100, len(queries))):
                index.search(queries[i:i + 1], K)
            single_ms = (time.perf_counter() - t) * 1e3 / min(100, len(queries))
            params = {k: v for k, v in index.describe().items() if k not in {"name", "size"} and v is not None}
            if name == "exact":
                ram = vectors.nbytes
            else:
                import faiss
                ram = len(faiss.serialize_index(index._index))
            rows.append([f"{label}: {len(vectors):,} x {vectors.shape[1]}, {len(queries):,} text queries",
                         name + (" (set: " + ", ".join(f"{k} {v}" for k, v in options.items()) + ")" if options else ""),
                         ", ".join(f"{k} {v}" for k, v in params.items()), report.index_ms_per_query, single_ms,
                         report.recall, f"{ram / 2**20:.2f}", f"{build_ms:.0f}"])
            print(rows[-1], flush=True)
    body = "\n".join([
        f"Software: {software()}. Encoder: {encoder_note}, id `{encoder.id}`.",
        "",
        f"Queries: captions encoded by the same model's text tower (up to {N_QUERIES:,}); recall@10 against "
        "exact search over the same vectors. RAM: the vectors (exact) or the serialised FAISS index (vectors + "
        "graph or lists).",
        "",
        table(["gallery", "index", "parameters", "ms / query (batched)", "ms / query (one at a time)", "recall@10",
               "index RAM MiB", "build ms"], rows),
        "",
        "Galleries this small do not need an approximate index (exact search takes well under a millisecond), and "
        "the size-based defaults scan them (IVF) or search them (HNSW) almost whole; the rows with a knob set by "
        "hand show how recall on real embeddings holds up when only part of the index is visited.",
    ])
    write_part("real", body)


# -- executors -----------------------------------------------------------------------------------------
def run_executors(cache: Path, n_images: int) -> None:
    import ray

    from cgrs.data.dataset import GalleryImage
    from cgrs.pipeline import Pipeline, PipelineConfig

    encoder, encoder_note = lite_encoder(cache)
    folder = UCM / "images" if UCM.exists() else DEMO / "images"
    paths = sorted(folder.glob("*.jpg"))[:n_images]
    images = [GalleryImage(p.stem, p) for p in paths]
    for image in images:
        _ = image.key  # hash the files up front: the same for both executors
    spec = encoder.id if encoder_note.startswith("lite (shipped") else f"lite:{cache / 'lite-random-heads'}"
    rows, results = [], {}
    load_start = load_average()
    os.environ.setdefault("RAY_AUTH_MODE", "disabled")
    t = time.perf_counter()
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    ray_start = time.perf_counter() - t
    for executor in ("local", "ray", "local", "ray"):
        run_cache = cache / f"exec-{executor}"
        shutil.rmtree(run_cache, ignore_errors=True)
        pipe = Pipeline(PipelineConfig(encoder="lite" if spec == encoder.id else spec, cache_dir=run_cache,
                                       executor=executor, image_batch_size=16))
        _ = pipe.encoder  # the driver's own load is not part of the timing
        first: list[float] = []
        t = time.perf_counter()
        pipe.embed_gallery(images, lambda n: first.append(time.perf_counter()) if not first else None)
        total = time.perf_counter() - t
        results.setdefault(executor, []).append((total, first[0] - t if first else total))
        print(executor, f"{len(images) / total:.1f} images/s, first batch after {first[0] - t:.1f}s", flush=True)
    ray.shutdown()
    for executor in ("local", "ray"):
        total, first = min(results[executor])
        steady = (len(images) - 16) / max(1e-9, total - first)
        rows.append([executor, len(images), total, len(images) / total, first, steady])
    ratio = rows[0][3] / rows[1][3]
    body = "\n".join([
        f"Software: {software()}. Load average {load_start} at start, {load_average()} at the end (the CPUs "
        "were shared with other jobs). Encoder: " + encoder_note + ".",
        "",
        f"{len(images)} UCM-Captions images (256 x 256 JPEG), a fresh embedding store for each run, batches of 16, "
        f"best of 2 runs each. Ray: a local cluster on the same {os.cpu_count()} CPUs (started once, "
        f"{ray_start:.1f} s, not counted), an actor pool of {os.cpu_count()} with fractional CPUs, each actor "
        "loading the model once (counted: it is part of every Ray job). \"steady\" excludes everything "
        "before the first batch is done.",
        "",
        table(["executor", "images", "wall s", "images/s", "first batch done after s", "steady images/s"], rows),
        "",
        f"local / ray throughput: {ratio:.2f}. " + (
            "Ray was the faster of the two in this run: its two actors are separate processes with one torch thread "
            "each, while the local executor is one process with two torch threads, and a multi-threaded operator "
            "waits for its slowest thread whenever another job preempts one (the CPUs were shared). What Ray costs "
            "shows in the time to the first batch: worker start-up and one model load per actor."
            if ratio < 1 else
            "On one machine Ray cannot beat the local executor by much (both use every core); the ratio is its "
            "overhead: worker start-up, one model load per actor, batches through the object store."),
        "On a cluster the actor pool grows with the nodes and GPUs (docs/scale.md).",
    ])
    write_part("executors", body)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("parts", nargs="*", default=[], help="prepare, executors, random, real (default: executors, real, "
                        "and random when prepared)")
    parser.add_argument("--cache", type=Path, default=Path(os.environ.get("CGRS_BENCH_CACHE", "/tmp/cgrs-bench")))
    parser.add_argument("--images", type=int, default=240, help="images for the executor comparison")
    parser.add_argument("--only", default="", help="prepare: comma-separated index names to build")
    args, rest = parser.parse_known_args()
    if args.parts[:1] == ["worker"]:
        print(json.dumps(worker(args.parts[1], args.cache, 20)))
        return
    prepared = (args.cache / "truth.npy").exists()
    if not args.parts and not prepared:
        print(f"(no prepared 1M gallery in {args.cache}: skipping the random part; `prepare` builds it, once, "
              "in about 25 minutes on 2 cores)", flush=True)
    parts = args.parts or ["executors"] + (["random"] if prepared else []) + ["real"]
    for part in parts:
        print(f"== {part}", flush=True)
        if part == "prepare":
            prepare(args.cache, {s for s in args.only.split(",") if s})
        elif part == "executors":
            run_executors(args.cache, args.images)
        elif part == "random":
            run_random(args.cache)
        elif part == "real":
            run_real(args.cache)
        else:
            raise SystemExit(f"unknown part {part!r}")


if __name__ == "__main__":
    main()
