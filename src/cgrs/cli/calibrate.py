"""``cgrs calibrate``: fit alpha and the coarse-score normalisation of a triple by k-fold cross-validation."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from ..errors import DataError
from .app import app
from .common import PIPELINE_FLAGS, adds_flags, console, open_pipeline, out, progress_bars


def _command_line(ctx: typer.Context) -> str:
    """The calibrate command as given (options that differ from their defaults), for the record."""
    parts = ["cgrs", "calibrate"]
    for param in ctx.command.params:
        value = ctx.params.get(param.name)
        if value is None or value == param.default:
            continue
        for item in value if isinstance(value, (list, tuple)) else [value]:
            parts += [param.opts[0], str(item)]
    return shlex.join(parts)


def _normalizations(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise DataError("--normalizations: give at least one of none, minmax, zscore")
    return values


@app.command()  # alpha and the normalisation are what it fits: no --alpha, no --normalization
@adds_flags("flags", {k: v for k, v in PIPELINE_FLAGS.items() if k not in ("alpha", "normalization")})
def calibrate(ctx: typer.Context, flags: dict,
              data: Annotated[Path, typer.Option("--data", "-d", help="captions JSONL (file or folder) to fit on")],
              split: Annotated[str, typer.Option("--split", help="split to fit on (never the one you evaluate on)")] = "train",
              folds: Annotated[int, typer.Option("--folds", help="cross-validation folds (stratified by class)")] = 8,
              alpha_step: Annotated[float, typer.Option("--alpha-step", help="alpha grid step over [0, 1]")] = 0.05,
              normalizations: Annotated[str, typer.Option("--normalizations", help="coarse-score normalisations tried")] = "none,minmax,zscore",
              seed: Annotated[int, typer.Option("--seed", help="fold assignment seed")] = 0,
              output: Annotated[Optional[Path], typer.Option("--output", "-o", help="calibration file to update (default: --calibration, else calibration.json in the cache folder, which later runs read)")] = None) -> None:
    """Fit alpha and the normalisation for the (encoder, captioner, sentence encoder) triple by k-fold
    cross-validation on a train split; the result becomes the triple's default alpha."""
    from ..data import read_captions_jsonl
    from ..fusion.calibration import CalibrationSettings, calibration_files, write_calibration
    from ..pipeline import calibrate as run_calibrate

    if not 0 < alpha_step <= 1:
        raise DataError(f"--alpha-step must be in (0, 1], got {alpha_step}")
    steps = int(round(1 / alpha_step))
    alphas = tuple(sorted({round(min(1.0, i * alpha_step), 4) for i in range(steps + 1)} | {1.0}))
    pipe = open_pipeline(flags, cache="write")
    cfg = pipe.config
    dataset = read_captions_jsonl(data, split=split)
    settings = CalibrationSettings(folds=folds, alphas=alphas, normalizations=_normalizations(normalizations), seed=seed)
    with progress_bars() as bars:
        result = run_calibrate(pipe, dataset, settings, bars, log=console.print)
    result.command = _command_line(ctx)
    path = write_calibration(result, output or calibration_files(cfg, pipe.captioner)[0])

    table = Table(title=f"{result.data} split {result.split}: {folds}-fold cross-validation, strict text-to-image "
                        "(R@1 / R@5 / R@10)")
    for column in ("fold", "images", "queries", "coarse", f"chosen (alpha {result.alpha:g}, {result.normalization})", "alpha 0.3"):
        table.add_column(column, justify="right")
    cell = lambda rec: " / ".join(f"{v:.2f}" for v in rec["strict"].values())  # noqa: E731
    for fold in result.folds:
        table.add_row(str(fold["fold"]), str(fold["images"]), str(fold["queries"]), cell(fold["coarse"]),
                      cell(fold["chosen"]), cell(fold["paper_alpha"]))
    mean = result.summary["mean_recall"]
    table.add_row("mean", "", "", cell(mean["coarse"]), cell(mean["chosen"]), cell(mean["paper_alpha"]))
    out.print(table)
    diff = result.summary["chosen_minus_coarse"]
    out.print(f"chosen: alpha {result.alpha:g}, normalisation {result.normalization!r} (objective {result.objective:.2f}: "
              f"{result.objective_name}; chosen - coarse {diff['mean']:+.2f} ± {diff['se_over_folds']:.2f} over folds)")
    out.print("best alpha per normalisation: " + ", ".join(f"{n} {v['alpha']:g} ({v['objective']:.2f})"
                                                            for n, v in result.by_normalization.items()))
    triple = f"{result.key['encoder']} + {result.key['captioner']} + {result.key['text_encoder']}"
    if path.resolve() in [p.resolve() for p in calibration_files(cfg, pipe.captioner)]:
        out.print(f"wrote {path}; it is now the default alpha for {triple} with this cache (an explicit --alpha wins)")
    else:
        out.print(f"wrote {path}; pass --calibration {path} (or set calibration in the config) to use it for {triple}")
    pipe.close()
