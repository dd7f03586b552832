"""Stage 1: the dual-encoder interface every coarse backend implements."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Sequence

import numpy as np
from PIL import Image

from ..registry import Registry


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit-length rows (float32); zero rows stay zero instead of becoming NaN."""
    x = np.asarray(x, dtype=np.float32)
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(norm, 1e-12)


class DualEncoder(ABC):
    """Embeds images and texts into one space; outputs are L2-normalised float32 rows.

    ``id`` names the model and its weights: it keys the embedding store, so two encoders with the
    same id must give the same vectors. ``model_id`` names the weights alone, what a calibration is
    keyed by (None: the id; set where the id names more, such as a compute precision).
    """

    id: str
    model_id: str | None = None
    dim: int
    image_batch_size: int = 32
    text_batch_size: int = 128

    @abstractmethod
    def encode_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        """(n, dim) normalised image embeddings."""

    @abstractmethod
    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        """(n, dim) normalised text embeddings."""


class Rescorer(ABC):
    """An optional stage between stage-1 search and captions (e.g. GeoText's ITM head).

    Its scores need not be cosines: fusion normalises them (see ``cgrs.fusion``).
    """

    id: str

    @abstractmethod
    def rescore(self, query: str, images: Sequence[Image.Image]) -> np.ndarray:
        """One score per candidate image for this query."""


ENCODERS: Registry[DualEncoder] = Registry("encoder")
RESCORERS: Registry[Rescorer] = Registry("rescorer")
