"""bench/harness.py: interleaved rounds, per-round ratios, the idle verdict and the header lines
(structure and arithmetic only: no timing assertions)."""

from __future__ import annotations

import sys
from pathlib import Path

from cgrs import cpu

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))
import harness  # noqa: E402

sys.path.remove(str(BENCH))


def test_interleaved_rounds_and_ratios():
    calls: list[str] = []
    methods = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b"), "c": lambda: calls.append("c")}
    result = harness.interleaved(methods, rounds=4, warmup=2)
    assert len(calls) == 3 * (4 + 2) and result["rounds"] == 4
    assert calls[6:9] == ["a", "b", "c"] and calls[9:12] == ["b", "c", "a"]  # the order rotates per round
    assert all(len(t) == 4 for t in result["times"].values())
    # ratio(a, b) is the median over rounds of time_b / time_a measured in the same round
    result["times"] = {"a": [1.0, 2.0, 4.0], "b": [2.0, 2.0, 40.0], "c": [1.0, 1.0, 1.0]}
    assert harness.ratio(result, "a", "b") == 2.0 and result["ratio"]("b", "a") == 0.5
    assert result["ratios"]["a", "b"] > 0


def test_machine_info_reports_this_cpu_and_a_xeon(monkeypatch):
    """The header's flags are this CPU's as /proc/cpuinfo lists them (read here independently), and a
    Sapphire Rapids Xeon's AMX flags come through as such."""
    info = harness.machine_info()
    assert {"cpu", "cores", "flags", "torch", "numpy", "torch_cpu_capability"} <= set(info)
    listed: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                listed = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    assert {f for f, on in info["flags"].items() if on} == listed & set(cpu.KERNEL_FLAGS)
    xeon = cpu.parse_cpuinfo("vendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\n"
                             "flags\t\t: fpu avx2 f16c avx512f avx512_bf16 amx_tile amx_bf16 amx_int8\n")
    monkeypatch.setattr(harness, "cpu_info", lambda: xeon)
    info = harness.machine_info()
    assert info["cpu"] == "Intel(R) Xeon(R) Platinum 8480+"
    assert info["flags"]["amx_bf16"] and info["flags"]["avx512_bf16"] and not info["flags"]["avx512_fp16"]
    line = harness.header_markdown(info, (0, 0, 0), (0, 0, 0))[0]
    assert "amx_bf16" in line and "avx512_fp16" not in line
    monkeypatch.setattr(harness, "cpu_info", lambda: cpu.parse_cpuinfo("model name\t: Old CPU\nflags\t: fpu sse2\n"))
    assert "none of avx2" in harness.header_markdown(harness.machine_info(), (0, 0, 0), (0, 0, 0))[0]


def test_load_and_verdict():
    info = harness.machine_info()
    load = harness.load_average()
    assert len(load) == 3
    assert harness.idle_verdict((0.5, 0, 0), (0.9, 0, 0), cores=2) == "idle"
    assert harness.idle_verdict((0.5, 0, 0), (2.9, 0, 0), cores=2) == "idle"        # its own 2 threads
    assert harness.idle_verdict((1.1, 0, 0), (0.9, 0, 0), cores=2) == "not idle"    # busy before it started
    assert harness.idle_verdict((0.5, 0, 0), (3.1, 0, 0), cores=2) == "not idle"    # other work during it
    lines = harness.header_markdown(info, (0.1, 0.1, 0.1), (50.0, 9.0, 9.0))
    assert any("not idle" in line for line in lines) and any(info["cpu"] in line for line in lines)
    assert any("idle**" in line for line in harness.header_markdown(info, (0, 0, 0), (0, 0, 0)))
