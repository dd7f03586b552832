"""``cgrs demo``: the embedded default end to end on the shipped demo gallery, with a short report."""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..assets import DEMO_GALLERY
from ..data import read_captions_jsonl
from ..io import atomic_write
from ..pipeline import EvalReport, Pipeline, prepare, report_from
from .common import out, print_report, progress_bars

PUBLISHED = ("Best published UCM-Captions text-to-image (CLIP ViT-B/32 fine-tuned on remote sensing, "
             "RemoteCLIP and others; test split, strict): R@1 19.3, R@5 64.9, R@10 94.3")


def run_demo(pipe: Pipeline, output: Path, query: str) -> EvalReport:
    """The embedded default on the demo gallery: recall tables, the alpha in use and where it came
    from, the alpha sweep, an example search, ``REPORT.md`` and the HTML report (``index.html``)."""
    from ..report import report_from_prepared, sweep_for

    started = time.perf_counter()
    dataset = read_captions_jsonl(DEMO_GALLERY, split="val")
    ks = (1, 5, 10)
    with progress_bars() as bars:
        prep = prepare(pipe, dataset, ks, bars)
    cfg = pipe.config
    fusion = pipe.fusion_settings()
    report = report_from(pipe, prep)
    print_report(report)
    out.print(f"fusion: {fusion.describe()}")
    out.print(PUBLISHED)
    sweep = sweep_for(pipe, prep, [i / 20 for i in range(21)])
    output.mkdir(parents=True, exist_ok=True)
    example = pipe.search(prep.gallery, [query], alpha=fusion.alpha)[0]
    html = report_from_prepared(pipe, prep, output, sweep, title="cgrs demo: the embedded default on UCM-Captions val")
    elapsed = time.perf_counter() - started

    lines = [
        "# cgrs demo: the embedded default on UCM-Captions val", "",
        f"Stage 1 `{pipe.encoder.id}`; captions `{pipe.captioner.id}` (caption transfer, not a VLM); "
        f"sentence encoder `{pipe.text_encoder.id}`; top-{cfg.top_k} re-ranked with alpha {fusion.alpha:g}, "
        f"coarse normalisation `{fusion.normalization}`; alpha from: {fusion.source}.", "",
        "The HTML report with sample queries, recall curves and per-class recall: [index.html](index.html).", "",
        report.markdown(), "", PUBLISHED + ".", "",
        "Under the strict protocol only the query's own image counts, although duplicate captions describe "
        "several images equally well; the ceiling row is the best any system can reach.", "",
        "## Alpha sweep (text-to-image)", "",
        "The sweep is measured on the demo gallery itself; the alpha in use was not chosen on it "
        f"({fusion.source}).", "", "![alpha sweep](alpha_sweep.png)", "", sweep.markdown(), "",
        f"## Example search: {query!r}", "", "| rank | image | coarse rank | coarse | caption score | final | caption |",
        "|---|---|---|---|---|---|---|",
    ]
    for hit in example.hits[:10]:
        lines.append(f"| {hit.final_rank} | {hit.image_id} | {hit.coarse_rank} | {hit.coarse_score:.3f} | "
                     f"{'-' if hit.caption_score is None else f'{hit.caption_score:.3f}'} | {hit.final_score:.3f} | "
                     f"{(hit.caption or '').replace('|', '/').replace(chr(10), ' / ')[:160]} |")
    lines += ["", f"Total time {elapsed:.1f} s; stage timings (s): " +
              ", ".join(f"{k} {v:.2f}" for k, v in prep.timings.items() if isinstance(v, float))]
    atomic_write(output / "REPORT.md", "\n".join(lines) + "\n")
    atomic_write(output / "results.json", json.dumps(report.to_json(), indent=2) + "\n")
    out.print(f"report: {html}  (and {output / 'REPORT.md'}, {output / 'alpha_sweep.png'}; {elapsed:.1f} s)")
    pipe.close()
    return report
