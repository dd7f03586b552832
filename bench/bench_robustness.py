"""Retrieval under corrupted gallery images: the embedded default on UCM-Captions val.

    python bench/bench_robustness.py [--data ../shared/data/ucm_captions] [--split val]
        [--corrupt all:1,all:3,all:5] [--cache-dir DIR] [--max-images N] [--out-dir bench/results]

Every corruption of ``cgrs.data.corrupt`` (ImageNet-C severities) at severities 1, 3 and 5: the
gallery images are corrupted (queries stay clean), embedded and captioned under their own store
keys, and text-to-image recall of the coarse and the caption-reranked rankings is measured for both
protocols. Writes ``robustness.md``, ``robustness.png`` (strict protocol) and ``robustness.json``.
The question: does caption reranking make text retrieval more or less robust than stage 1 alone?

CPU-heavy (30 corrupted galleries of 210 images, each embedded and captioned). ``--cache-dir``
keeps the stores and corrupted images, so a rerun resumes; ``--max-images`` is for a smoke test.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from cgrs.data import read_captions_jsonl
from cgrs.data.corrupt import parse_corruptions
from cgrs.metrics import sampling_error
from cgrs.pipeline import Pipeline, PipelineConfig
from cgrs.pipeline.robustness import evaluate_corruptions
from common import REPO, RESULTS, machine, stamp


def _args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data" / "ucm_captions")
    parser.add_argument("--split", default="val")
    parser.add_argument("--corrupt", default="all:1,all:3,all:5", help="corruption spec (cgrs evaluate --corrupt)")
    parser.add_argument("--cache-dir", type=Path, default=None, help="stores and corrupted images (default: a temp dir)")
    parser.add_argument("--max-images", type=int, default=None, help="first N gallery images only (smoke test)")
    parser.add_argument("--out-dir", type=Path, default=RESULTS)
    return parser.parse_args()


def _progress(label: str, total: int):
    if total > 0:
        print(f"  {label}: {total}", flush=True)
    return lambda _n: None


def summary(report, alpha_note: str) -> str:
    """The markdown section: what ran, the verdict per protocol, then the full tables."""
    lines = [f"Embedded default ({alpha_note}) on `{report.dataset}`: {report.images} images, {report.queries} "
             f"queries (clean text), gallery images corrupted; text-to-image. Relative drop = mean over "
             f"R@{', R@'.join(map(str, report.ks))} of (clean - corrupted) / clean, averaged over "
             f"{len(report.corrupted)} corruption x severity runs.", ""]
    for protocol in report.protocols:
        stages = report.stages(protocol)
        first, last = stages[0], stages[-1]
        a, b = report.drop(protocol, first), report.drop(protocol, last)
        r1 = report.clean[protocol][last][report.ks[0]]
        verdict = ("loses less under corruption than" if b < a else "loses more under corruption than"
                   if b > a else "loses as much as")
        lines.append(f"- `{protocol}`: {last} {verdict} {first}: mean relative drop {b:.1f}% vs {a:.1f}% "
                     f"(clean {last} R@{report.ks[0]} {r1:.2f}, sampling error about "
                     f"{sampling_error(r1, report.queries):.1f} points per run).")
    return "\n".join(lines + ["", report.markdown()])


def main() -> None:
    args = _args()
    host = machine()   # the load average at the start
    corruptions = parse_corruptions(args.corrupt)
    data = read_captions_jsonl(args.data, split=args.split)
    if args.max_images:
        data = data.subset(max_images=args.max_images)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache_dir or Path(tmp)
        pipe = Pipeline(PipelineConfig(cache_dir=cache))
        fusion = pipe.fusion_settings()
        start = time.perf_counter()
        report = evaluate_corruptions(pipe, data, corruptions, (1, 5, 10), _progress)
        elapsed = time.perf_counter() - start
        note = (f"encoder `{pipe.encoder.id}`, captioner `{pipe.captioner.id}`, alpha {fusion.alpha} "
                f"({fusion.source}), normalisation {fusion.normalization}")
        pipe.close()
    png = args.out_dir / "robustness.png"
    from cgrs.report.plots import robustness

    robustness(report, png, "strict" if "strict" in report.protocols else None, f"{data.name}")
    (args.out_dir / "robustness.json").write_text(json.dumps(
        {**report.to_json(), "machine": machine(), "date": stamp(), "seconds": round(elapsed, 1)}, indent=2) + "\n")
    body = summary(report, note) + f"\n![recall under corruption]({png.name})\n\nWall time {elapsed:.0f} s.\n"
    path = args.out_dir / "robustness.md"
    path.write_text(f"## Retrieval under corruption: {data.name}\n\nMachine: {host}. Date: {stamp()}.\n\n{body}")
    print(path.read_text())


if __name__ == "__main__":
    main()
