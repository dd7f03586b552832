"""What the commands share: the pipeline and dataset flags (declared once), config assembly, consoles,
progress bars and the checks run before any work."""

from __future__ import annotations

import contextlib
import functools
import inspect
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Any, Callable, Optional

import tomllib
import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

from ..errors import DataError
from ..io import check_text
from ..progress import WIDE, console, progress_bars, stage_progress  # noqa: F401  (the commands take them from here)

# User and model text is data: no console reads markup. Piped or redirected output keeps its full width.
out = Console(markup=False, emoji=False, highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else WIDE)

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML config file (top level or a [pipeline] table; relative paths are the file's); flags override its values")]
CacheOpt = Annotated[Optional[Path], typer.Option("--cache-dir", help="where the embedding and caption stores live (default: CGRS_CACHE_DIR, else the user cache folder, e.g. ~/.cache/cgrs)")]
DeviceOpt = Annotated[Optional[str], typer.Option("--device", help="cpu | cuda | cuda:1 | mps (default: cpu for the embedded default, else cuda when available)")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="any config value, KEY=VALUE or SECTION.KEY=VALUE, e.g. top_k=30, encoder_options.precision=fp32, captioner_options.concurrency=16 (TOML values; repeatable)")]

# The flags of every command that builds a pipeline, declared once (``pipeline_flags``); None = not given.
PIPELINE_FLAGS: dict[str, Any] = {
    "config": ConfigOpt,
    "encoder": Annotated[Optional[str], typer.Option("--encoder", "-e", help="stage-1 encoder: lite | lite:<folder> | hf:<model> | geotext:<checkpoint>")],
    "index": Annotated[Optional[str], typer.Option("--index", help="exact | faiss-flat | faiss-hnsw | faiss-ivf")],
    "rescorer": Annotated[Optional[str], typer.Option("--rescorer", help="optional rescoring stage, e.g. geotext-itm:<checkpoint>")],
    "k_itm": Annotated[Optional[int], typer.Option("--k-itm", help="candidates the rescorer rescores (default 256)")],
    "captioner": Annotated[Optional[str], typer.Option("--captioner", help="retrieval | openai:<model> | transformers:<model>")],
    "prompt": Annotated[Optional[str], typer.Option("--prompt", help="caption prompt text or @file (default: the paper's)")],
    "text_encoder": Annotated[Optional[str], typer.Option("--text-encoder", help="minilm | st:<model> | bert-mean:<model>")],
    "top_k": Annotated[Optional[int], typer.Option("--top-k", help="candidates re-ranked with captions (default 20, the paper's); results beyond them follow in coarse order")],
    "alpha": Annotated[Optional[float], typer.Option("--alpha", help="weight of the coarse score in [0, 1] (default: the calibrated alpha of the captioner, else the paper's 0.3)")],
    "normalization": Annotated[Optional[str], typer.Option("--normalization", help="coarse-score normalisation: auto | none | minmax | zscore")],
    "caption_pooling": Annotated[Optional[str], typer.Option("--caption-pooling", help="whole | max (best line of a multi-line caption)")],
    "calibration": Annotated[Optional[Path], typer.Option("--calibration", help="calibration file for the default alpha (default: the cache folder's, then the shipped one)")],
    "cache_dir": CacheOpt,
    "device": DeviceOpt,
    "executor": Annotated[Optional[str], typer.Option("--executor", help="local | ray (options: --set executor_options.KEY=VALUE)")],
    "set": SetOpt,
}
DATA_FLAGS: dict[str, Any] = {
    "data": Annotated[Optional[Path], typer.Option("--data", "-d", help="image folder, captions JSONL (file or folder) or GeoText .json; default: the demo gallery")],
    "split": Annotated[Optional[str], typer.Option("--split", help="split of a captions JSONL (default: val for the demo gallery, all otherwise)")],
    "queries": Annotated[Optional[Path], typer.Option("--queries", help="queries file (q_00001<TAB>text) for an image folder")],
    "image_root": Annotated[Optional[Path], typer.Option("--image-root", help="image root of a GeoText json (default: its folder)")],
    "off_by_one": Annotated[bool, typer.Option("--off-by-one", help="GeoText: the official code's building-id quirk (for leaderboard comparison)")],
}


