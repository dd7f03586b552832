"""The executor interface: run the embedding and captioning of a gallery for a pipeline."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, Sequence

from ..registry import Registry

if TYPE_CHECKING:  # no import cycle at run time: pipeline.core imports this package
    from ..captioners import CaptionRunReport
    from ..data.dataset import GalleryImage
    from ..pipeline.core import Pipeline

Progress = Callable[[int], None]


class Executor(ABC):
    """Runs a pipeline's gallery stages; results go to the pipeline's stores, committed as they arrive.

    ``embed`` computes what the embedding store lacks and returns how many vectors it computed;
    ``caption`` captions what the caption store lacks and returns the run's report. Work already
    committed is never redone, so a killed run is resumed by running it again.
    """

    name: str

    @abstractmethod
    def embed(self, pipeline: Pipeline, images: Sequence[GalleryImage], progress: Progress | None = None) -> int:
        """Fill the embedding store for ``images``."""

    @abstractmethod
    def caption(self, pipeline: Pipeline, images: Sequence[GalleryImage],
                progress: Progress | None = None) -> CaptionRunReport:
        """Fill the caption store for ``images`` (each distinct image once)."""


EXECUTORS: Registry[Executor] = Registry("executor")


def executor_for(pipeline: Pipeline) -> Executor:
    """The executor a pipeline's config names (``executor``, ``executor_options``)."""
    return EXECUTORS.create(pipeline.config.executor, **pipeline.config.executor_options)


def with_options(config, executor_options: dict | None = None, index_options: dict | None = None):
    """A copy of a ``PipelineConfig`` whose executor and index options are updated key by key (command-line
    flags over a config file's tables), leaving the other keys as the file set them."""
    update = {}
    if executor_options:
        update["executor_options"] = {**config.executor_options, **{k: v for k, v in executor_options.items() if v is not None}}
    if index_options:
        update["index_options"] = {**config.index_options, **index_options}
    return config.model_copy(update=update) if update else config
