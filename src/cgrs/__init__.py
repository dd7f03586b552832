"""cgrs: caption-guided text-to-image retrieval (coarse dual-encoder search, caption reranking).

The Python API, imported on first use so that ``import cgrs`` stays cheap:

    >>> from cgrs import Retriever                        # doctest: +SKIP
    >>> hits = Retriever().index("my_images/").search("a river with a bridge", k=5)  # doctest: +SKIP

``Retriever`` (index + search), ``PipelineConfig`` (every backend and knob), ``open_dataset`` (any
supported gallery format), ``Hit`` and ``Ranked`` (the ranking core's results), ``Pipeline`` (models
and stores, for finer control).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

__version__ = "0.2.0"

_EXPORTS = {
    "Retriever": "cgrs.pipeline.retriever",
    "Pipeline": "cgrs.pipeline.core",
    "PipelineConfig": "cgrs.pipeline.config",
    "Hit": "cgrs.fusion",
    "Ranked": "cgrs.fusion",
    "Candidates": "cgrs.fusion",
    "open_dataset": "cgrs.data.readers",
    "Dataset": "cgrs.data.dataset",
    "CgrsError": "cgrs.errors",
    "DataError": "cgrs.errors",
}

__all__ = ["Candidates", "CgrsError", "DataError", "Dataset", "Hit", "Pipeline", "PipelineConfig", "Ranked",
           "Retriever", "__version__", "open_dataset"]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time these load lazily
    from .data.dataset import Dataset
    from .data.readers import open_dataset
    from .errors import CgrsError, DataError
    from .fusion import Candidates, Hit, Ranked
    from .pipeline.config import PipelineConfig
    from .pipeline.core import Pipeline
    from .pipeline.retriever import Retriever


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cgrs' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