def adds_flags(group: str, flags: dict[str, Any]) -> Callable[[Callable], Callable]:
    """A decorator adding ``flags`` to a command's options; the command gets them as one dict ``group``."""
    def decorator(command: Callable) -> Callable:
        signature = inspect.signature(command, eval_str=True)
        own = [p for name, p in signature.parameters.items() if name != group]
        added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=False if name == "off_by_one" else None,
                                   annotation=annotation) for name, annotation in flags.items()]

        @functools.wraps(command)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            return command(*args, **{group: {name: kwargs.pop(name) for name in flags}}, **kwargs)

        params = own + added
        wrapper.__signature__ = signature.replace(parameters=params)
        wrapper.__annotations__ = {p.name: p.annotation for p in params}
        del wrapper.__wrapped__  # typer must read the new signature, not the command's
        return wrapper

    return decorator


pipeline_flags = adds_flags("flags", PIPELINE_FLAGS)
data_flags = adds_flags("data", DATA_FLAGS)


def parse_set(pairs: list[str] | None) -> dict[str, Any]:
    """``--set`` pairs (``registry.parse_key_values``) as config values: ``top_k=30`` -> {"top_k": 30},
    ``encoder_options.precision=fp32`` -> {"encoder_options": {"precision": "fp32"}}; a value is read as
    TOML, else kept as text."""
    from ..registry import parse_key_values

    values: dict[str, Any] = {}
    for key, raw in parse_key_values(pairs, flag="--set").items():
        section, _, name = key.rpartition(".")
        if not name or "." in section:
            raise DataError(f"--set {key}={raw}: expected KEY=VALUE or SECTION.KEY=VALUE")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        (values.setdefault(section, {}) if section else values)[name] = value
    return values


def build_config(config: Optional[Path] = None, cache: Optional[str] = None, **flags: Any):
    """The config file's values, then the flags that are not None (``set``: the ``--set`` pairs, beneath the
    named flags); with ``cache`` ("write": the command stores into the cache; "read": a read-only cache will
    do) the cache folder is checked (and created) before any work (``check_cache_dir``)."""
    from ..pipeline import PipelineConfig

    values = parse_set(flags.pop("set", None))
    where = "--cache-dir" if flags.get("cache_dir") is not None else "--set cache_dir" if "cache_dir" in values else None
    for key, value in flags.items():
        if value is not None:
            values[key] = {**values.get(key, {}), **value} if isinstance(value, dict) else value
    cfg = PipelineConfig.load(config, **values)
    if cache is not None:
        where = where or (f"cache_dir of {config}" if "cache_dir" in cfg.model_fields_set else "CGRS_CACHE_DIR"
                          if os.environ.get("CGRS_CACHE_DIR", "").strip() else "the default cache folder")
        check_cache_dir(cfg.cache_dir, where, writable=cache == "write")
    return cfg


def open_pipeline(flags: dict[str, Any], cache: Optional[str] = "read", **values: Any):
    """The ``Pipeline`` of the pipeline flags (plus ``values``), checked before any model loads."""
    from ..pipeline import Pipeline

    return Pipeline(build_config(cache=cache, **{**flags, **{k: v for k, v in values.items() if v is not None}}))


def load_dataset(data: dict[str, Any]):
    """The dataset the data flags name (the demo gallery's val split by default)."""
    from ..assets import DEMO_GALLERY
    from ..data import open_dataset

    if data.get("data") is None:
        return open_dataset(DEMO_GALLERY, data.get("split") or "val")
    return open_dataset(data["data"], data.get("split"), data.get("queries"), data.get("image_root"),
                        bool(data.get("off_by_one")))


def build_gallery(pipe, dataset, bars=None):
    """The dataset's gallery embedded (what the store lacks) and indexed, with a progress bar (of ``bars``,
    else of its own)."""
    with contextlib.nullcontext(bars) if bars else progress_bars() as bars:
        return pipe.build_index(dataset.images, bars("embed gallery", pipe.pending_embeddings(dataset.images)),
                                root=dataset.root)


def print_report(report) -> None:
    """Recall tables of an ``EvalReport`` (one per direction; the strict ceiling dimmed), for evaluate and demo."""
    for direction, protocols in report.results.items():
        table = Table(title=f"{report.dataset}: {direction.replace('_', '-')}")
        for column in ("protocol", "stage", *[f"R@{k}" for k in report.ks], "mR"):
            table.add_column(column, justify="right")
        for protocol, stages in protocols.items():
            for stage, r in stages.items():
                table.add_row(protocol, stage, *[f"{r.recalls[k]:.2f}" for k in report.ks], f"{r.mean_recall:.2f}")
            if direction == "text_to_image" and protocol in report.ceiling:
                c = report.ceiling[protocol]
                table.add_row(protocol, Text("max. achievable", "dim"),
                              *[Text(f"{c.get(f'R@{k}', 0):.2f}", "dim") for k in report.ks], "")
        out.print(table)


