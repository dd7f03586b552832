"""Frozen-backbone features of the ``lite`` encoder, cached on disk, and a captioned split with its features.

The backbones of ``lite`` are frozen, so their pooled features are extracted once and kept on disk,
keyed by image content hash (and text hash). Training the heads (``cgrs.training.lite``) and
rebuilding the retrieval captioner's reference set (``cgrs.captioners.retrieval``) both read a split
through ``load_split``; this module sits under both so that neither imports the other.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..data.images import load_image
from ..data.readers import normalize_sentence, read_captions_jsonl
from .lite import DEFAULT_IMAGE_PARTS, IMAGE_SIZE, TEXT_PARTS, TEXT_SPEC, ImageBackbone, TextBackbone, part_channels

Progress = Callable[[str, int, int], None]
DEFAULT_CACHE = Path(".cgrs-cache") / "features"


def text_key(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


class FeatureCache:
    """Frozen-backbone features on disk, keyed by content: a second run, another split, a renamed
    file or other hyper-parameters extract nothing again.

    Images: one float16 ``.npz`` per (input size, dihedral view, image content hash) holding one
    array per pooled part, so any subset of parts is served and new parts are added to the file.
    Texts: one float16 ``.npy`` per sha256 of the text. Files are written atomically (temp + rename),
    so an interrupted extraction loses at most the batch in progress.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.text_dir = self.root / f"text-{hashlib.sha256(TEXT_SPEC.encode()).hexdigest()[:12]}"

    def image_path(self, size: int, view: int, key: str) -> Path:
        return self.root / f"effnet-lite0-{size}" / f"view{view}" / key[:2] / f"{key}.npz"

    def text_path(self, key: str) -> Path:
        return self.text_dir / key[:2] / f"{key}.npy"

    @staticmethod
    def _atomic_save(path: Path, save) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as handle:
            save(handle)
        tmp.replace(path)

    def _read_image(self, size: int, view: int, key: str) -> dict[str, np.ndarray]:
        path = self.image_path(size, view, key)
        if not path.is_file():
            return {}
        try:
            with np.load(path) as data:
                return {name: data[name] for name in data.files}
        except (OSError, ValueError, EOFError):   # a damaged cache file is re-extracted
            return {}

    def put_image(self, size: int, view: int, key: str, parts: dict[str, np.ndarray]) -> None:
        merged = {**self._read_image(size, view, key), **{k: v.astype(np.float16) for k, v in parts.items()}}
        self._atomic_save(self.image_path(size, view, key), lambda h: np.savez(h, **merged))

    def image_features(self, keys: Sequence[str], paths: Sequence[Path], views: Sequence[int], size: int,
                       parts: Sequence[str], backbone: Callable[[], ImageBackbone],
                       progress: Progress | None = None, batch_size: int = 16) -> np.ndarray:
        """(n, len(views), dim) float32 features (parts concatenated in order); extracts only what is missing,
        with the lazily built ``backbone`` (which must compute ``parts`` at ``size``)."""
        parts = list(parts)
        out = np.zeros((len(keys), len(views), sum(part_channels(p) for p in parts)), dtype=np.float32)
        todo: list[int] = []
        for i, key in enumerate(keys):
            for j, view in enumerate(views):
                stored = self._read_image(size, view, key)
                if not all(p in stored for p in parts):
                    todo.append(i)
                    break
                out[i, j] = np.concatenate([stored[p] for p in parts])
        model = backbone() if todo else None
        bounds = np.cumsum([0] + [part_channels(p) for p in parts])
        for start in range(0, len(todo), batch_size):
            rows = todo[start:start + batch_size]
            feats = model.features([load_image(paths[i]) for i in rows], views)
            for j, i in enumerate(rows):
                out[i] = feats[j].astype(np.float16)
                for vi, view in enumerate(views):
                    self.put_image(size, view, keys[i], {p: feats[j, vi, bounds[n]:bounds[n + 1]]
                                                         for n, p in enumerate(parts)})
            if progress:
                progress("image features", start + len(rows), len(todo))
        return out

    def text_features(self, texts: Sequence[str], backbone: Callable[[], TextBackbone],
                      progress: Progress | None = None, batch_size: int = 256) -> np.ndarray:
        """(n, dim) float32 features of each text; extracts only what is missing."""
        keys = [text_key(t) for t in texts]
        todo = sorted({k: t for k, t in zip(keys, texts) if not self.text_path(k).is_file()}.items())
        model = backbone() if todo else None
        for start in range(0, len(todo), batch_size):
            chunk = todo[start:start + batch_size]
            feats = model.features([t for _, t in chunk])
            for (k, _), f in zip(chunk, feats):
                self._atomic_save(self.text_path(k), lambda h, f=f: np.save(h, f.astype(np.float16)))
            if progress:
                progress("text features", min(start + batch_size, len(todo)), len(todo))
        return np.stack([np.load(self.text_path(k)) for k in keys]).astype(np.float32) if keys else \
            np.zeros((0, sum(TEXT_PARTS.values())), dtype=np.float32)


