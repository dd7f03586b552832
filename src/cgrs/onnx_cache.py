"""ONNX graphs of the packaged models, exported by cgrs itself and run by ONNX Runtime: the CPU inference
of the embedded default, with no torch at query time.

Made here, not shipped: a graph is exported from the installed weights at first use (``torch.onnx.export``,
TorchScript exporter, opset 17, dynamic batch) into ``<cache_dir>/models/``. Shipped graphs would add copies
of weights the installed packages already hold (about 140 MB for MiniLM, the image network and the heads) to
the repository and the wheel, and a retrained ``lite:<folder>`` would need its own export anyway; a graph
made here always matches the weights installed here.

Each graph has a sidecar JSON with its fingerprint (sha256 over the recipe, the exporter's version and the
source weights' sha256) and the graph's own sha256, both checked on load: a graph made from other weights or
by another recipe, or an interrupted or damaged file, is exported again. Files are written atomically (temp
file, fsync, rename). Where the cache cannot be written the graph is exported in memory (ONNX Runtime takes
the bytes), again in every process. One session per graph file per process (``session``): the consumers of
one model share it.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading
import warnings
from contextlib import suppress
from pathlib import Path
from typing import Any, Callable, Sequence

from .errors import DataError, ModelLoadError
from .io import atomic_write, default_cache_dir, file_sha256

OPSET = 17
_SESSIONS: dict[Path, Any] = {}
_LOCK = threading.Lock()


def cores() -> int:
    """CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def models_dir(cache_dir: str | Path | None = None) -> Path:
    """Where the graphs are kept: ``CGRS_MODELS_DIR`` when set (one folder for several caches), else
    ``<cache_dir>/models`` (``cache_dir`` None: ``default_cache_dir()``)."""
    shared = os.environ.get("CGRS_MODELS_DIR", "").strip()
    return Path(shared).expanduser().absolute() if shared else Path(cache_dir or default_cache_dir()).absolute() / "models"


def _sources(paths: Sequence[Path], known: Any) -> dict[str, list]:
    """{path: [size, mtime_ns, sha256]} of the source weights; the sidecar's sha is reused while size and
    mtime are unchanged (hashing MiniLM's 90 MB on every start would cost more than loading the graph)."""
    known = known if isinstance(known, dict) else {}
    out = {}
    for path in paths:
        stat = Path(path).stat()
        memo = known.get(str(path))
        fresh = isinstance(memo, list) and len(memo) == 3 and memo[:2] == [stat.st_size, stat.st_mtime_ns]
        out[str(path)] = memo if fresh else [stat.st_size, stat.st_mtime_ns, file_sha256(path)]
    return out


def graph_bytes(folder: Path, name: str, recipe: dict, sources: Sequence[Path], export: Callable[[], bytes]) -> bytes:
    """The graph ``folder/name.onnx`` if its sidecar matches ``recipe`` and ``sources``, else ``export()``ed
    again and written (kept in memory only where ``folder`` cannot be written)."""
    from importlib.metadata import version

    path, meta_path = folder / f"{name}.onnx", folder / f"{name}.json"
    meta: Any = {}
    with suppress(OSError, ValueError):
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    meta = meta if isinstance(meta, dict) else {}
    shas = _sources(sources, meta.get("sources"))
    key = {"recipe": recipe, "torch": version("torch"), "opset": OPSET, "weights": sorted(s[2] for s in shas.values())}
    fingerprint = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    if meta.get("fingerprint") == fingerprint:
        with suppress(OSError):
            data = path.read_bytes()
            if hashlib.sha256(data).hexdigest() == meta.get("graph_sha256"):
                return data
    try:
        data = export()
    except ImportError as exc:
        raise ModelLoadError(f"{path}: not made yet, and making it needs torch ({exc})") from exc
    with suppress(OSError, DataError):  # a read-only cache: the graph lives in memory only
        atomic_write(path, data)
        sidecar = {"fingerprint": fingerprint, "graph_sha256": hashlib.sha256(data).hexdigest(), "sources": shas, **key}
        atomic_write(meta_path, json.dumps(sidecar, indent=1))
    return data


def session(folder: Path, name: str, recipe: dict, sources: Sequence[Path], export: Callable[[], bytes],
            threads: int | None = None):
    """The process's ONNX Runtime session of the graph ``folder/name.onnx`` (see ``graph_bytes``), made once;
    ``threads`` per run (None: every core)."""
    key = folder / f"{name}.onnx"
    with _LOCK:
        if key not in _SESSIONS:
            import onnxruntime as ort

            opts = ort.SessionOptions()
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            opts.intra_op_num_threads = threads or cores()
            data = graph_bytes(folder, name, recipe, sources, export)
            try:
                _SESSIONS[key] = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
            except Exception as exc:  # onnxruntime raises its own exception types
                raise ModelLoadError(f"{key}: ONNX Runtime cannot load the graph ({exc})") from exc
        return _SESSIONS[key]


def export_graph(forward: Callable, args: tuple, inputs: list[str], outputs: list[str], modules: Sequence = (),
                 dynamic: dict | None = None) -> bytes:
    """``forward`` (torch tensors in and out, using ``modules``) traced on ``args`` into ONNX bytes; every input
    and output has a dynamic first axis (``dynamic``: other ``dynamic_axes``)."""
    import torch

    class Graph(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.parts = torch.nn.ModuleList(modules)   # registered: their weights become the graph's initializers

        def forward(self, *tensors):
            return forward(*tensors)

    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")   # tracer and exporter notes about constants, nothing actionable
        torch.onnx.export(Graph().eval(), args, buffer, dynamo=False, opset_version=OPSET, input_names=inputs,
                          output_names=outputs, dynamic_axes=dynamic or {name: {0: "n"} for name in inputs + outputs})
    return buffer.getvalue()
