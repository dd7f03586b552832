"""Stage 2 captioners: one interface for batched local models and concurrent remote APIs.

A local model implements ``caption_batch`` (the runner hands it ``batch_size`` images at a time);
a remote API implements the coroutine ``acaption`` and sets ``concurrency`` (the runner keeps that
many requests in flight). Either way each caption is committed to the store as soon as it exists.
"""

from __future__ import annotations

from abc import ABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..registry import Registry
from .prompts import prompt_hash


@dataclass(frozen=True)
class CaptionJob:
    """One image to caption; ``key`` is its content hash."""

    key: str
    image_id: str
    path: Path


@dataclass
class CaptionOutcome:
    """A caption or the reason there is none; token counts when the backend reports them."""

    key: str
    text: str | None = None
    error: str | None = None
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    extra: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.text is not None and self.error is None


class Captioner(ABC):
    """``id`` names the model and every generation setting (never the API key); with the prompt
    hash it keys the caption store, so a changed setting never reuses a stale caption."""

    id: str
    prompt: str
    batch_size: int = 8
    concurrency: int = 1
    is_async: bool = False

    @property
    def prompt_hash(self) -> str:
        return prompt_hash(self.prompt)

    def caption_batch(self, jobs: list[CaptionJob]) -> list[CaptionOutcome]:
        """Caption a batch (local models). One outcome per job, same order."""
        raise NotImplementedError(f"{type(self).__name__} implements neither caption_batch nor acaption")

    async def acaption(self, job: CaptionJob) -> CaptionOutcome:
        """Caption one image (remote APIs); the runner awaits up to ``concurrency`` of these at once."""
        raise NotImplementedError(f"{type(self).__name__} is not an async captioner")

    def estimate_tokens(self, image_size: tuple[int, int] | None = None) -> tuple[int, int] | None:
        """Upper-bound (prompt, completion) tokens of one request, for cost plans; None where tokens
        cost nothing (local models). ``image_size`` (width, height) when known, else the worst case."""
        return None

    async def aclose(self) -> None:
        """Release what is bound to the event loop of a run (an async HTTP client); the runner awaits
        it when the run's loop ends."""

    def close(self) -> None:
        """Release clients or models."""


CAPTIONERS: Registry[Captioner] = Registry("captioner")


def id_value(value: Any) -> str:
    """A setting as written in a captioner id: ``true``/``false``, ``0`` for ``0.0``, else ``str``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(int(value)) if isinstance(value, float) and value.is_integer() else str(value)


def downscale(image, longest_side: int | None):
    """A PIL image brought down to ``longest_side`` (never up; None: as it is)."""
    if not longest_side or max(image.size) <= longest_side:
        return image
    from PIL import Image

    scale = longest_side / max(image.size)
    return image.resize((max(1, round(image.width * scale)), max(1, round(image.height * scale))), Image.Resampling.LANCZOS)
