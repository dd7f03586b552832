"""``cgrs calibrate``: fit alpha and the coarse-score normalisation of a triple by k-fold cross-validation."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from ..errors import DataError
from ..pipeline import Pipeline
from .app import app
from .common import (
    CacheOpt,
    CaptionerOpt,
    ConfigOpt,
    DeviceOpt,
    EncoderOpt,
    PoolingOpt,
    PromptOpt,
    RescorerOpt,
    TextEncoderOpt,
    TopKOpt,
    build_config,
    console,
    out,
    progress_bars,
)


def _command_line(ctx: typer.Context) -> str:
    """The calibrate command as given (options that differ from their defaults), for the record."""
    parts = ["cgrs", "calibrate"]
    for param in ctx.command.params:
        value = ctx.params.get(param.name)
        if value is None or value == param.default:
            continue
        parts += [param.opts[0], str(value)]
    return shlex.join(parts)


def _normalizations(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise DataError("--normalizations: give at least one of none, minmax, zscore")
    return values


@app.command()
def calibrate(ctx: typer.Context,
              data: Annotated[Path, typer.Option("--data", "-d", help="captions JSONL (file or folder) to fit on")],
              split: Annotated[str, typer.Option("--split", help="split to fit on (never the one you evaluate on)")] = "train",
              config: ConfigOpt = None, encoder: EncoderOpt = None, rescorer: RescorerOpt = None,
              captioner: CaptionerOpt = None, prompt: PromptOpt = None, text_encoder: TextEncoderOpt = None,
              top_k: TopKOpt = None, caption_pooling: PoolingOpt = None, cache_dir: CacheOpt = None,
              device: DeviceOpt = None,
              folds: Annotated[int, typer.Option("--folds", help="cross-validation folds (stratified by class)")] = 8,
              alpha_step: Annotated[float, typer.Option("--alpha-step", help="alpha grid step over [0, 1]")] = 0.05,
              normalizations: Annotated[str, typer.Option("--normalizations", help="coarse-score normalisations tried")] = "none,minmax,zscore",
              seed: Annotated[int, typer.Option("--seed", help="fold assignment seed")] = 0,
              output: Annotated[Optional[Path], typer.Option("--output", "-o", help="calibration file to update (default: calibration.json beside the captioner's reference set, else in the cache folder)")] = None) -> None:
    """Fit alpha and the normalisation for the (encoder, captioner, sentence encoder) triple by k-fold
    cross-validation on a train split; the result becomes the triple's default alpha."""
    from ..data import read_captions_jsonl
    from ..fusion.calibration import CalibrationSettings, default_calibration_path, write_calibration
    from ..pipeline.calibrate import calibrate as run_calibrate

    if not 0 < alpha_step <= 1:
        raise DataError(f"--alpha-step must be in (0, 1], got {alpha_step}")
    steps = int(round(1 / alpha_step))
    alphas = tuple(sorted({round(min(1.0, i * alpha_step), 4) for i in range(steps + 1)} | {1.0}))
    cfg = build_config(config, encoder=encoder, rescorer=rescorer, captioner=captioner, prompt=prompt,
                       text_encoder=text_encoder, top_k=top_k, caption_pooling=caption_pooling, cache_dir=cache_dir,
                       device=device)
    pipe = Pipeline(cfg)
    dataset = read_captions_jsonl(data, split=split)
    settings = CalibrationSettings(folds=folds, alphas=alphas, normalizations=_normalizations(normalizations), seed=seed)
    with progress_bars() as bars:
        result = run_calibrate(pipe, dataset, settings, bars, log=console.print)
    result.command = _command_line(ctx)
    path = write_calibration(result, output or default_calibration_path(cfg, pipe.captioner))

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
    out.print(f"wrote {path}; it is now the default alpha for {result.key['encoder']} + {result.key['captioner']} + "
              f"{result.key['text_encoder']} (an explicit --alpha wins)")
    pipe.close()
