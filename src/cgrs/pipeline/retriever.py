"""``Retriever``: the Python API in one object, index a gallery and search it.

A thin layer over ``Pipeline`` (models and stores) and its ranking core: what it returns are the
same ``Hit`` objects the CLI prints and the HTTP API serves.

Example:
    >>> from cgrs import Retriever
    >>> with Retriever() as retriever:                                   # doctest: +SKIP
    ...     retriever.index("my_images/")
    ...     hits = retriever.search("a river with a bridge", k=5)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

from ..data.dataset import Dataset, GalleryImage
from ..errors import DataError
from .config import PipelineConfig
from .core import GalleryIndex, Pipeline, Progress
from .ranking import Hit, Ranked


class Retriever:
    """Index a gallery once, then search it with text.

    Args:
        config: a ``PipelineConfig`` (default: the embedded default, ``lite`` + caption transfer), or
            keyword overrides of its fields (``Retriever(captioner="openai:gpt-4o", top_k=20)``).

    Example:
        >>> retriever = Retriever(cache_dir="/tmp/cgrs")                 # doctest: +SKIP
        >>> retriever.index("path/to/captions.jsonl")                    # doctest: +SKIP
        >>> [h.image_id for h in retriever.search("two tennis courts", k=3)]  # doctest: +SKIP
    """

    def __init__(self, config: PipelineConfig | None = None, **overrides: Any) -> None:
        if config is not None and overrides:
            config = config.model_copy(update=overrides)
        elif config is None:
            config = PipelineConfig.load(None, **overrides)
        self.pipeline = Pipeline(config)
        self.gallery: GalleryIndex | None = None
        self.dataset: Dataset | None = None

    @property
    def config(self) -> PipelineConfig:
        return self.pipeline.config

    def index(self, data: str | Path | Dataset | Sequence[str | Path], split: str | None = None,
              progress: Progress | None = None) -> Retriever:
        """Embed (what the store lacks) and index a gallery.

        Args:
            data: an image folder, a captions JSONL (file or folder), a GeoText json, a ``Dataset``, or a
                list of image paths.
            split: the split of a captions JSONL (default: all).
            progress: advanced by the number of images embedded.

        Returns:
            self, so ``Retriever().index(folder).search(text)`` chains.
        """
        if isinstance(data, Dataset):
            dataset = data
        elif isinstance(data, (str, Path)):
            from ..data import open_dataset

            dataset = open_dataset(data, split)
        else:
            paths = [Path(p) for p in data]
            missing = [str(p) for p in paths if not p.is_file()]
            if missing:
                raise DataError(f"image {missing[0]}: no such file")
            dataset = Dataset("images", [GalleryImage(str(p), p) for p in paths], [])
        if not dataset.images:
            raise DataError(f"{data}: no images to index")
        self.dataset = dataset
        self.gallery = self.pipeline.build_index(dataset.images, progress)
        return self

    def _gallery(self) -> GalleryIndex:
        if self.gallery is None:
            raise DataError("no gallery indexed: call Retriever.index(...) first")
        return self.gallery

    @staticmethod
    def _texts(query: str | Sequence[str]) -> list[str]:
        texts = [query] if isinstance(query, str) else list(query)
        if not texts:
            raise DataError("no query given")
        for text in texts:
            if not isinstance(text, str) or not text.strip():
                raise DataError(f"query {text!r}: a query must be a non-empty text")
        return texts

    def _k(self, k: int | None) -> int | None:
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise DataError(f"k must be a positive integer, got {k!r}")
        return k

    def rank(self, queries: str | Sequence[str], k: int | None = None, alpha: float | None = None) -> Ranked:
        """The ranking core's arrays for each query (rows, every score, ranks); see ``Ranked``."""
        return self.pipeline.rank(self._gallery(), self._texts(queries), self._k(k), alpha)

    def search(self, query: str | Sequence[str], k: int | None = None,
               alpha: float | None = None) -> list[Hit] | list[list[Hit]]:
        """Search the indexed gallery.

        Args:
            query: one text (returns its hits) or a list of texts (returns one list of hits per text).
            k: hits per query (default ``top_k``, the candidates re-ranked with captions).
            alpha: weight of the coarse score (default: the calibrated or configured one).

        Returns:
            ``Hit`` objects best first (image id, coarse/caption/final scores, ranks, caption).
        """
        gallery = self._gallery()
        texts = self._texts(query)
        results = self.pipeline.results(gallery, self.pipeline.rank(gallery, texts, self._k(k), alpha), texts)
        hits = [result.hits for result in results]
        return hits[0] if isinstance(query, str) else hits

    def close(self) -> None:
        """Close the stores and the captioner's clients."""
        self.pipeline.close()

    def __enter__(self) -> Retriever:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
