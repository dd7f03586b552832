"""The dataset model: a gallery of images, text queries, and relevance sets per protocol."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

from ..errors import DataError
from .images import content_hash


@dataclass(frozen=True)
class GalleryImage:
    """One gallery image; ``image_id`` is unique within a dataset; ``platform`` (drone / satellite / ground)
    where the reader knows it."""

    image_id: str
    path: Path
    platform: str | None = None

    @cached_property
    def key(self) -> str:
        """Content hash: the key of the embedding and caption stores."""
        return content_hash(self.path)


@dataclass(frozen=True)
class Query:
    query_id: str
    text: str
    source_image: str | None = None  # the image the text was written for, when known


@dataclass
class Dataset:
    """Gallery + queries; ``relevance[protocol][i]`` is the set of image ids relevant to query i; ``root``: the
    folder image paths are relative to (an image's folder, for filters, is its path below it)."""

    name: str
    images: list[GalleryImage]
    queries: list[Query]
    relevance: dict[str, list[frozenset[str]]] = field(default_factory=dict)
    default_protocol: str | None = None
    root: Path | None = None

    def __post_init__(self) -> None:
        repeated = [i for i, n in Counter(image.image_id for image in self.images).items() if n > 1]
        if repeated:
            raise DataError(f"dataset {self.name!r}: image id {repeated[0]!r} appears more than once in the gallery")
        for protocol, sets in self.relevance.items():
            if len(sets) != len(self.queries):
                raise DataError(f"dataset {self.name!r}: protocol {protocol!r} has {len(sets)} relevance sets for {len(self.queries)} queries")

    @property
    def protocols(self) -> list[str]:
        return list(self.relevance)

    @cached_property
    def image_index(self) -> dict[str, int]:
        return {image.image_id: i for i, image in enumerate(self.images)}

    def relevant_indices(self, protocol: str) -> list[list[int]]:
        """Relevance sets as gallery row numbers (text-to-image)."""
        index = self.image_index
        return [sorted(index[i] for i in rel if i in index) for rel in self.relevance[protocol]]

    def image_to_text_relevance(self, protocol: str) -> list[list[int]]:
        """For each gallery image, the query numbers it is relevant to (image-to-text)."""
        out: list[list[int]] = [[] for _ in self.images]
        for q, rows in enumerate(self.relevant_indices(protocol)):
            for row in rows:
                out[row].append(q)
        return out

    def subset(self, max_images: int | None = None, max_queries: int | None = None) -> Dataset:
        """A smaller dataset for quick runs: the first images and the queries relevant to them."""
        images = self.images[:max_images] if max_images else self.images
        kept = {image.image_id for image in images}
        picks = [i for i, q in enumerate(self.queries)
                 if any(rel[i] & kept for rel in self.relevance.values())]
        if max_queries:
            picks = picks[:max_queries]
        return replace(self, images=images, queries=[self.queries[i] for i in picks],
                       relevance={p: [sets[i] & kept for i in picks] for p, sets in self.relevance.items()})
