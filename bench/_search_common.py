"""Helpers of the search, rerank and scale benchmarks: timers, random galleries, tables, memory (``common``
has the machine line and writes the sections)."""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np


def software() -> str:
    """Library versions and thread counts: a line for the results."""
    import torch

    try:
        import faiss
        faiss_version = faiss.__version__
    except ImportError:
        faiss_version = "absent"
    return (f"numpy {np.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
            f"faiss {faiss_version}")


def load_average() -> str:
    try:
        return "/".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def timeit(fn: Callable[[], object], repeat: int = 3, warmup: int = 1) -> dict:
    """Best and median wall time of ``repeat`` runs (after ``warmup`` runs), in seconds."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return {"best": min(times), "median": statistics.median(times), "runs": times}


def random_gallery(n: int, d: int, seed: int = 0, chunk: int = 200_000) -> np.ndarray:
    """Unit rows drawn uniformly on the sphere (normalised Gaussians), generated in chunks."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, d), dtype=np.float32)
    for start in range(0, n, chunk):
        block = rng.standard_normal((min(chunk, n - start), d), dtype=np.float32)
        block /= np.linalg.norm(block, axis=1, keepdims=True)
        out[start:start + len(block)] = block
    return out


def table(header: list[str], rows: list[list[object]]) -> str:
    def fmt(x: object) -> str:
        if isinstance(x, float):
            return f"{x:,.3f}" if abs(x) < 100 else f"{x:,.0f}"
        return str(x)

    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def memory_kb() -> dict:
    """Current and peak resident memory of this process (kB): VmRSS, VmHWM, RssAnon, RssFile."""
    out = {}
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            key = line.split(":")[0]
            if key in {"VmRSS", "VmHWM", "RssAnon", "RssFile"}:
                out[key] = int(line.split()[1])
    except OSError:
        pass
    return out
