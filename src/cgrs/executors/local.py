"""``local``: the gallery stages in this process (the default)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from .base import EXECUTORS, Executor, Progress
from .ray_executor import RayOptions

if TYPE_CHECKING:
    from ..captioners import Captioner, CaptionRunReport, CaptionStore
    from ..data.dataset import GalleryImage
    from ..index import EmbeddingStore
    from ..pipeline.config import PipelineConfig


class LocalOptions(RayOptions):
    """``local`` takes the ``ray`` executor's options and ignores them (one config file can carry both);
    any other key is an error."""


@EXECUTORS.register("local", "this process: the pipeline's encoder and captioner, batches in order",
                    options=LocalOptions, argument=None)
class LocalExecutor(Executor):
    """Embeds ``image_batch_size`` images at a time with the pipeline's encoder; captions through the
    runner (batched local models, concurrent remote APIs). Options meant for other executors are ignored,
    so one config file can carry both."""

    name = "local"

    def __init__(self, **_ignored) -> None:
        pass

    def embed(self, config: PipelineConfig, encoder, store: EmbeddingStore, images: Sequence[GalleryImage],
              progress: Progress | None = None) -> int:
        """Embed the images the store lacks; batch i+1 is decoded (and, for an encoder with
        ``prepare_images``, resized and scaled) in background threads while batch i is encoded."""
        from ..data.loader import load_images, prefetch

        keys = [image.key for image in images]
        size = config.image_batch_size
        todo = store.pending_positions(keys)   # what fill() will ask for, in its order and batches
        if not todo:
            return 0
        encoder = encoder()
        expected = iter([todo[start:start + size] for start in range(0, len(todo), size)])
        loaded = prefetch([[images[i] for i in todo[start:start + size]] for start in range(0, len(todo), size)],
                          getattr(encoder, "prepare_images", None), config.workers)

        def compute(positions: list[int]) -> np.ndarray:
            pixels = next(loaded, None)
            if list(positions) != next(expected, None):   # fill() asked for another batch: decode that one
                pixels = load_images([images[i] for i in positions], config.workers)
            return encoder.encode_images(pixels)

        try:
            return store.fill(keys, compute, batch=size, progress=progress)
        finally:
            loaded.close()

    def caption(self, config: PipelineConfig, captioner: Captioner, store: CaptionStore, images: Sequence[GalleryImage],
                progress: Progress | None = None) -> CaptionRunReport:
        from ..captioners import run_captioner

        return run_captioner(captioner, images, store, progress)
