"""The two-stage pipeline: stage-1 dual-encoder search, optional rescoring, caption reranking.

Models load lazily (``cgrs index`` never loads a captioner); gallery embeddings and captions go
through their stores, so each image is embedded once per encoder and captioned once per
(captioner, prompt), whatever the number of queries.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..captioners import CAPTIONERS, Captioner, CaptionRunReport, CaptionStore, resolve_prompt
from ..data.dataset import GalleryImage
from ..data.images import load_image
from ..encoders import ENCODERS, RESCORERS, DualEncoder, Rescorer
from ..fusion import fuse
from ..index import INDEXES, EmbeddingStore, VectorIndex
from ..index.store import encoder_slug
from ..text import TEXT_ENCODERS, SentenceEncoder
from .config import PipelineConfig

Progress = Callable[[int], None]


@dataclass
class Hit:
    """One ranked gallery image with every score that placed it."""

    image_id: str
    coarse_score: float
    caption_score: float | None
    final_score: float
    coarse_rank: int
    final_rank: int
    caption: str | None = None
    rescore: float | None = None

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class SearchResult:
    query: str
    hits: list[Hit]
    timings_ms: dict[str, float] = field(default_factory=dict)


@dataclass
class Candidates:
    """Stage-1 output for a batch of queries: gallery rows and scores, best first."""

    rows: np.ndarray            # (q, K) gallery row numbers in coarse order
    coarse: np.ndarray          # (q, K) the score fusion uses as coarse (ITC cosine, or rescorer score)
    itc: np.ndarray             # (q, K) ITC cosine of the same rows
    rescored: bool = False


class GalleryIndex:
    """A gallery's embeddings behind a VectorIndex; row i is ``images[i]``."""

    def __init__(self, images: list[GalleryImage], vectors: np.ndarray, index: VectorIndex) -> None:
        self.images = images
        self.vectors = vectors
        self.index = index
        self.ids = [image.image_id for image in images]
        self.row_of = {image_id: i for i, image_id in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.images)


def load_images(images: Sequence[GalleryImage], workers: int = 2):
    """Decode images in order, a thread pool overlapping file I/O and JPEG decoding."""
    if workers <= 1:
        return [load_image(image.path) for image in images]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda image: load_image(image.path), images))