@dataclass
class SplitData:
    """One split's captions, its features and the positives structure."""

    image_ids: list[str]
    keys: list[str]
    paths: list[Path]
    captions: list[list[str]]
    image_feats: np.ndarray            # (n, views, dim)
    text_feats: np.ndarray             # (n_captions, dim), captions flattened image by image
    caption_image: np.ndarray          # (n_captions,) image row of each caption
    caption_group: np.ndarray          # (n_captions,) id of the normalised sentence
    image_groups: list[set[int]]       # sentence ids of each image
    views: list[int] = field(default_factory=lambda: [0])   # the dihedral view of each image_feats column

    def with_views(self, views: Sequence[int]) -> SplitData:
        """The same split restricted to some of its views."""
        cols = [self.views.index(v) for v in views]
        return SplitData(**{**self.__dict__, "image_feats": self.image_feats[:, cols], "views": list(views)})


def load_split(data: Path, split: str, cache: FeatureCache, views: Sequence[int], progress: Progress | None = None,
               max_images: int | None = None, device: str = "cpu", image_size: int = IMAGE_SIZE,
               image_parts: Sequence[str] = tuple(DEFAULT_IMAGE_PARTS)) -> SplitData:
    """A split's captions and cached features (extracting what the cache lacks)."""
    dataset = read_captions_jsonl(data, split=split)
    if max_images:
        dataset = dataset.subset(max_images=max_images)
    by_image: dict[str, list[str]] = {image.image_id: [] for image in dataset.images}
    for query in dataset.queries:
        by_image[query.source_image].append(query.text)
    images = dataset.images
    keys = [image.key for image in images]
    captions = [by_image[image.image_id] for image in images]
    backbones: dict[str, object] = {}

    def image_backbone() -> ImageBackbone:
        if "image" not in backbones:
            backbones["image"] = ImageBackbone(device, image_size, image_parts)
        return backbones["image"]

    def text_backbone() -> TextBackbone:
        if "text" not in backbones:
            backbones["text"] = TextBackbone(device=device)
        return backbones["text"]

    image_feats = cache.image_features(keys, [image.path for image in images], views, image_size, image_parts,
                                       image_backbone, progress)
    flat = [c for caps in captions for c in caps]
    text_feats = cache.text_features(flat, text_backbone, progress)
    groups: dict[str, int] = {}
    caption_group = np.array([groups.setdefault(normalize_sentence(c), len(groups)) for c in flat], dtype=np.int64)
    caption_image = np.repeat(np.arange(len(images)), [len(c) for c in captions])
    image_groups = [set() for _ in images]
    for g, i in zip(caption_group, caption_image):
        image_groups[i].add(int(g))
    return SplitData([im.image_id for im in images], keys, [im.path for im in images], captions, image_feats,
                     text_feats, caption_image, caption_group, image_groups, list(views))
