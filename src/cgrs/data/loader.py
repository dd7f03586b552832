"""Decoding gallery images for the encoders: shared by the pipeline and the executors (local, Ray),
so that neither imports the other to reach it."""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Iterator, Sequence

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


def prefetch(batches: Sequence[Sequence[GalleryImage]], prepare: Callable[[list[Image.Image]], Any] | None = None,
             workers: int = 2, depth: int = 1) -> Iterator[Any]:
    """Each batch decoded (and ``prepare``d), in order, decoding the next ``depth`` batches in background
    threads while the caller computes on this one: JPEG decoding and resizing overlap the forward passes.

    Args:
        batches: lists of gallery images.
        prepare: applied to each decoded batch in the background (an encoder's ``prepare_images``:
            resize and scale to the network input); None yields the PIL images.
        workers: decoding threads per batch (as in ``load_images``).
        depth: batches decoded ahead of the one being consumed (1 is enough when compute dominates).

    Returns:
        an iterator of ``prepare(images)`` (or the images), one per batch; a file that cannot be decoded
        raises ``ImageLoadError`` naming it when its batch is reached. Closing the iterator early stops
        the background work.

    ``for pixels in prefetch(chunks, encoder.prepare_images): encoder.encode_images(pixels)``
    """

    def job(batch: Sequence[GalleryImage]) -> Any:
        images = load_images(batch, workers)
        return prepare(images) if prepare is not None else images

    pool = ThreadPoolExecutor(1, thread_name_prefix="cgrs-prefetch")
    pending: deque[Future] = deque()
    try:
        for batch in batches:
            pending.append(pool.submit(job, batch))
            if len(pending) > depth:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for future in pending:
            future.cancel()
        pool.shutdown(wait=False, cancel_futures=True)
