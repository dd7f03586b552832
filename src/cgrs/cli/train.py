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
from ..registry import Registry, dataclass_options, parse_key_values, validate_options
from .app import app
from .common import console, out, stage_progress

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
          config: Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML with a \\[train] (or \\[train.<model>]) table of trainer fields")] = None,
          epochs: Annotated[Optional[int], typer.Option("--epochs")] = None,
          lr: Annotated[Optional[float], typer.Option("--lr")] = None,
          batch_size: Annotated[Optional[int], typer.Option("--batch-size")] = None,
          seed: Annotated[Optional[int], typer.Option("--seed")] = None,
          cache_dir: Annotated[Optional[Path], typer.Option("--cache-dir", help="feature cache (lite)")] = None,
          device: Annotated[Optional[str], typer.Option("--device")] = None,
          set_: Annotated[Optional[list[str]], typer.Option("--set", help="any other trainer field: --set name=value (a JSON value, else text; checked against the trainer's fields)")] = None) -> None:
    """Train a stage-1 model; writes the weights and a model card with the command, data and val numbers."""
    config_cls, run = TRAINERS.create(model, source={"*": "flag --model"})
    values = _config_values(config, model)
    sources = {key: f"config file {config}" for key in values}
    flags = {"data": data, "output": output, "epochs": epochs, "lr": lr, "batch_size": batch_size, "seed": seed,
             "cache_dir": cache_dir, "device": device}
    for key, value in flags.items():
        if value is not None:
            values[key], sources[key] = value, f"flag --{key.replace('_', '-')}"
    for key, raw in parse_key_values(set_, flag="--set").items():
        try:
            values[key] = json.loads(raw)
        except json.JSONDecodeError:
            values[key] = raw
        sources[key] = "flag --set"
    fields = {f.name for f in dataclasses.fields(config_cls)}
    if "command" in fields:
        values.setdefault("command", "cgrs " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    checked = validate_options(dataclass_options(config_cls), values, f"trainer {model!r}", sources)
    cfg = config_cls(**checked.model_dump(exclude_unset=True, by_alias=True))
    with stage_progress() as progress:
        result = run(cfg, progress=progress)
    out.print_json(json.dumps(result, default=str))
    console.print(f"trained {model}; output: {getattr(cfg, 'output', None)}")
