"""Throughput of the ``openai`` captioner against a local chat-completions server with a fixed latency.

The server (tests/fake_openai_server.py) runs in its own process and answers every request after a
fixed delay (500 ms by default), like a remote model that takes that long per caption. With
``concurrency`` requests in flight the ceiling is ``concurrency / latency`` images per second; the
run shows how close the captioner (image decode + resize + JPEG + base64, the openai client, the
SQLite commit per caption) gets to it at concurrency 1, 8 and 32, and, with a zero-latency server,
how fast the client side alone can go (the point where the client, not the server, would be the limit).

    python bench/bench_openai_captioner.py [--latency 0.5] [--images DIR]

Writes bench/results/openai_captioner.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from cgrs.captioners import CAPTIONERS, CaptionStore, run_captioner  # noqa: E402
from cgrs.data.dataset import GalleryImage  # noqa: E402
from common import write_section  # noqa: E402

UCM = ROOT.parent / "shared" / "data" / "ucm_captions" / "images"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(latency: float) -> tuple[subprocess.Popen, str]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, str(ROOT / "tests" / "fake_openai_server.py"), "--port", str(port),
                             "--latency", str(latency)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return proc, f"http://127.0.0.1:{port}/v1"
        except OSError:
            time.sleep(0.05)
    proc.kill()
    raise RuntimeError("fake server did not start")


def gallery(source: Path | None, n: int, folder: Path) -> list[GalleryImage]:
    """``n`` distinct image files (copies of real aerial images, each made unique so none is a store hit)."""
    from PIL import Image

    files = sorted(source.glob("*.jpg"))[:n] if source and source.is_dir() else []
    images = []
    for i in range(n):
        path = folder / f"img{i:04d}.jpg"
        if files:
            image = Image.open(files[i % len(files)]).convert("RGB")
            image.paste((37 * i % 256, i // 7 % 256, 255 - i % 256), (0, 0, 16, 16))  # distinct content -> distinct key
            image.save(path, quality=95)
        else:
            Image.new("RGB", (256, 256), (i % 256, (i // 256) % 256, 90)).save(path)
        images.append(GalleryImage(path.stem, path))
    return images


def measure(base_url: str, images: list[GalleryImage], concurrency: int, workdir: Path) -> tuple[float, dict]:
    store_path = workdir / f"captions-{concurrency}-{time.monotonic_ns()}.sqlite"
    captioner = CAPTIONERS.create("openai:bench-model", base_url=base_url, concurrency=concurrency,
                                  timeout=30, max_retries=2)
    with CaptionStore(store_path) as store:
        start = time.perf_counter()
        report = run_captioner(captioner, images, store)
        elapsed = time.perf_counter() - start
    assert report.captioned == len(images), report.as_dict()
    return elapsed, report.as_dict()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--latency", type=float, default=0.5)
    parser.add_argument("--images", type=Path, default=UCM, help="folder of JPEGs to send (default: UCM-Captions)")
    parser.add_argument("--seconds", type=float, default=6.0, help="target duration of each run at the ceiling")
    args = parser.parse_args()

    workdir = Path(tempfile.mkdtemp(prefix="bench-openai-"))
    rows, client_rows = [], []
    try:
        n_max = max(int(32 / args.latency * args.seconds), 64)
        images = gallery(args.images, n_max, workdir)
        proc, base_url = start_server(args.latency)
        try:
            measure(base_url, images[:4], 4, workdir)  # warm up imports and connections
            for concurrency in (1, 8, 32):
                ceiling = concurrency / args.latency
                n = min(n_max, max(8, int(ceiling * args.seconds)))
                elapsed, _ = measure(base_url, images[:n], concurrency, workdir)
                rate = n / elapsed
                rows.append((concurrency, n, elapsed, rate, ceiling, rate / ceiling))
                print(f"concurrency {concurrency:>2}: {n} images in {elapsed:.2f}s = {rate:.1f} img/s "
                      f"(ceiling {ceiling:.0f}, {100 * rate / ceiling:.0f}%)", flush=True)
        finally:
            proc.terminate()
            proc.wait(5)
        proc, base_url = start_server(0.0)
        try:
            for concurrency in (8, 32):
                n = min(len(images), 400)
                elapsed, _ = measure(base_url, images[:n], concurrency, workdir)
                client_rows.append((concurrency, n, elapsed, n / elapsed))
                print(f"zero latency, concurrency {concurrency}: {n / elapsed:.0f} img/s", flush=True)
        finally:
            proc.terminate()
            proc.wait(5)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)

    source = f"{args.images} (256 px JPEGs)" if args.images.is_dir() else "synthetic 256 px images"
    body = [f"`python bench/bench_openai_captioner.py` — the `openai` captioner (official `openai` client, "
            f"`AsyncOpenAI`) against the local fake chat-completions server (`tests/fake_openai_server.py`, its own "
            f"process) answering every request after a fixed {args.latency * 1000:.0f} ms. Images: {source}, each "
            f"decoded, resized, JPEG-encoded and base64'd per request; every caption committed to SQLite as it "
            f"arrives. Ceiling = concurrency / latency.", "",
            "| concurrency | images | seconds | images/s | ceiling | of ceiling |", "|---:|---:|---:|---:|---:|---:|"]
    body += [f"| {c} | {n} | {e:.2f} | {r:.1f} | {cl:.0f} | {100 * f:.0f}% |" for c, n, e, r, cl, f in rows]
    body += ["", "Client side alone (the same server with zero latency: what the captioner can do when the server "
             "is not the limit):", "", "| concurrency | images | seconds | images/s |", "|---:|---:|---:|---:|"]
    body += [f"| {c} | {n} | {e:.2f} | {r:.0f} |" for c, n, e, r in client_rows]
    best_client = max(r for *_, r in client_rows)
    body += ["", f"Throughput follows concurrency / latency while that stays under the client's own rate "
             f"(about {best_client:.0f} images/s here, on {os.cpu_count()} shared cores): with a real server the "
             f"server's latency and its rate limits are the limit, not the captioner. GPT-4o takes seconds per "
             f"caption, so at concurrency 32 the limit is the account's RPM/TPM; set `rpm` / `tpm` to stay under them."]
    path = write_section("openai_captioner", "openai captioner throughput vs concurrency", "\n".join(body))
    print(path)


if __name__ == "__main__":
    main()
