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

import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from ..data.dataset import Dataset, GalleryImage
from ..data.filters import Where
from ..data.images import path_text
from ..errors import DataError
from ..fusion import Ranked
from ..io import check_text
from ..registry import validate_options
from .config import PipelineConfig
from .core import GalleryIndex, Pipeline, SearchResult


class Retriever:
    """Index a gallery once, then search it with text.

    Args:
        config: a ``PipelineConfig`` (default: the embedded default, ``lite`` + caption transfer).
        **overrides: fields of ``PipelineConfig`` over ``config`` (``Retriever(captioner="openai:gpt-4o",
            top_k=20)``), validated like the config itself.

    Example:
        >>> retriever = Retriever(cache_dir="/tmp/cgrs")                 # doctest: +SKIP
        >>> retriever.index("path/to/captions.jsonl")                    # doctest: +SKIP
        >>> [h.image_id for h in retriever.search("two tennis courts", k=3)]  # doctest: +SKIP
    """

    def __init__(self, config: PipelineConfig | None = None, **overrides: Any) -> None:
        if overrides or config is None:
            config = PipelineConfig.load(None, base=config, source="Retriever arguments", **overrides)
        self.pipeline = Pipeline(config)
        self.gallery: GalleryIndex | None = None
        self.dataset: Dataset | None = None
        self.closed = False

    @property
    def config(self) -> PipelineConfig:
        return self.pipeline.config

    def index(self, data: str | Path | Dataset | Sequence[str | Path], split: str | None = None,
              progress: bool | Callable[[int], None] | None = None) -> Retriever:
        """Embed (what the store lacks) and index a gallery.

        Args:
            data: an image folder, a captions JSONL (file or folder), a GeoText json, a ``Dataset``, or a
                list of image paths.
            split: the split of a captions JSONL (default: all).
            progress: a callable advanced by the number of images embedded, True / False for a progress bar
                on stderr or none; None (default): a bar when stderr is a terminal.

        Returns:
            self, so ``Retriever().index(folder).search(text)`` chains.
        """
        self._open()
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
            dataset = Dataset("images", [GalleryImage(path_text(p), p) for p in paths], [])
        if not dataset.images:
            raise DataError(f"{data}: no images to index")
        self.dataset = dataset
        if callable(progress) or progress is False:
            self.gallery = self.pipeline.build_index(dataset.images, progress or None, dataset.root)
            return self
        from ..progress import progress_bars

        if progress is None and not sys.stderr.isatty():
            self.gallery = self.pipeline.build_index(dataset.images, root=dataset.root)
            return self
        with progress_bars() as bars:
            self.gallery = self.pipeline.build_index(dataset.images, bars("embed gallery", self.pipeline.pending_embeddings(
                dataset.images)), dataset.root)
        return self

    def _open(self) -> None:
        if self.closed:
            raise DataError("this Retriever is closed: make a new one")

    def _gallery(self) -> GalleryIndex:
        self._open()
        if self.gallery is None:
            raise DataError("no gallery indexed: call Retriever.index(...) first")
        return self.gallery

    @staticmethod
    def _texts(query: str | Sequence[str]) -> list[str]:
        if not isinstance(query, (str, list, tuple)):
            raise DataError(f"query {query!r}: a query must be a string or a list of strings")
        texts = [query] if isinstance(query, str) else list(query)
        if not texts:
            raise DataError("no query given")
        for text in texts:
            if not isinstance(text, str) or not text.strip():
                raise DataError(f"query {text!r}: a query must be a non-empty string")
            check_text(text, "query")
        return texts

    def _k(self, k: int | None) -> int | None:
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise DataError(f"k must be a positive integer, got {k!r}")
        return k

    def rank(self, queries: str | Sequence[str], k: int | None = None, alpha: float | None = None) -> Ranked:
        """The ranking core's arrays for each query (rows, every score, ranks); see ``Ranked``."""
        return self.pipeline.rank(self._gallery(), self._texts(queries), self._k(k), alpha)

    def search(self, query: str | Sequence[str] | None = None, k: int | None = None, alpha: float | None = None, *,
               where: Where | dict | None = None, image: str | Path | None = None,
               dedupe: float | None = None) -> SearchResult | list[SearchResult]:
        """Search the indexed gallery.

        Args:
            query: one text (returns its hits) or a list of texts (returns one list of hits per text); None
                with ``image``.
            k: hits per query (default ``top_k``); the first ``top_k`` are re-ranked with captions, the rest
                follow in coarse order.
            alpha: weight of the coarse score (default: the calibrated or configured one).
            where: filters applied before the top-k: a ``cgrs.data.filters.Where`` or its fields as a dict
                (``{"near": (48.1, 11.5), "within_km": 2, "after": "2024-05-01", "folder": "site-a"}``).
            image: an example image (a file or a gallery image id): see ``Pipeline.search``.
            dedupe: hide near-duplicates at this stage-1 cosine (``result.hidden`` counts them).

        Returns:
            a ``SearchResult``: ``Hit`` objects best first (image id, file path, coarse/caption/final scores,
            ranks, caption, metadata), with ``.fusion`` saying the alpha used and where it came from.

        Example:
            >>> hits = retriever.search("a river with a bridge", k=5)  # doctest: +SKIP
            >>> hits[0].path, hits.fusion.describe()  # doctest: +SKIP
        """
        gallery = self._gallery()
        texts = [] if query is None and image is not None else self._texts(query)
        if isinstance(where, dict):
            where = validate_options(Where, where, "where")
        results = self.pipeline.search(gallery, texts, self._k(k), alpha, where=where, image=image, dedupe=dedupe)
        return results[0] if isinstance(query, str) or query is None else results

    def close(self) -> None:
        """Close the stores and the captioner's clients; the Retriever cannot be used afterwards."""
        if not self.closed:
            self.pipeline.close()
        self.closed = True

    def __enter__(self) -> Retriever:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
