"""Caption prompts. The default follows the CGRS paper's fixed prompt (centre building, surrounding
buildings and their relative positions, landmarks, layout; GPT-4o, at most 256 tokens)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..errors import DataError
from ..io import clean_text, lone_surrogate, read_text

PAPER_PROMPT = (
    "Describe this aerial image for text-based retrieval. First describe the building in the center of "
    "the image: its shape, size, color and roof. Then describe the surrounding buildings and their "
    "positions relative to the center building (left, right, above, below, near, far). Mention "
    "landmarks such as roads, parking lots, playgrounds, trees, grass and water, and the overall "
    "layout of the scene. Use plain sentences, no lists, at most 256 tokens."
)
PAPER_MAX_TOKENS = 256


def prompt_hash(prompt: str) -> str:
    """Short stable hash of the prompt text: part of every caption-store key."""
    return hashlib.sha256(prompt.encode("utf-8")).hexdigest()[:16]


def resolve_prompt(prompt: str | None) -> str:
    """``None`` -> the paper's prompt; ``@path`` or a ``.txt``/``.md`` path -> the file's text; else the string.

    A missing or unreadable prompt file, or a prompt that is not text (a lone surrogate), raises
    ``DataError`` naming it. ``resolve_prompt("@prompt.txt")``.
    """
    if prompt is None:
        return PAPER_PROMPT
    if bad := lone_surrogate(prompt):
        raise DataError(f"prompt {clean_text(prompt)[:60]!r} holds {bad}, which is not text")
    candidate = prompt[1:] if prompt.startswith("@") else prompt
    path = Path(candidate)
    if prompt.startswith("@") or (len(candidate) < 4096 and "\n" not in candidate and path.suffix in {".txt", ".md"}):
        return read_text(path, "prompt file").strip()
    return prompt
