"""Start-up of ``cgrs serve``, ``cgrs search`` and ``cgrs --help`` on the demo gallery (issues 12 and 21).

Three states, each in a new process:

- ``cold``: an empty cache folder, so the start-up includes embedding the 210 demo images (and, for
  ``search``, captioning its top-k; the ONNX graphs are exported once per machine, before this run);
- ``cold process, warm store``: the first new process after that, the stores filled;
- ``warm``: the median of ``--runs`` more processes (stores and the OS file cache warm), the commands
  interleaved round by round.

``serve`` is timed from the process start until ``/api/health`` answers and until its first
``/api/search`` answer; ``search`` until the process exits with its table printed; ``--help`` likewise.
A last run of each under ``python -X importtime`` lists the heavy packages the command imported and what
they cost (their modules' own time, that run), so lazy imports can be checked. Targets (issue 21): warm
``cgrs search`` < 3 s, ``cgrs --help`` < 1 s, warm ``cgrs serve`` first answer < 3 s.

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
import urllib.parse
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness import header_markdown, idle_verdict, load_average, machine_info  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
HOST = "127.0.0.1"
HEAVY = ("torch", "transformers", "sentence_transformers", "onnxruntime", "tokenizers", "safetensors",
         "efficientnet_pytorch", "scipy", "sklearn", "faiss", "ray", "matplotlib", "openai", "httpx", "fastapi",
         "uvicorn", "starlette", "PIL", "pydantic", "typer", "rich", "cachetools")
TARGETS = {"search": ("warm `cgrs search`", 3.0), "serve answer": ("warm `cgrs serve` first answer", 3.0),
           "help": ("`cgrs --help`", 1.0)}
ENV = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")


def free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def time_serve(cache: Path, query: str, timeout: float, extra: list[str] | None = None) -> tuple[float, float, str]:
    """Seconds from process start until /api/health answers 200, and until the first /api/search for ``query``
    has answered; (health s, answer s, stderr)."""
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
        url = f"http://{HOST}:{port}/api/search?" + urllib.parse.urlencode({"q": query, "k": 5})
        with urllib.request.urlopen(url, timeout=timeout) as r:
            r.read()
        answered = time.perf_counter() - start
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
    return elapsed, answered, err


def time_command(args: list[str], timeout: float, extra: list[str] | None = None) -> tuple[float, str]:
    """Seconds for one ``cgrs ARGS`` process; (seconds, stderr)."""
    cmd = [sys.executable, *(extra or []), "-m", "cgrs", *args]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=timeout)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"cgrs {args[0]} exited with {done.returncode}:\n{done.stderr[-3000:]}")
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


def measure(cache: Path, query: str, timeout: float, runs: int) -> dict:
    """Cold, cold-process-warm-store and warm times of each command (warm runs interleaved, the order rotating)."""
    search = lambda extra=None: time_command(["search", query, "-k", "5", "--cache-dir", str(cache)], timeout, extra)  # noqa: E731
    serve = lambda extra=None: time_serve(cache, query, timeout, extra)  # noqa: E731
    help_ = lambda extra=None: time_command(["--help"], timeout, extra)  # noqa: E731
    cold = {"search": search()[0]}
    health, answer, _ = serve()
    cold.update({"serve health": health, "serve answer": answer})
    warm_store = {"search": search()[0]}
    warm: dict[str, list[float]] = {"search": [], "serve health": [], "serve answer": [], "help": []}
    timers = ["search", "serve", "help"]
    for r in range(runs):
        for name in timers[r % 3:] + timers[:r % 3]:
            if name == "serve":
                health, answer, _ = serve()
                warm["serve health"].append(health)
                warm["serve answer"].append(answer)
            else:
                warm[name].append((search if name == "search" else help_)()[0])
    imports = {"search": heavy_imports(search(["-X", "importtime"])[1]), "serve": heavy_imports(serve(["-X", "importtime"])[2]),
               "help": heavy_imports(help_(["-X", "importtime"])[1])}
    return {"cold": cold, "cold_process_warm_store": warm_store, "warm": warm,
            "warm_median": {n: statistics.median(t) for n, t in warm.items()}, "imports_ms": imports}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=5, help="warm processes per command")
    parser.add_argument("--query", default="a large white building in the center with a parking lot on its right")
    parser.add_argument("--timeout", type=float, default=900)
    parser.add_argument("--out", type=Path, default=RESULTS / "startup", help="writes OUT.md and OUT.json")
    args = parser.parse_args()

    # the ONNX graphs are made once per machine (cgrs.onnx_cache): make them before anything is timed
    subprocess.run([sys.executable, "-c", "from cgrs.encoders.lite import LiteEncoder; from cgrs.text.minilm import OnnxMiniLM; "
                    "e = LiteEncoder(device='cpu'); e.image_session; e.text_session; OnnxMiniLM()"], check=True, env=ENV)
    info, before = machine_info(), load_average()
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import cgrs.cli"], check=True, env=ENV)
    import_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory(prefix="cgrs-startup-") as tmp:
        results = measure(Path(tmp) / "cache", args.query, args.timeout, args.runs)
    after = load_average()
    verdict = idle_verdict(before, after, info["cores"])
    med = results["warm_median"]
    lines = [f"## Start-up of `cgrs serve`, `cgrs search` and `cgrs --help` (bench/bench_startup.py), {info['cpu']}", "",
             *header_markdown(info, before, after), "",
             f"Demo gallery (210 images), default models (`lite` encoder, precision auto; caption transfer; MiniLM); "
             f"`serve`: process start to the first `/api/health` answer and to the first `/api/search` answer; `search`: "
             f"the whole process for {args.query!r}; warm = median of {args.runs} processes, the commands interleaved. "
             f"`python -c 'import cgrs.cli'`: {import_s:.2f} s.", "",
             "| command | cold (empty cache) | cold process, warm store | warm (median) | warm runs |",
             "|---|---|---|---|---|"]
    for name, runs in results["warm"].items():
        cold, first = results["cold"].get(name), results["cold_process_warm_store"].get(name)
        cells = [f"{v:.1f} s" if v is not None else "" for v in (cold, first)]
        label = "`cgrs --help`" if name == "help" else f"`cgrs {name}`"
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {med[name]:.2f} s | {', '.join(f'{t:.2f}' for t in runs)} |")
    lines += ["", "Heavy packages imported (their modules' own import time in a warm `-X importtime` run, ms; absent = not imported):",
              "", "| package | " + " | ".join(f"`cgrs {'--help' if n == 'help' else n}`" for n in results["imports_ms"]) + " |",
              "|---|" + "---|" * len(results["imports_ms"])]
    for pkg in HEAVY:
        cells = [f"{ms[pkg]:.0f}" if pkg in ms else "absent" for ms in results["imports_ms"].values()]
        lines.append(f"| {pkg} | " + " | ".join(cells) + " |")
    met = [f"{label} {med[name]:.2f} s (< {limit:g} s: {'met' if med[name] < limit else 'missed'})"
           for name, (label, limit) in TARGETS.items()]
    lines += ["", f"Run verdict: **{verdict}**. Targets: " + "; ".join(met) + "."]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text)
    args.out.with_suffix(".json").write_text(json.dumps({"machine": info, "load_before": before, "load_after": after,
                                                         "verdict": verdict, "import_cli_s": import_s, **results},
                                                        indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
