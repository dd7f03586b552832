"""Start-up of ``cgrs serve`` and ``cgrs search`` on the demo gallery (issue 12, item 3).

Three states, each in a new process:

- ``cold``: an empty cache folder, so the start-up includes embedding the 210 demo images (and, for
  ``search``, captioning its top-k);
- ``cold process, warm store``: the first new process after that, the stores filled;
- ``warm``: the median of ``--runs`` more processes (stores and the OS file cache warm).

``serve`` is timed from the process start until ``/api/health`` answers; ``search`` until the process
exits with its table printed. A last run of each under ``python -X importtime`` lists the heavy packages the
command imported and what they cost (cumulative, that run), so lazy imports can be checked.

    .venv/bin/python bench/bench_startup.py               # writes bench/results/startup.md and .json
    .venv/bin/python bench/bench_startup.py --runs 1 --out /tmp/startup   # a smoke test
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import header_markdown, idle_verdict, load_average, machine_info  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
HOST = "127.0.0.1"
HEAVY = ("torch", "transformers", "sentence_transformers", "safetensors", "efficientnet_pytorch", "scipy", "sklearn",
         "faiss", "ray", "matplotlib", "openai", "httpx", "fastapi", "uvicorn", "starlette", "PIL", "pydantic",
         "typer", "rich", "cachetools")
ENV = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def time_serve(cache: Path, timeout: float, extra: list[str] | None = None) -> tuple[float, str]:
    """Seconds from process start until /api/health answers 200; (seconds, stderr)."""
    port = free_port()
    cmd = [sys.executable, *(extra or []), "-m", "cgrs", "serve", "--host", HOST, "--port", str(port),
           "--log-level", "warning", "--cache-dir", str(cache)]
    log = tempfile.TemporaryFile(mode="w+")   # a file, not a pipe: -X importtime fills a pipe and blocks
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log, text=True, env=ENV)
    try:
        while time.perf_counter() - start < timeout:
            if proc.poll() is not None:
                log.seek(0)
                raise SystemExit(f"cgrs serve exited with {proc.returncode}:\n{log.read()[-3000:]}")
            try:
                with urllib.request.urlopen(f"http://{HOST}:{port}/api/health", timeout=2) as r:
                    if r.status == 200:
                        elapsed = time.perf_counter() - start
                        break
            except OSError:
                time.sleep(0.05)
        else:
            raise SystemExit(f"cgrs serve was not ready after {timeout:.0f}s")
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.seek(0)
        err = log.read()
        log.close()
    return elapsed, err


def time_search(cache: Path, query: str, timeout: float, extra: list[str] | None = None) -> tuple[float, str]:
    """Seconds for one ``cgrs search QUERY`` process; (seconds, stderr)."""
    cmd = [sys.executable, *(extra or []), "-m", "cgrs", "search", query, "-n", "5", "--cache-dir", str(cache)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"cgrs search exited with {done.returncode}:\n{done.stderr[-3000:]}")
    return elapsed, done.stderr


def heavy_imports(importtime_stderr: str) -> dict[str, float]:
    """{top-level package: ms} for the HEAVY packages in ``-X importtime`` output: the summed self time of
    the package's modules (its own cost, without the other packages it imports)."""
    out: dict[str, float] = {}
    for line in importtime_stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+\d+ \| \s*(\S+)", line)
        if m and m.group(2).partition(".")[0] in HEAVY:
            top = m.group(2).partition(".")[0]
            out[top] = out.get(top, 0.0) + int(m.group(1)) / 1000
    return out


def measure(name: str, timer, runs: int) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"cgrs-startup-{name}-") as tmp:
        cache = Path(tmp) / "cache"
        cold, _ = timer(cache)
        warm_store, _ = timer(cache)
        warm = [timer(cache)[0] for _ in range(runs)]
        _, err = timer(cache, ["-X", "importtime"])
    return {"cold": cold, "cold_process_warm_store": warm_store, "warm": warm,
            "warm_median": statistics.median(warm), "imports_ms": heavy_imports(err)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="warm processes per command")
    parser.add_argument("--query", default="a large white building in the center with a parking lot on its right")
    parser.add_argument("--timeout", type=float, default=900)
    parser.add_argument("--out", type=Path, default=RESULTS / "startup", help="writes OUT.md and OUT.json")
    args = parser.parse_args()

    info, before = machine_info(), load_average()
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import cgrs.cli"], check=True, env=ENV)
    import_s = time.perf_counter() - start
    results = {
        "serve": measure("serve", lambda cache, extra=None: time_serve(cache, args.timeout, extra), args.runs),
        "search": measure("search", lambda cache, extra=None: time_search(cache, args.query, args.timeout, extra), args.runs),
    }
    after = load_average()
    verdict = idle_verdict(before, after, info["cores"])
    lines = [f"## Start-up of `cgrs serve` and `cgrs search` (bench/bench_startup.py), {info['cpu']}", "",
             *header_markdown(info, before, after), "",
             f"Demo gallery (210 images), default models (`lite` encoder, precision auto; caption transfer; MiniLM); "
             f"`serve`: process start to the first `/api/health` answer; `search`: the whole process for "
             f"{args.query!r}; warm = median of {args.runs} processes. `python -c 'import cgrs.cli'`: {import_s:.2f} s.", "",
             "| command | cold (empty cache) | cold process, warm store | warm (median) | warm runs |",
             "|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| `cgrs {name}` | {r['cold']:.1f} s | {r['cold_process_warm_store']:.1f} s | "
                     f"{r['warm_median']:.1f} s | {', '.join(f'{t:.1f}' for t in r['warm'])} |")
    lines += ["", "Heavy packages imported (their modules' own import time in a warm `-X importtime` run, ms; absent = not imported):",
              "", "| package | " + " | ".join(f"`cgrs {n}`" for n in results) + " |",
              "|---|" + "---|" * len(results)]
    for pkg in HEAVY:
        cells = [f"{results[n]['imports_ms'][pkg]:.0f}" if pkg in results[n]["imports_ms"] else "absent" for n in results]
        lines.append(f"| {pkg} | " + " | ".join(cells) + " |")
    lines += ["", f"Run verdict: **{verdict}**. Target: warm `cgrs serve` start < 10 s on an idle machine."]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text)
    args.out.with_suffix(".json").write_text(json.dumps({"machine": info, "load_before": before, "load_after": after,
                                                         "verdict": verdict, "import_cli_s": import_s, **results},
                                                        indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
