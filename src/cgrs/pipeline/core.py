"""The two-stage pipeline: stage-1 dual-encoder search, optional rescoring, caption reranking.

Models load lazily (``cgrs index`` never loads a captioner); gallery embeddings and captions go
through their stores, so each image is embedded once per encoder and captioned once per
(captioner, prompt), whatever the number of queries.
"""

from __future__ import annotations

import time
from dataclasses import replace
from functools import cached_property
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..captioners import Captioner, CaptionRunReport, CaptionStore
from ..data.dataset import GalleryImage
from ..data.filters import Where
from ..data.images import content_hash
from ..data.loader import load_images
from ..data.metadata import METADATA_FILE, GalleryMeta, ImageMeta, MetadataStore
from ..encoders import DualEncoder, Rescorer
from ..errors import DataError
from ..executors import validate_executor
from ..factory import (
    build_captioner,
    build_encoder,
    build_index,
    build_rescorer,
    build_text_encoder,
    open_caption_store,
    open_embedding_store,
    validate_config,
)
from ..fusion import MISSING_CAPTION_SCORE, Candidates, FusionSettings, Hit, Ranked, rank_candidates
from ..fusion.calibration import resolve_fusion
from ..index import EmbeddingStore, VectorIndex
from ..index.store import encoder_slug
from ..text import SentenceEncoder
from .config import PipelineConfig

Progress = Callable[[int], None]


class SearchResult(list):
    """One query's hits in final order (a list of ``Hit``), with the fusion that ranked them (``fusion``:
    alpha, normalisation and where the alpha came from), the per-query time of each step, how many
    near-duplicates were hidden and how many gallery images lacked the metadata a filter asked for."""

    def __init__(self, query: str, hits: Sequence[Hit], fusion: FusionSettings | None = None,
                 timings_ms: dict[str, float] | None = None) -> None:
        super().__init__(hits)
        self.query, self.fusion, self.timings_ms = query, fusion, dict(timings_ms or {})
        self.hidden = self.without_meta = 0

    @property
    def hits(self) -> list[Hit]:
        return list(self)

    def as_dict(self, limit: int | None = None) -> dict:
        fusion = self.fusion
        return {"query": self.query, "alpha": fusion.alpha if fusion else None,
                "alpha_source": fusion.source if fusion else None,
                "normalization": fusion.normalization if fusion else None,
                "hidden_duplicates": self.hidden, "without_metadata": self.without_meta,
                "hits": [hit.as_dict() for hit in self[:limit]], "timings_ms": self.timings_ms}


class GalleryIndex:
    """A gallery's embeddings behind a VectorIndex; row i is ``images[i]``; ``metas`` its stored metadata
    by content hash, ``root`` the folder the dataset was read from (for folder filters)."""

    def __init__(self, images: list[GalleryImage], vectors: np.ndarray, index: VectorIndex,
                 metas: dict[str, ImageMeta] | None = None, root: Path | None = None) -> None:
        self.images = images
        self.vectors = vectors
        self.index = index
        self.metas = metas or {}
        self.root = root
        self.ids = [image.image_id for image in images]
        self.row_of = {image_id: i for i, image_id in enumerate(self.ids)}

    def __len__(self) -> int:
        return len(self.images)

    @cached_property
    def meta(self) -> GalleryMeta:
        """The metadata as arrays, one row per image (what a ``Where`` masks)."""
        return GalleryMeta.build(self.images, self.metas, self.root)


