"""Stage-1 indexes (registry ``INDEXES``), the embedding store, saved indexes and recall checks."""

from . import exact as _exact  # noqa: F401
from . import faiss_index as _faiss  # noqa: F401  (registers faiss-flat, faiss-hnsw, faiss-ivf)
from .base import INDEXES, VectorIndex
from .cache import build_cached
from .exact import ExactIndex, exact_search
from .recall import RecallReport, check_recall, recall_at_k
from .store import EmbeddingStore, gallery_fingerprint

__all__ = ["INDEXES", "VectorIndex", "ExactIndex", "exact_search", "EmbeddingStore", "gallery_fingerprint",
           "build_cached", "RecallReport", "check_recall", "recall_at_k"]
