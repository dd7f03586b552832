"""Datasets: galleries, queries and relevance sets, the readers for each format, and image metadata."""

from .dataset import Dataset, GalleryImage, Query
from .filters import Where, parse_where
from .images import content_hash, load_image
from .metadata import METADATA_FILE, GalleryMeta, ImageMeta, MetadataStore
from .readers import READERS, normalize_sentence, open_dataset, read_captions_jsonl, read_geotext_json, read_image_folder

__all__ = ["Dataset", "GalleryImage", "GalleryMeta", "ImageMeta", "METADATA_FILE", "MetadataStore", "Query", "READERS",
           "Where", "content_hash", "load_image", "normalize_sentence", "open_dataset", "parse_where",
           "read_captions_jsonl", "read_geotext_json", "read_image_folder"]
