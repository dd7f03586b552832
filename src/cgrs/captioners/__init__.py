"""Stage-2 captioners (registry ``CAPTIONERS``), the caption store and the runner."""

from ..registry import import_backends
from .base import CAPTIONERS, Captioner, CaptionJob, CaptionOutcome
from .prompts import PAPER_PROMPT, prompt_hash, resolve_prompt
from .runner import CaptionRunReport, run_captioner
from .store import CaptionStore

import_backends(__name__, ("retrieval", "openai_api", "hf_vlm"))  # each backend module registers itself

__all__ = ["CAPTIONERS", "CaptionJob", "CaptionOutcome", "Captioner", "CaptionStore", "CaptionRunReport",
           "PAPER_PROMPT", "prompt_hash", "resolve_prompt", "run_captioner"]
