"""Run every benchmark and assemble bench/RESULTS.md from the sections in bench/results/."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ["quality", "errors", "robustness", "attempts", "search", "filter", "embed", "index", "int8", "startup", "rerank", "lite", "openai_captioner", "server", "scale", "geotext"]


def _kind(path: Path) -> str:
    """``search-epyc.md`` -> ``search``: a benchmark's runs on other machines sit beside its first."""
    return path.stem.split("-")[0]


def assemble() -> Path:
    sections = sorted((HERE / "results").glob("*.md"), key=lambda p: (ORDER.index(_kind(p)) if _kind(p) in ORDER else 99, p.stem))
    text = ["# Benchmark results", "",
            "Each section says the machine and date it was measured on; `make bench` (or `python bench/run_all.py`) "
            "reruns them all, `python bench/run_all.py --assemble` only rebuilds this file.", ""]
    text += [p.read_text().strip() + "\n" for p in sections]
    out = HERE / "RESULTS.md"
    out.write_text("\n".join(text))
    return out


if __name__ == "__main__":
    if "--assemble" not in sys.argv:
        for script in sorted(HERE.glob("bench_*.py")):
            print(f"== {script.name}", flush=True)
            subprocess.run([sys.executable, str(script)], check=True)
    print(assemble())
