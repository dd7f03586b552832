"""The executor interface: run the embedding and captioning of a gallery for a pipeline."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Callable, Sequence

from ..registry import Registry

if TYPE_CHECKING:
    from ..captioners import Captioner, CaptionRunReport, CaptionStore
    from ..data.dataset import GalleryImage
    from ..encoders import DualEncoder
    from ..index import EmbeddingStore
    from ..pipeline.config import PipelineConfig

Progress = Callable[[int], None]


class Executor(ABC):
    """Runs the gallery stages over the parts it is handed (a reader, a mapper, a writer, as in
    clip-retrieval): the images, the model (or the config that builds it on a worker) and the store, to
    which results are committed as they arrive. Work already committed is never redone, so a killed run is
    resumed by running it again.
    """

    name: str

    @abstractmethod
    def embed(self, config: PipelineConfig, encoder: Callable[[], DualEncoder], store: EmbeddingStore,
              images: Sequence[GalleryImage], progress: Progress | None = None) -> int:
        """Fill ``store`` for ``images`` (``encoder()`` builds or returns this process's encoder; workers
        build theirs from ``config``); returns how many vectors were computed."""

    @abstractmethod
    def caption(self, config: PipelineConfig, captioner: Captioner, store: CaptionStore,
                images: Sequence[GalleryImage], progress: Progress | None = None) -> CaptionRunReport:
        """Fill ``store`` with ``captioner``'s captions of ``images`` (each distinct image once)."""


EXECUTORS: Registry[Executor] = Registry("executor")


def validate_executor(config: PipelineConfig, source: str | None = None) -> None:
    """Check ``executor`` and ``executor_options`` of a config (nothing starts); one DataError line otherwise."""
    EXECUTORS.validate(config.executor, config.executor_options, source)


def build_executor(config: PipelineConfig) -> Executor:
    """The executor a config names (``executor``, ``executor_options``), validated first."""
    return EXECUTORS.create(config.executor, **config.executor_options)