class Pipeline:
    """The models and stores of one configuration, and the ranking core over them.

    Models load on first use (``cgrs index`` never loads a captioner). ``candidates`` runs stage 1
    and scores captions, ``rank`` fuses and re-sorts (``cgrs.fusion``), ``search`` returns
    the hits; ``Retriever`` wraps all of it for everyday use.

    Args:
        config: the pipeline's configuration (default: the embedded default); validated here, so a
            misspelt backend or option fails before any model loads or image is read.

    Example:
        >>> pipe = Pipeline(PipelineConfig(cache_dir="/tmp/cgrs"))                # doctest: +SKIP
        >>> gallery = pipe.build_index(open_dataset("my_images/").images)          # doctest: +SKIP
        >>> pipe.search(gallery, "a river with a bridge", k=5)[0].hits[0].image_id  # doctest: +SKIP
    """

    def __init__(self, config: PipelineConfig | None = None, share: Pipeline | None = None) -> None:
        self.config = config or PipelineConfig()
        validate_config(self.config)  # every backend and option checked before any model loads or image is read
        validate_executor(self.config)
        self._caption_vectors: dict[str, np.ndarray] = {}
        if share is not None:  # a variant of ``share`` (another captioner setting): its models and stores
            for name in ("encoder", "rescorer", "text_encoder", "caption_store", "embedding_store", "metadata_store"):
                self.__dict__[name] = getattr(share, name)

    # -- models, loaded on first use ------------------------------------------------------------
    @cached_property
    def encoder(self) -> DualEncoder:
        return build_encoder(self.config)

    @cached_property
    def rescorer(self) -> Rescorer | None:
        return build_rescorer(self.config)

    @cached_property
    def text_encoder(self) -> SentenceEncoder:
        return build_text_encoder(self.config)

    @cached_property
    def captioner(self) -> Captioner:
        # a captioner that embeds images (``retrieval`` over ``lite``) runs this pipeline's encoder (no second
        # model load) and reads the embeddings this cache stored for it instead of encoding the images again
        captioner = build_captioner(self.config, stage1_encoder=lambda: self.encoder)
        encoder_id = getattr(getattr(captioner, "encoder", None), "id", None)
        if encoder_id is not None and (self.config.embedding_dir / encoder_slug(encoder_id)).is_dir():
            stage1 = "encoder" in self.__dict__ and self.encoder.id == encoder_id
            captioner.embeddings = self.embedding_store if stage1 else EmbeddingStore(self.config.embedding_dir, encoder_id)
        return captioner

    @cached_property
    def caption_store(self) -> CaptionStore:
        return open_caption_store(self.config)

    @cached_property
    def embedding_store(self) -> EmbeddingStore:
        return open_embedding_store(self.config, self.encoder.id)

    # -- stage 1 ----------------------------------------------------------------------------------
    def embed_gallery(self, images: Sequence[GalleryImage], progress: Progress | None = None) -> np.ndarray:
        """Embeddings of ``images`` in order; only images the store lacks are decoded and encoded, by the
        configured executor (``local`` or ``ray``). A large gallery comes back memory-mapped
        (``EmbeddingStore.matrix``), never gathered into RAM."""
        from ..executors import build_executor

        build_executor(self.config).embed(self.config, lambda: self.encoder, self.embedding_store, images, progress)
        return self.embedding_store.matrix([image.key for image in images])

    def pending_embeddings(self, images: Sequence[GalleryImage]) -> int:
        return len(self.embedding_store.missing(image.key for image in images))

    @cached_property
    def metadata_store(self) -> MetadataStore:
        return MetadataStore(self.config.cache_dir / METADATA_FILE)

    def build_index(self, images: Sequence[GalleryImage], progress: Progress | None = None,
                    root: Path | None = None) -> GalleryIndex:
        """Embed (through the executor) and index the gallery, and read each image's metadata once (place,
        time: ``cgrs.data.metadata``); an approximate index over a large gallery is saved beside the
        embeddings and reused by later runs. ``root``: the dataset's folder (folder filters)."""
        from ..index import build_cached, gallery_fingerprint

        vectors = self.embed_gallery(images, progress)
        index = build_index(self.config)
        keys = [image.key for image in images]
        build_cached(index, vectors, self.embedding_store.dir / "indexes", gallery_fingerprint(keys),
                     self.config.index, self.config.index_options)
        self.metadata_store.fill(images)
        return GalleryIndex(list(images), vectors, index, self.metadata_store.get_many(keys), root)

    def example_vector(self, gallery: GalleryIndex, image: str | Path) -> np.ndarray:
        """The stage-1 embedding of an example image: a gallery image id, or an image file (stored or
        embedded now)."""
        if isinstance(image, str) and image in gallery.row_of:
            return np.asarray(gallery.vectors[gallery.row_of[image]], np.float32)
        path = Path(image)
        if not path.is_file():
            raise DataError(f"example image {image}: neither a gallery image id nor a file")
        key = content_hash(path)
        row = next((i for i, im in enumerate(gallery.images) if im.key == key), None)
        if row is not None:
            return np.asarray(gallery.vectors[row], np.float32)
        return self.encoder.encode_images(load_images([GalleryImage(path.name, path)], self.config.workers))[0]

    def encode_queries(self, texts: Sequence[str]) -> np.ndarray:
        return self.encoder.encode_texts(list(texts))

    def coarse(self, gallery: GalleryIndex, query_vectors: np.ndarray, texts: Sequence[str], k: int | None = None,
               use_rescorer: bool = True, mask: np.ndarray | None = None) -> Candidates:
        """Top-K by cosine among the rows ``mask`` allows (all by default); with a rescorer, the top
        ``k_itm`` by cosine re-sorted by the rescorer, then the top-K."""
        k = min(k or self.config.top_k, len(gallery) if mask is None else int(np.count_nonzero(mask)))
        rescorer = self.rescorer if use_rescorer else None
        depth = max(k, self.config.k_itm) if rescorer else k
        itc, rows = gallery.index.search(query_vectors, depth, mask=mask) if mask is not None else \
            gallery.index.search(query_vectors, min(depth, len(gallery)))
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
        from ..executors import build_executor

        return build_executor(self.config).caption(self.config, self.captioner, self.caption_store, images, progress)

    def missing_captions(self, images: Sequence[GalleryImage]) -> int:
        """How many distinct images the caption store lacks a caption of (by this captioner and prompt)."""
        captioner = self.captioner
        return len(self.caption_store.missing([image.key for image in images], captioner.id, captioner.prompt_hash))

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
        out = np.full(rows.shape, MISSING_CAPTION_SCORE, dtype=np.float32)
        for q in range(rows.shape[0]):
            for j, row in enumerate(rows[q]):
                vec = vectors[int(row)]
                if vec is not None:
                    out[q, j] = float(np.max(vec @ query_vectors[q]))
        return out

    # -- the ranking core ---------------------------------------------------------------------------
    def fusion_settings(self, alpha: float | None = None) -> FusionSettings:
        """The alpha and normalisation fusion uses, and where they came from: an explicit ``alpha`` (here or in
        the config) with the configured normalisation, else the calibration of this (encoder, captioner, text
        encoder), else the paper's 0.3 (``cgrs.fusion.calibration.resolve_fusion``)."""
        return resolve_fusion(self.config, self.captioner, self.encoder, self.text_encoder.id, alpha)

    def candidates(self, gallery: GalleryIndex, texts: Sequence[str], k: int | None = None, *,
                   captions: bool = True, query_vectors: np.ndarray | None = None, mask: np.ndarray | None = None,
                   progress: Progress | None = None) -> Candidates:
        """Stage 1 (and the rescorer) for each text, then, with ``captions``, the caption score of the first
        ``top_k`` candidates (captions the store lacks are made first, each distinct image once).

        Args:
            gallery: the built gallery index (``build_index``).
            texts: the query texts (caption scores compare them with the captions).
            k: candidates per query (default ``top_k``); beyond ``top_k`` they stay in coarse order.
            captions: compute caption scores (False: stage 1 only, e.g. to plan captioning).
            query_vectors: stage-1 query embeddings when already computed (e.g. an example image's).
            mask: the gallery rows a query may return (a filter), None for all.
            progress: advanced by the number of images captioned.

        Returns:
            ``Candidates`` (``reranked`` = the columns fusion re-sorts) with per-query timings.
        """
        texts = list(texts)
        n = max(1, len(texts))
        t0 = time.perf_counter()
        vectors = self.encode_queries(texts) if query_vectors is None else query_vectors
        t1 = time.perf_counter()
        cand = self.coarse(gallery, vectors, texts, max(k or 0, self.config.top_k), mask=mask)
        if k is not None and k < cand.rows.shape[1]:
            cand = cand.top(k)
        cand.reranked = min(self.config.top_k, cand.rows.shape[1])
        t2 = time.perf_counter()
        cand.timings_ms = {"encode_query": (t1 - t0) * 1e3 / n, "stage1": (t2 - t1) * 1e3 / n}
        return self.add_caption_scores(gallery, texts, cand, progress) if captions else cand

    def add_caption_scores(self, gallery: GalleryIndex, texts: Sequence[str], cand: Candidates,
                           progress: Progress | None = None, sentence_vectors: np.ndarray | None = None) -> Candidates:
        """Set ``cand.caption``: cos(text, caption) for the re-ranked columns (captions the store lacks are
        made first, each distinct image once), ``MISSING_CAPTION_SCORE`` elsewhere; ``sentence_vectors``: the
        texts already embedded by the sentence encoder. Returns ``cand``."""
        n = max(1, len(texts))
        t = time.perf_counter()
        top = cand.rows[:, :cand.reranked]
        needed = [gallery.images[r] for r in np.unique(top).tolist()]
        self.caption(needed, progress)
        self.caption_vectors(needed)  # embedded once per image
        t1 = time.perf_counter()
        cand.caption = np.full(cand.rows.shape, MISSING_CAPTION_SCORE, np.float32)
        if len(texts) and top.size:
            sentences = self.text_encoder.encode(list(texts)) if sentence_vectors is None else sentence_vectors
            cand.caption[:, :top.shape[1]] = self.semantic_scores(sentences, gallery, top)
        cand.timings_ms.update(captions=(t1 - t) * 1e3 / n, caption_scores=(time.perf_counter() - t1) * 1e3 / n)
        return cand

    def rank(self, gallery: GalleryIndex, texts: Sequence[str], k: int | None = None, alpha: float | None = None,
             progress: Progress | None = None, mask: np.ndarray | None = None,
             query_vectors: np.ndarray | None = None) -> Ranked:
        """Both stages for each text: candidates, caption scores, fusion, final order (the top ``top_k``
        re-ranked, the rest of the ``k`` in coarse order).

        Example:
            >>> ranked = pipeline.rank(gallery, ["a river with a bridge"], k=10)  # doctest: +SKIP
            >>> ranked.rows[0][:3]  # gallery rows, best first  # doctest: +SKIP
        """
        return self.fuse(self.candidates(gallery, texts, k, progress=progress, mask=mask, query_vectors=query_vectors),
                         alpha)

    def fuse(self, cand: Candidates, alpha: float | None = None) -> Ranked:
        """Candidates with caption scores in final order, by the fusion ``fusion_settings(alpha)`` names."""
        fusion = self.fusion_settings(alpha)
        t = time.perf_counter()
        ranked = rank_candidates(cand, fusion.alpha, fusion.normalization)
        ranked.timings_ms["rerank"] = (time.perf_counter() - t) * 1e3 / max(1, len(cand))
        ranked.fusion = replace(fusion, normalization=ranked.normalization)   # "auto" made concrete
        return ranked

    def results(self, gallery: GalleryIndex, ranked: Ranked, texts: Sequence[str]) -> list[SearchResult]:
        """``SearchResult`` views of a ranking: every hit with its file, metadata and stored caption."""
        out = []
        for q, text in enumerate(texts):
            images = [gallery.images[r] for r in ranked.rows[q].tolist()]
            hits = ranked.hits(q, gallery.ids, self.captions_for(images))
            for hit, image in zip(hits, images):
                meta = gallery.metas.get(image.key)
                hit.path = str(Path(image.path).resolve())
                hit.platform = image.platform or (meta and meta.platform)
                if meta is not None:
                    hit.lat, hit.lon = meta.lat, meta.lon
                    hit.taken_at = meta.taken_at.isoformat() if meta.taken_at else None
            out.append(SearchResult(text, hits, ranked.fusion, ranked.timings_ms))
        return out

    def search(self, gallery: GalleryIndex, texts: str | Sequence[str] | None, k: int | None = None,
               alpha: float | None = None, *, where: Where | None = None, image: str | Path | None = None,
               dedupe: float | None = None) -> list[SearchResult]:
        """Both stages for each query text (one string is one query); captions missing from the store are
        made first. Returns one ``SearchResult`` per text, hits best first.

        Args:
            gallery: the built gallery index.
            texts: the query texts (None or empty with ``image``: search by the example alone).
            k: hits per query (default ``top_k``): the first ``top_k`` re-ranked, the rest in coarse order.
            alpha: weight of the coarse score (default: explicit, calibrated or the paper's).
            where: filters (place, time, folder, platform) applied to the gallery rows before the top-k,
                and ``min_score`` applied to the fused scores.
            image: an example image (gallery id or file): alone, its embedding is the query (no captions
                to fuse: coarse order); with texts, each query vector is the normalised sum of the text's
                and the image's embeddings, and captions fuse with the text as usual.
            dedupe: hide a hit whose stage-1 cosine with a better hit is at least this (near-duplicate
                frames); ``SearchResult.hidden`` counts them.
        """
        found = self.search_candidates(gallery, texts, k, where=where, image=image, dedupe=dedupe)
        return self.search_results(gallery, found, k, alpha, where=where, dedupe=dedupe)

    def search_candidates(self, gallery: GalleryIndex, texts: str | Sequence[str] | None, k: int | None = None, *,
                          where: Where | None = None, image: str | Path | None = None,
                          dedupe: float | None = None) -> tuple[Candidates, list[str], int]:
        """The part of ``search`` no alpha changes (the server keeps it): the candidates, captions scored
        (None for an example image alone), the query texts and how many images lacked filtered metadata."""
        texts = [texts] if isinstance(texts, str) else list(texts or [])
        mask, without = where.mask(gallery.meta) if where is not None else (None, 0)
        k = k or self.config.top_k
        depth = k if dedupe is None else min(len(gallery), 4 * k)  # room to fill k after hiding duplicates
        vectors = None
        if image is not None:
            example = self.example_vector(gallery, image)
            vectors = example[None] if not texts else self.encode_queries(texts) + example
            vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)
        if not texts:  # an example image alone: no text to compare captions with
            texts = [f"image {Path(str(image)).name}"]
            return self.candidates(gallery, texts, depth, captions=False, query_vectors=vectors, mask=mask), texts, without
        return self.candidates(gallery, texts, depth, mask=mask, query_vectors=vectors), texts, without

    def search_results(self, gallery: GalleryIndex, found: tuple[Candidates, list[str], int], k: int | None = None,
                       alpha: float | None = None, *, where: Where | None = None,
                       dedupe: float | None = None) -> list[SearchResult]:
        """``search``'s second part: ``search_candidates``'s output fused for ``alpha``, cut by ``min_score``,
        near-duplicates hidden, ``k`` hits each."""
        cand, texts, without = found
        if cand.caption is None:  # an example image alone: the coarse order
            ranked = rank_candidates(replace(cand, caption=np.full(cand.rows.shape, MISSING_CAPTION_SCORE, np.float32)),
                                     1.0, "none")
            ranked.fusion = FusionSettings(1.0, "none", "search by example image: no query text for the captions")
        else:
            ranked = self.fuse(cand, alpha)
        results = self.results(gallery, ranked, texts)
        for result in results:
            kept = [h for h in result if where is None or where.min_score is None
                    or (h.coarse_score if h.final_score is None else h.final_score) >= where.min_score]
            shown = _distinct(kept, gallery, dedupe) if dedupe is not None else kept
            result.hidden, result.without_meta = len(kept) - len(shown), without
            result[:] = shown[:k or self.config.top_k]
        return results

    def close(self) -> None:
        if "caption_store" in self.__dict__:
            self.caption_store.close()
        if "captioner" in self.__dict__:
            self.captioner.close()


def _distinct(hits: list[Hit], gallery: GalleryIndex, threshold: float) -> list[Hit]:
    """The hits whose stage-1 cosine with every better hit kept is below ``threshold`` (in order)."""
    kept: list[Hit] = []
    vectors: list[np.ndarray] = []
    for hit in hits:
        vector = np.asarray(gallery.vectors[gallery.row_of[hit.image_id]], np.float32)
        if not vectors or float(np.max(np.stack(vectors) @ vector)) < threshold:
            kept.append(hit)
            vectors.append(vector)
    return kept
