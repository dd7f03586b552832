"""``local``: the gallery stages in this process (the default)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import numpy as np

from .base import EXECUTORS, Executor, Progress
from .ray_executor import RayOptions

if TYPE_CHECKING:
    from ..captioners import CaptionRunReport
    from ..data.dataset import GalleryImage
    from ..pipeline.core import Pipeline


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

    def embed(self, pipeline: Pipeline, images: Sequence[GalleryImage], progress: Progress | None = None) -> int:
        from ..data.loader import load_images

        keys = [image.key for image in images]

        def compute(positions: list[int]) -> np.ndarray:
            pixels = load_images([images[i] for i in positions], pipeline.config.workers)
            return pipeline.encoder.encode_images(pixels)

        return pipeline.embedding_store.fill(keys, compute, batch=pipeline.config.image_batch_size, progress=progress)

    def caption(self, pipeline: Pipeline, images: Sequence[GalleryImage],
                progress: Progress | None = None) -> CaptionRunReport:
        from ..captioners import run_captioner

        return run_captioner(pipeline.captioner, images, pipeline.caption_store, progress)
