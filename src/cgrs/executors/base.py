"""The executor interface: run the embedding and captioning of a gallery for a pipeline."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, Sequence

from ..registry import Registry

if TYPE_CHECKING:  # no import cycle at run time: pipeline.core imports this package
    from ..captioners import CaptionRunReport
    from ..data.dataset import GalleryImage
    from ..pipeline.config import PipelineConfig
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


def validate_executor(config: PipelineConfig) -> dict:
    """Check ``executor`` and ``executor_options`` of a config (nothing starts); returns the typed options.

    Raises DataError (one line naming the executor, the option and where it came from) or
    UnknownBackendError. Example: ``validate_executor(PipelineConfig(executor="ray"))`` -> ``{}``.
    """
    from ..factory import option_sources

    options = dict(config.executor_options)
    return EXECUTORS.validate(config.executor, options, option_sources(config, "executor", options))


def build_executor(config: PipelineConfig) -> Executor:
    """The executor a config names (``executor``, ``executor_options``), validated first."""
    from ..factory import option_sources

    options = dict(config.executor_options)
    return EXECUTORS.create(config.executor, option_sources(config, "executor", options), **options)


def executor_for(pipeline: Pipeline) -> Executor:
    """The executor a pipeline's config names (``build_executor``)."""
    return build_executor(pipeline.config)


def with_options(config, executor_options: dict | None = None, index_options: dict | None = None):
    """A copy of a ``PipelineConfig`` whose executor and index options are updated key by key (command-line
    flags over a config file's tables), leaving the other keys as the file set them."""
    update: dict[str, dict] = {}
    flags = {"executor_options": {k: v for k, v in (executor_options or {}).items() if v is not None},
             "index_options": dict(index_options or {})}
    for field, given in flags.items():
        if given:
            update[field] = {**getattr(config, field), **given}
    if not update:
        return config
    copy = config.model_copy(update=update)
    copy._sources = {**getattr(config, "_sources", {}),
                     **{f"{field}.{key}": "flag" for field, given in flags.items() for key in given}}
    return copy
