"""``cgrs train``: train a stage-1 model; trainers are picked by name (``--model``)."""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import typer

from ..io import load_toml
from ..registry import Registry, dataclass_options, validate_options
from .app import app
from .common import console, out, parse_set, stage_progress

Trainer = tuple[type, Callable[..., dict]]  # (config dataclass, train(config, progress=fn(stage, done, total)))
TRAINERS: Registry[Trainer] = Registry("trainer")


@TRAINERS.register("lite", "lite heads (frozen EfficientNet-Lite0 + MiniLM) on a captions JSONL train split", argument=None)
def _lite() -> Trainer:
    from ..training.lite import LiteTrainConfig, train_lite

    return LiteTrainConfig, train_lite


@TRAINERS.register("geotext", "the GeoText-1652 baseline (ITC + ITM + grounding + spatial) on a GeoText train.json",
                   argument=None)
def _geotext() -> Trainer:
    from ..training.geotext import GeoTextTrainConfig, train_geotext

    return GeoTextTrainConfig, train_geotext


def _config_values(path: Optional[Path], model: str) -> dict[str, Any]:
    if path is None:
        return {}
    data = load_toml(path)
    return dict(data.get("train", {}).get(model, data.get("train", {})))


@app.command()
def train(model: Annotated[str, typer.Option("--model", "-m", help="lite | geotext")] = "lite",
          data: Annotated[Optional[Path], typer.Option("--data", "-d", help="training data (lite: captions JSONL or folder; geotext: train.json)")] = None,
          output: Annotated[Optional[Path], typer.Option("--output", "-o", help="model folder to write")] = None,
          config: Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML with a [train] (or [train.<model>]) table of trainer fields")] = None,
          epochs: Annotated[Optional[int], typer.Option("--epochs", help="passes over the training data (default: the trainer's)")] = None,
          lr: Annotated[Optional[float], typer.Option("--lr", help="peak learning rate (default: the trainer's)")] = None,
          batch_size: Annotated[Optional[int], typer.Option("--batch-size", help="examples per step (default: the trainer's)")] = None,
          seed: Annotated[Optional[int], typer.Option("--seed", help="random seed (default: the trainer's; lite 0, geotext 42)")] = None,
          cache_dir: Annotated[Optional[Path], typer.Option("--cache-dir", help="feature cache (lite)")] = None,
          device: Annotated[Optional[str], typer.Option("--device", help="cpu | cuda | cuda:<n> (default: cuda when available)")] = None,
          set_: Annotated[Optional[list[str]], typer.Option("--set", help="any other trainer field: --set name=value (a TOML value, else text; checked against the trainer's fields)")] = None) -> None:
    """Train a stage-1 model; writes the weights and a model card with the command, data and val numbers.
    Use the result with `--encoder lite:<output folder>` (lite) or `--encoder geotext:<checkpoint>` (geotext)."""
    config_cls, run = TRAINERS.create(model, source="--model")
    options, owner = dataclass_options(config_cls), f"trainer {model!r}"
    values = _config_values(config, model)
    if config is not None:  # the file alone first, so that its errors name it
        validate_options(options, values, owner, f"config file {config}")
    flags = {"data": data, "output": output, "epochs": epochs, "lr": lr, "batch_size": batch_size, "seed": seed,
             "cache_dir": cache_dir, "device": device, **parse_set(set_)}
    values.update({key: value for key, value in flags.items() if value is not None})
    if "command" in {f.name for f in dataclasses.fields(config_cls)}:
        values.setdefault("command", "cgrs " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    checked = validate_options(options, values, owner, "flags")
    cfg = config_cls(**checked.model_dump(exclude_unset=True, by_alias=True))
    with stage_progress() as progress:
        result = run(cfg, progress=progress)
    out.print_json(json.dumps(result, default=str))
    console.print(f"trained {model}; output: {getattr(cfg, 'output', None)}")
