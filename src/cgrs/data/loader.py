"""Decoding gallery images for the encoders: shared by the pipeline and the executors (local, Ray),
so that neither imports the other to reach it."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Sequence

from PIL import Image

from .dataset import GalleryImage
from .images import load_image


def load_images(images: Sequence[GalleryImage], workers: int = 2) -> list[Image.Image]:
    """Decode images in order, a thread pool overlapping file I/O and JPEG decoding.

    Args:
        images: gallery images (their ``path`` is read).
        workers: decoding threads; 1 or less decodes in this thread.

    Returns:
        RGB images, one per input, same order; an unreadable file raises ``ImageLoadError`` naming it.

    ``load_images(dataset.images[:32], workers=4)``
    """
    if workers <= 1:
        return [load_image(image.path) for image in images]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda image: load_image(image.path), images))
