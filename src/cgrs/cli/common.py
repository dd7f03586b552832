"""Options shared by the commands, config assembly, dataset opening and progress bars."""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from pathlib import Path
from typing import Annotated, Callable, Iterator, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..assets import DEMO_GALLERY
from ..data import Dataset, open_dataset
from ..errors import DataError
from ..executors import validate_executor
from ..factory import validate_config
from ..pipeline import PipelineConfig

console = Console(stderr=True)
out = Console()

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="TOML config file; flags override its values")]
DataOpt = Annotated[Optional[Path], typer.Option("--data", "-d", help="captions JSONL (file or folder), GeoText .json, or image folder; default: the demo gallery")]
SplitOpt = Annotated[Optional[str], typer.Option("--split", help="split of a captions JSONL (default: val for the demo gallery, all otherwise)")]
QueriesOpt = Annotated[Optional[Path], typer.Option("--queries", help="queries file (q_00001<TAB>text) for an image folder")]
ImageRootOpt = Annotated[Optional[Path], typer.Option("--image-root", help="image root of a GeoText json (default: its folder)")]
OffByOneOpt = Annotated[bool, typer.Option("--off-by-one", help="GeoText: the official code's building-id quirk (for leaderboard comparison)")]
EncoderOpt = Annotated[Optional[str], typer.Option("--encoder", "-e", help="stage-1 encoder: lite | hf:<model> | geotext:<checkpoint>")]
IndexOpt = Annotated[Optional[str], typer.Option("--index", help="exact | faiss-flat | faiss-hnsw | faiss-ivf")]
RescorerOpt = Annotated[Optional[str], typer.Option("--rescorer", help="optional rescoring stage, e.g. geotext-itm:<checkpoint>")]
KItmOpt = Annotated[Optional[int], typer.Option("--k-itm", help="candidates the rescorer rescores (default 256)")]
CaptionerOpt = Annotated[Optional[str], typer.Option("--captioner", help="retrieval | openai:<model> | transformers:<model>")]
PromptOpt = Annotated[Optional[str], typer.Option("--prompt", help="caption prompt text or @file (default: the paper's)")]
TextEncoderOpt = Annotated[Optional[str], typer.Option("--text-encoder", help="minilm | st:<model> | bert-mean:<model>")]
TopKOpt = Annotated[Optional[int], typer.Option("--top-k", help="candidates re-ranked with captions (default 20)")]
AlphaOpt = Annotated[Optional[float], typer.Option("--alpha", help="weight of the coarse score (default 0.3)")]
NormOpt = Annotated[Optional[str], typer.Option("--normalization", help="coarse-score normalisation: auto | none | minmax | zscore")]
PoolingOpt = Annotated[Optional[str], typer.Option("--caption-pooling", help="whole | max (best line of a multi-line caption)")]
CacheOpt = Annotated[Optional[Path], typer.Option("--cache-dir", help="where the embedding and caption stores live (default: CGRS_CACHE_DIR, else the user cache folder, e.g. ~/.cache/cgrs)")]
DeviceOpt = Annotated[Optional[str], typer.Option("--device", help="cpu | cuda | cuda:1 ... (default: cuda when available)")]
ExecutorOpt = Annotated[Optional[str], typer.Option("--executor", help="local | ray")]


def build_config(config: Optional[Path], cache: Optional[str] = None, **flags) -> PipelineConfig:
    """The config file's values, then the flags that are not None; with ``cache`` ("write": the command
    stores into the cache; "read": a read-only cache will do) the cache folder is checked (and created)
    before any work (``check_cache_dir``)."""
    cfg = PipelineConfig.load(config, **flags)
    validate_config(cfg)  # a bad backend or option fails before the cache folder is touched
    validate_executor(cfg)
    if cache is not None:
        check_cache_dir(cfg.cache_dir, cache_dir_source(flags.get("cache_dir"), config), writable=cache == "write")
    return cfg


def load_dataset(data: Optional[Path], split: Optional[str], queries: Optional[Path] = None,
                 image_root: Optional[Path] = None, off_by_one: bool = False) -> Dataset:
    if data is None:
        return open_dataset(DEMO_GALLERY, split or "val")
    return open_dataset(data, split, queries, image_root, off_by_one)


@contextlib.contextmanager
def progress_bars() -> Iterator[Callable[[str, int], Callable[[int], None]]]:
    """A factory of progress bars: ``factory(label, total)`` returns an ``advance(n)`` callback."""
    columns = (TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=False) as bars:
        def factory(label: str, total: int) -> Callable[[int], None]:
            if total <= 0:
                return lambda _n: None
            task = bars.add_task(label, total=total)
            return lambda n: bars.advance(task, n)

        yield factory


@contextlib.contextmanager
def stage_progress() -> Iterator[Callable[[str, int, int], None]]:
    """Progress bars driven by ``progress(stage, done, total)`` calls (one bar per stage)."""
    columns = (TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("eta"), TimeRemainingColumn())
    with Progress(*columns, console=console) as bars:
        tasks: dict[str, int] = {}

        def update(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bars.add_task(stage, total=total)
            bars.update(tasks[stage], completed=done, total=total)

        yield update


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
                table.add_row(protocol, "[dim]max. achievable[/dim]", *[f"[dim]{c.get(f'R@{k}', 0):.2f}[/dim]" for k in report.ks], "")
        out.print(table)


# -- checks run at the top of a command, before any model loads or any work starts -------------------
def check_range(value: float | None, flag: str, low: float | None = None, high: float | None = None) -> None:
    """Refuse a numeric flag outside [low, high] (None: unbounded; a None value is not checked).

    Example:
        >>> check_range(10, "--show", low=1)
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
    """Refuse an empty or blank query (the server answers 422 for it); returns the text unchanged."""
    if not text.strip():
        raise DataError(f"{what} {text!r} is empty: give the words to search for")
    return text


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


def cache_dir_source(flag_value: Path | None, config: Path | None) -> str:
    """Where the cache folder came from, for messages: the flag, the config file, CGRS_CACHE_DIR or the default."""
    from ..io import load_toml

    if flag_value is not None:
        return "--cache-dir"
    if config is not None and "cache_dir" in dict(load_toml(config).get("pipeline", load_toml(config))):
        return f"cache_dir of {config}"
    if os.environ.get("CGRS_CACHE_DIR", "").strip():
        return "CGRS_CACHE_DIR"
    return "the default cache folder"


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
                      "--cache-dir or CGRS_CACHE_DIR puts it elsewhere)", highlight=False, soft_wrap=True)
        return True
    try:
        _check_writable_folder(path, source, path)
        return True
    except DataError:
        if writable:
            raise
    if not os.access(path, os.R_OK | os.X_OK):
        raise DataError(f"{source} {path}: cannot read the folder; pick a readable cache")
    console.print(f"cgrs: the cache {path} is read-only: using what it holds, storing nothing", highlight=False, soft_wrap=True)
    return False
