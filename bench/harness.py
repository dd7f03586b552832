"""Timing benchmarks that can be trusted: the machine and its load are recorded, the methods compared are
interleaved over rounds, and ratios are medians of per-round ratios (issue 12, item 4).

    info, before = machine_info(), load_average()
    timing = interleaved({"faiss": lambda: flat.search(q, 10), "cgrs": lambda: index.search(q, 10)})
    after = load_average()
    print("\\n".join(header_markdown(info, before, after)))
    print(timing["medians"]["cgrs"], ratio(timing, "cgrs", "faiss"))

A run is "not idle" when any 1-minute load average (before or after) exceeds half the cores: other jobs
then preempt the benchmark's threads (OpenMP pools suffer most) and absolute times, and even ratios,
are not to be quoted.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from typing import Callable

from cgrs.cpu import KERNEL_FLAGS, cpu_info


def machine_info() -> dict:
    """CPU model, core count, the flags that matter for the kernels (``cgrs.cpu.KERNEL_FLAGS``: AVX-512,
    BF16, AMX), Python, numpy, torch (its CPU capability and threads, read only here) and FAISS versions.

    Example: ``machine_info()["flags"]["amx_bf16"]`` is True on a Sapphire Rapids Xeon."""
    import numpy as np

    cpu = cpu_info()
    info = {"cpu": cpu.model, "cores": os.cpu_count(), "flags": {f: f in cpu.flags for f in KERNEL_FLAGS},
            "python": platform.python_version(), "numpy": np.__version__}
    try:
        import torch

        info.update(torch=torch.__version__, torch_cpu_capability=torch.backends.cpu.get_cpu_capability(),
                    torch_threads=torch.get_num_threads())
    except ImportError:
        info.update(torch="absent", torch_cpu_capability="n/a", torch_threads=0)
    try:
        import faiss

        info["faiss"] = faiss.__version__
    except ImportError:
        info["faiss"] = "absent"
    return info


def load_average() -> tuple[float, float, float]:
    """The 1, 5 and 15-minute load averages (NaN where the OS has none)."""
    try:
        one, five, fifteen = os.getloadavg()
        return (one, five, fifteen)
    except (OSError, AttributeError):
        nan = float("nan")
        return (nan, nan, nan)


def interleaved(methods: dict[str, Callable[[], object]], rounds: int = 5, warmup: int = 1) -> dict:
    """Time each method once per round, the methods alternating within a round (their order rotates
    from round to round), after ``warmup`` untimed rounds.

    Returns ``{"times": {name: [seconds per round]}, "medians": {name: s}, "best": {name: s},
    "rounds": n, "ratios": {(a, b): median over rounds of time_b / time_a}, "ratio": (a, b) -> the
    same}``: a ratio above 1 means ``a`` is faster than ``b``; ``times`` and ``medians`` are plain
    data for a JSON record. Example: ``interleaved({"a": f, "b": g}, rounds=3)["ratio"]("a", "b")``.
    """
    names = list(methods)
    for _ in range(warmup):
        for name in names:
            methods[name]()
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            start = time.perf_counter()
            methods[name]()
            times[name].append(time.perf_counter() - start)
    result = {"times": times, "rounds": rounds,
              "medians": {n: statistics.median(t) for n, t in times.items()},
              "best": {n: min(t) for n, t in times.items()}}
    result["ratios"] = {(a, b): ratio(result, a, b) for a in names for b in names if a != b}
    result["ratio"] = lambda a, b: ratio(result, a, b)
    return result


def ratio(result: dict, a: str, b: str) -> float:
    """Median over rounds of time_b / time_a, both measured in the same round (> 1: ``a`` is faster)."""
    return statistics.median(tb / ta for ta, tb in zip(result["times"][a], result["times"][b]))


def idle_verdict(before: tuple[float, ...], after: tuple[float, ...], cores: int | None = os.cpu_count(),
                 own_threads: int | None = None) -> str:
    """"idle", or "not idle" when other work was running: the 1-minute load average before the run
    exceeds half the cores, or the one after exceeds half the cores plus the benchmark's own threads
    (``own_threads``, default: the cores, as torch and FAISS use them all; a run that keeps every core
    busy for a minute lifts the load average by that much by itself)."""
    limit = (cores or 1) / 2
    own = (cores or 1) if own_threads is None else own_threads
    return "not idle" if before[0] > limit or after[0] > limit + own else "idle"


def header_markdown(info: dict, before: tuple[float, ...], after: tuple[float, ...]) -> list[str]:
    """Lines to paste above a result table: machine, software, load before/after and the verdict."""
    flags = ", ".join(f for f, on in info["flags"].items() if on) or "none of " + ", ".join(info["flags"])
    verdict = idle_verdict(before, after, info["cores"])
    fmt = lambda load: "/".join(f"{x:.2f}" for x in load)  # noqa: E731
    lines = [f"Machine: {info['cores']} cores, {info['cpu']}; flags: {flags}.",
             f"Software: Python {info['python']}, numpy {info['numpy']}, torch {info['torch']} "
             f"(CPU capability {info['torch_cpu_capability']}, {info['torch_threads']} threads), faiss {info['faiss']}.",
             f"Load average (1/5/15 min): {fmt(before)} before, {fmt(after)} after: **{verdict}**"
             + ("" if verdict == "idle" else " (other work was running: do not quote these times)")
             + " (idle: load before <= half the cores, after <= half the cores plus the benchmark's own threads)."]
    return lines