class Pipeline:
    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()
        self._caption_vectors: dict[str, np.ndarray] = {}
        self._other_stores: dict[str, EmbeddingStore] = {}

    # -- models, loaded on first use ------------------------------------------------------------
    @cached_property
    def encoder(self) -> DualEncoder:
        options = dict(self.config.encoder_options)
        if self.config.device:
            options.setdefault("device", self.config.device)
        return ENCODERS.create(self.config.encoder, **options)

    @cached_property
    def rescorer(self) -> Rescorer | None:
        if not self.config.rescorer:
            return None
        options = dict(self.config.rescorer_options)
        if self.config.device:
            options.setdefault("device", self.config.device)
        return RESCORERS.create(self.config.rescorer, **options)

    @cached_property
    def text_encoder(self) -> SentenceEncoder:
        options = dict(self.config.text_encoder_options)
        if self.config.device:
            options.setdefault("device", self.config.device)
        return TEXT_ENCODERS.create(self.config.text_encoder, **options)

    @cached_property
    def captioner(self) -> Captioner:
        options = dict(self.config.captioner_options)
        if self.config.prompt is not None:
            options.setdefault("prompt", resolve_prompt(self.config.prompt))
        captioner = CAPTIONERS.create(self.config.captioner, **options)
        captioner.use_embedding_lookup(self.stored_embeddings)
        return captioner

    def stored_embeddings(self, encoder_id: str, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """The embeddings by ``encoder_id`` already in this pipeline's store, by content hash (none when
        that encoder never embedded here): what a captioner working from embeddings may reuse."""
        if not (Path(self.config.embedding_dir) / encoder_slug(encoder_id)).is_dir():
            return {}
        if encoder_id == self._encoder_id():
            store = self.embedding_store
        else:
            if encoder_id not in self._other_stores:
                self._other_stores[encoder_id] = EmbeddingStore(self.config.embedding_dir, encoder_id)
            store = self._other_stores[encoder_id]
        found = [key for key in dict.fromkeys(keys) if key in store]
        return dict(zip(found, store.get(found))) if found else {}

    def _encoder_id(self) -> str | None:
        """The stage-1 encoder's id if it is loaded (never loads it)."""
        return self.__dict__["encoder"].id if "encoder" in self.__dict__ else None

    @cached_property
    def caption_store(self) -> CaptionStore:
        return CaptionStore(self.config.caption_db)

    @cached_property
    def embedding_store(self) -> EmbeddingStore:
        return EmbeddingStore(self.config.embedding_dir, self.encoder.id)

    # -- stage 1 ----------------------------------------------------------------------------------
    def embed_gallery(self, images: Sequence[GalleryImage], progress: Progress | None = None) -> np.ndarray:
        """Embeddings of ``images`` in order; only images the store lacks are decoded and encoded, by the
        configured executor (``local`` or ``ray``). A large gallery comes back memory-mapped
        (``EmbeddingStore.matrix``), never gathered into RAM."""
        from ..executors import executor_for

        executor_for(self).embed(self, images, progress)
        return self.embedding_store.matrix([image.key for image in images])

    def pending_embeddings(self, images: Sequence[GalleryImage]) -> int:
        return len(self.embedding_store.missing(image.key for image in images))

    def build_index(self, images: Sequence[GalleryImage], progress: Progress | None = None) -> GalleryIndex:
        """Embed (through the executor) and index the gallery; an approximate index over a large gallery
        is saved beside the embeddings and reused by later runs."""
        from ..index import build_cached, gallery_fingerprint

        vectors = self.embed_gallery(images, progress)
        index = INDEXES.create(self.config.index, **self.config.index_options)
        store = self.embedding_store
        build_cached(index, vectors, store.dir / "indexes", gallery_fingerprint([image.key for image in images]),
                     self.config.index, self.config.index_options)
        return GalleryIndex(list(images), vectors, index)

    def encode_queries(self, texts: Sequence[str]) -> np.ndarray:
        return self.encoder.encode_texts(list(texts))

    def coarse(self, gallery: GalleryIndex, query_vectors: np.ndarray, texts: Sequence[str], k: int | None = None,
               use_rescorer: bool = True) -> Candidates:
        """Top-K by cosine; with a rescorer, top ``k_itm`` by cosine re-sorted by the rescorer, then top-K."""
        k = min(k or self.config.top_k, len(gallery))
        rescorer = self.rescorer if use_rescorer else None
        depth = max(k, self.config.k_itm) if rescorer else k
        itc, rows = gallery.index.search(query_vectors, min(depth, len(gallery)))
        if rescorer is None:
            return Candidates(rows[:, :k], itc[:, :k], itc[:, :k])
        out_rows, out_scores, out_itc = [], [], []
        for q, text in enumerate(texts):
            images = load_images([gallery.images[r] for r in rows[q]], self.config.workers)
            scores = np.asarray(rescorer.rescore(text, images), dtype=np.float32)
            order = np.argsort(-scores, kind="stable")[:k]
            out_rows.append(rows[q][order])
            out_scores.append(scores[order])
            out_itc.append(itc[q][order])
        return Candidates(np.stack(out_rows), np.stack(out_scores), np.stack(out_itc), rescored=True)

    # -- stage 2 ----------------------------------------------------------------------------------
    def caption(self, images: Sequence[GalleryImage], progress: Progress | None = None) -> CaptionRunReport:
        """Caption the images the store lacks (each distinct image once), with the configured executor."""
        from ..executors import executor_for

        return executor_for(self).caption(self, images, progress)

    def captions_for(self, images: Sequence[GalleryImage]) -> list[str | None]:
        captioner = self.captioner
        found = self.caption_store.get_many([image.key for image in images], captioner.id, captioner.prompt_hash)
        return [found.get(image.key) for image in images]

    def caption_vectors(self, images: Sequence[GalleryImage]) -> list[np.ndarray | None]:
        """Sentence embeddings of the images' captions (``caption_pooling`` decides whole text or lines);
        computed once per image and kept in memory."""
        keys = [image.key for image in images]
        todo = [i for i, key in enumerate(keys) if key not in self._caption_vectors]
        if todo:
            captions = self.captions_for([images[i] for i in todo])
            texts, owners = [], []
            for i, caption in zip(todo, captions):
                if caption is None:
                    continue
                parts = [line.strip() for line in caption.split("\n") if line.strip()] if self.config.caption_pooling == "max" else [caption]
                texts.extend(parts or [caption])
                owners.extend([i] * len(parts or [caption]))
            vectors = self.text_encoder.encode(texts) if texts else np.zeros((0, 1), np.float32)
            grouped: dict[int, list[np.ndarray]] = {}
            for owner, vector in zip(owners, vectors):
                grouped.setdefault(owner, []).append(vector)
            for i, parts in grouped.items():
                self._caption_vectors[keys[i]] = np.stack(parts)
        return [self._caption_vectors.get(key) for key in keys]

    def semantic_scores(self, query_vectors: np.ndarray, gallery: GalleryIndex, rows: np.ndarray) -> np.ndarray:
        """cos(query, caption) for each candidate (max over lines with ``caption_pooling = max``);
        a candidate with no caption scores -1, the lowest a cosine can be."""
        unique = np.unique(rows)
        vectors = dict(zip(unique.tolist(), self.caption_vectors([gallery.images[r] for r in unique])))
        out = np.full(rows.shape, -1.0, dtype=np.float32)
        for q in range(rows.shape[0]):
            for j, row in enumerate(rows[q]):
                vec = vectors[int(row)]
                if vec is not None:
                    out[q, j] = float(np.max(vec @ query_vectors[q]))
        return out

    def rerank(self, query_vectors: np.ndarray, gallery: GalleryIndex, candidates: Candidates,
               alpha: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(reordered rows, fused scores, caption scores in the new order) for each query."""
        alpha = self.config.alpha if alpha is None else alpha
        sem = self.semantic_scores(query_vectors, gallery, candidates.rows)
        final = fuse(candidates.coarse, sem, alpha, self.config.resolved_normalization())
        order = np.argsort(-final, axis=1, kind="stable")
        take = lambda a: np.take_along_axis(a, order, axis=1)  # noqa: E731
        return take(candidates.rows), take(final), take(sem)

    # -- one-call search ----------------------------------------------------------------------------
    def search(self, gallery: GalleryIndex, texts: Sequence[str], k: int | None = None,
               alpha: float | None = None) -> list[SearchResult]:
        """Both stages for each query text; captions missing from the store are made first."""
        t0 = time.perf_counter()
        query_vectors = self.encode_queries(texts)
        t1 = time.perf_counter()
        candidates = self.coarse(gallery, query_vectors, texts, k)
        t2 = time.perf_counter()
        needed = [gallery.images[r] for r in np.unique(candidates.rows)]
        self.caption(needed)
        self.caption_vectors(needed)  # embedded once per image; kept out of the rerank timing
        qv_sem = self.text_encoder.encode(list(texts))
        t3 = time.perf_counter()
        rows, final, sem = self.rerank(qv_sem, gallery, candidates, alpha)
        t4 = time.perf_counter()
        results = []
        for q, text in enumerate(texts):
            coarse_rank = {int(r): i for i, r in enumerate(candidates.rows[q])}
            coarse_score = dict(zip(candidates.rows[q].tolist(), candidates.itc[q].tolist()))
            rescore = dict(zip(candidates.rows[q].tolist(), candidates.coarse[q].tolist())) if candidates.rescored else {}
            captions = self.captions_for([gallery.images[r] for r in rows[q]])
            hits = [Hit(gallery.ids[r], coarse_score[r], float(sem[q, i]) if sem[q, i] > -1 else None,
                        float(final[q, i]), coarse_rank[r] + 1, i + 1, captions[i], rescore.get(r))
                    for i, r in enumerate(rows[q].tolist())]
            results.append(SearchResult(text, hits, {"encode_query": (t1 - t0) * 1e3 / len(texts),
                                                     "stage1": (t2 - t1) * 1e3 / len(texts),
                                                     "captions": (t3 - t2) * 1e3 / len(texts),
                                                     "rerank": (t4 - t3) * 1e3 / len(texts)}))
        return results

    def close(self) -> None:
        if "caption_store" in self.__dict__:
            self.caption_store.close()
        if "captioner" in self.__dict__:
            self.captioner.close()