# -- checks run at the top of a command, before any model loads or any work starts -------------------
def check_range(value: float | None, flag: str, low: float | None = None, high: float | None = None) -> None:
    """Refuse a numeric flag outside [low, high] (None: unbounded; a None value is not checked).

    Example:
        >>> check_range(10, "-k", low=1)
    """
    if value is None:
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise DataError(f"{flag} {value}: must be a finite number")
    if (low is not None and value < low) or (high is not None and value > high):
        bounds = (f"between {low} and {high}" if low is not None and high is not None
                  else f"at least {low}" if low is not None else f"at most {high}")
        raise DataError(f"{flag} {value}: must be {bounds}")


def check_query_text(text: str, what: str = "query") -> str:
    """Refuse an empty or blank query or one that is not valid text (a lone surrogate); returns the text."""
    if not text.strip():
        raise DataError(f"{what} {text!r} is empty: give the words to search for")
    return check_text(text, what)


def _first_existing(path: Path) -> Path:
    probe = path
    while not probe.exists() and probe.parent != probe:
        probe = probe.parent
    return probe


def _check_writable_folder(folder: Path, flag: str, path: Path) -> None:
    """Create ``folder`` (and its parents) and prove it takes a file, or raise naming ``flag``."""
    blocker = _first_existing(folder)
    if blocker.exists() and not blocker.is_dir():
        raise DataError(f"{flag} {path}: {blocker} is a file, not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle, probe = tempfile.mkstemp(dir=folder, prefix=".cgrs-write-test-")
        os.close(handle)
        os.unlink(probe)
    except OSError as exc:
        raise DataError(f"{flag} {path}: cannot write in {folder} ({exc.strerror or exc}); pick a writable place") from None


def check_output_file(path: Path | None, flag: str) -> Path | None:
    """Before any work: ``path`` can be written as a file (not a folder; its folder is created if missing
    and must take a file). Returns ``path``; None passes (the flag was not given).

    Example:
        >>> check_output_file(Path("results/r.json"), "--output-json")  # doctest: +SKIP
    """
    if path is None or str(path) == "-":
        return path
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{flag} {path}: is a folder; give the path of a file (in it, or elsewhere)")
    _check_writable_folder(path.parent, flag, path)
    if path.exists() and not os.access(path, os.W_OK):
        raise DataError(f"{flag} {path}: the file exists and is read-only")
    return path


def check_output_dir(path: Path, flag: str) -> Path:
    """Before any work: ``path`` is (or is created as) a folder that takes files. Returns ``path``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DataError(f"{flag} {path}: is a file; give a folder (it is created if missing)")
    _check_writable_folder(path, flag, path)
    return path


def check_cache_dir(path: Path, source: str = "--cache-dir", writable: bool = True) -> bool:
    """Before any work: the cache folder is usable. Returns whether it can be written.

    A missing folder is created, and said on stderr (the first time cgrs writes there). ``writable``:
    the command stores into it (``index``, ``caption``); otherwise a read-only cache is used as it is
    (a prebuilt cache searched read-only) and only a store that lacks something fails, naming it.

    Example:
        >>> check_cache_dir(Path("/data/cgrs-cache"), "--cache-dir", writable=False)  # doctest: +SKIP
        True
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise DataError(f"{source} {path}: is a file, not a folder; give a folder for the embedding and caption stores")
    if not path.exists():
        _check_writable_folder(path, source, path)
        console.print(f"cgrs: created the cache folder {path} (embeddings and captions; "
                      "--cache-dir or CGRS_CACHE_DIR puts it elsewhere)")
        return True
    try:
        _check_writable_folder(path, source, path)
        return True
    except DataError:
        if writable:
            raise
    if not os.access(path, os.R_OK | os.X_OK):
        raise DataError(f"{source} {path}: cannot read the folder; pick a readable cache")
    console.print(f"cgrs: the cache {path} is read-only: using what it holds, storing nothing")
    return False


# single flag types, for commands that list their flags one by one
DataOpt, SplitOpt, QueriesOpt, ImageRootOpt = (DATA_FLAGS[n] for n in ("data", "split", "queries", "image_root"))
EncoderOpt, CaptionerOpt, PromptOpt, TopKOpt = (PIPELINE_FLAGS[n] for n in ("encoder", "captioner", "prompt", "top_k"))
