"""Recall of the embedded default on the UCM-Captions val split (both directions, both protocols).

    python bench/bench_quality.py [--data ../shared/data/ucm_captions] [--split val]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from cgrs.data import read_captions_jsonl
from cgrs.metrics import sampling_error
from cgrs.pipeline import Pipeline, PipelineConfig, evaluate, sweep_alpha
from common import REPO, RESULTS, ucm_split_args, write_section

PUBLISHED = {"R@1": 19.3, "R@5": 64.9, "R@10": 94.3}
TARGET_COARSE = {"R@1": 16.0, "R@5": 60.0, "R@10": 88.0}


def _shown(path: Path) -> str:
    """A path as a reader of the repository would type it (relative to the repository root when possible)."""
    import os

    return os.path.relpath(path.resolve(), REPO)


def _verdict(values: dict, target: dict) -> str:
    """'met' or what falls short, per K (text-to-image, strict)."""
    short = [f"{k} {values[k]:.2f} < {target[k]}" for k in target if values[k] < target[k]]
    return "met" if not short else "not met (" + "; ".join(short) + ")"


def main() -> None:
    args = ucm_split_args(__doc__)
    data = read_captions_jsonl(args.data, split=args.split)
    alphas = [i / 10 for i in range(11)]
    with tempfile.TemporaryDirectory() as cache:
        pipe = Pipeline(PipelineConfig(cache_dir=Path(cache)))
        start = time.perf_counter()
        report = evaluate(pipe, data)
        elapsed = time.perf_counter() - start
        sweep = sweep_alpha(pipe, data, alphas)
        line_pipe = Pipeline(PipelineConfig(cache_dir=Path(cache), caption_pooling="max"))
        line_sweep = sweep_alpha(line_pipe, data, alphas)
        encoder_id, captioner_id = pipe.encoder.id, pipe.captioner.id
    plot = RESULTS / f"alpha_sweep_ucm_{args.split}.png"
    from cgrs.report.plots import alpha_sweep

    alpha_sweep(line_sweep, plot, title=f"UCM-Captions {args.split}: alpha sweep (caption pooling max)")
    strict = report.summary()["strict"]
    rows = ["| | R@1 | R@5 | R@10 |", "|---|---|---|---|"]
    for name, values in (("lite coarse", strict["coarse"]), ("target for coarse", TARGET_COARSE),
                         (f"lite + caption rerank (alpha {report.fusion['alpha']:g})", strict["reranked"]),
                         ("best published (test split)", PUBLISHED),
                         ("maximum achievable (duplicate captions)", report.ceiling.get("strict", {}))):
        rows.append(f"| {name} | " + " | ".join(f"{values.get(k, float('nan')):.2f}" for k in ("R@1", "R@5", "R@10")) + " |")
    best = {}
    for name, result in (("whole", sweep), ("max", line_sweep)):
        alpha = result.best("strict")
        i = alphas.index(alpha)
        best[name] = (alpha, {k: result.table["strict"][k][i] for k in result.table["strict"]})
    n = report.queries
    se = sampling_error(strict["coarse"]["R@1"], n)
    body = "\n".join([
        f"`cgrs evaluate --data {_shown(args.data)} --split {args.split}` with the embedded default "
        f"(encoder `{encoder_id}`, captioner `{captioner_id}`, alpha {report.fusion['alpha']:g} "
        f"({report.fusion['source']}), top-20, normalisation {report.fusion['normalization']}), "
        f"from an empty cache: {elapsed:.0f} s.",
        "", "Text-to-image, strict protocol:", "", *rows, "",
        f"Targets (issue 2): coarse >= {' / '.join(f'{v:g}' for v in TARGET_COARSE.values())}: "
        f"**{_verdict(strict['coarse'], TARGET_COARSE)}**; "
        f"reranked above the best published numbers: **{_verdict(strict['reranked'], PUBLISHED)}**. "
        f"With {n} queries the binomial sampling error of the coarse R@1 is about {se:.1f} points. "
        "Caption transfer (the embedded captioner, not a VLM) returns captions of *other*, similar images: it "
        "mostly restates the class stage 1 already found, so it cannot add the instance detail that GPT-4o "
        "captions give the paper; a tuning script measured its settings (none beat the coarse R@1 at alpha 0.3; removed on 2026-12-17).",
        "", "Best alpha on this split (strict, mean of R@1/5/10): "
        + "; ".join(f"caption pooling `{name}`: alpha {a:.1f} gives "
                    + " / ".join(f"{v[k]:.2f}" for k in sorted(v, key=lambda x: int(x.split('@')[1])))
                    for name, (a, v) in best.items()) + ".",
        "", "All stages, directions and protocols:", "", report.markdown(), "",
        "Alpha sweep (text-to-image, reranked; alpha = 1 is the coarse ranking), caption pooling `whole`:", "",
        sweep.markdown(), "", "Caption pooling `max` (the best of the captioner's 3 lines):", "", line_sweep.markdown(), "",
        f"![alpha sweep](results/{plot.name})",
    ])
    print(write_section("quality", f"Retrieval quality: UCM-Captions {args.split}", body))


if __name__ == "__main__":
    main()
