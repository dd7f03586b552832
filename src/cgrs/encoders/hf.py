"""``hf:<hub id or local folder>``: transformers dual encoders (CLIP, SigLIP and kin) via ``from_pretrained``."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Sequence

import numpy as np
from PIL import Image
from pydantic import Field

from ..errors import ModelLoadError
from ..fingerprint import weights_fingerprint
from ..registry import Options
from .base import ENCODERS, DualEncoder, l2_normalize


def _features(output) -> torch.Tensor:  # noqa: F821
    """transformers 5 returns a ModelOutput from get_*_features (embedding in pooler_output); 4.x a tensor."""
    if hasattr(output, "pooler_output") and output.pooler_output is not None:
        return output.pooler_output
    if isinstance(output, (tuple, list)):
        return output[0]
    return output


class HFEncoderOptions(Options):
    """Options of ``hf:<model>``."""

    device: str | None = None
    dtype: Literal["float32", "float16", "bfloat16"] | None = None   # None: float16 on CUDA, float32 on CPU
    revision: str | None = None          # hub branch, tag or commit (part of the id once resolved)
    image_batch_size: int = Field(32, ge=1)
    text_batch_size: int = Field(128, ge=1)
    max_length: int | None = Field(None, ge=1)


@ENCODERS.register("hf", "transformers dual encoder (CLIP, SigLIP, ...): hf:<hub id or local folder>",
                   options=HFEncoderOptions, argument="hub id or local folder", required=True)
class HFDualEncoder(DualEncoder):
    """A transformers model with ``get_image_features``/``get_text_features``; its ``id`` names the weights
    (a folder's content digest, or the hub commit they were resolved to).

    Example:
        >>> encoder = HFDualEncoder("openai/clip-vit-base-patch32", device="cpu")  # doctest: +SKIP
    """

    def __init__(self, model: str, device: str | None = None, dtype: str | None = None,
                 image_batch_size: int = 32, text_batch_size: int = 128, max_length: int | None = None,
                 revision: str | None = None) -> None:
        import torch
        from transformers import AutoModel, AutoProcessor

        from ..fingerprint import require_hub_copy
        from ..text.minilm import quiet_transformers

        quiet_transformers()
        require_hub_copy(model, "encoder hf", revision)
        self._torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        torch_dtype = getattr(torch, dtype) if dtype else (torch.float16 if self.device.startswith("cuda") else torch.float32)
        try:
            self.processor = AutoProcessor.from_pretrained(model, revision=revision)
            self.model = AutoModel.from_pretrained(model, dtype=torch_dtype, revision=revision).to(self.device).eval()
        except Exception as exc:
            raise ModelLoadError(f"cannot load dual encoder {model!r} with transformers: {exc}") from exc
        if not (hasattr(self.model, "get_image_features") and hasattr(self.model, "get_text_features")):
            raise ModelLoadError(f"{model!r} ({type(self.model).__name__}) has no get_image_features/get_text_features: not a dual encoder")
        self.dtype = torch_dtype
        self.image_batch_size = image_batch_size
        self.text_batch_size = text_batch_size
        config = self.model.config
        self.max_length = max_length or getattr(getattr(config, "text_config", config), "max_position_embeddings", 77)
        self.dim = int(getattr(config, "projection_dim", 0) or getattr(config, "text_config", config).hidden_size)
        # SigLIP is trained with max_length padding; CLIP with dynamic padding.
        self._padding = "max_length" if "siglip" in type(self.model).__name__.lower() else True
        path = Path(model).expanduser()
        name = str(path.resolve()) if path.exists() else model
        self.id = f"hf:{name}@{weights_fingerprint(model, revision, self.model)}"

    def encode_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        torch = self._torch
        out = []
        with torch.inference_mode():
            for start in range(0, len(images), self.image_batch_size):
                batch = self.processor(images=list(images[start:start + self.image_batch_size]), return_tensors="pt")
                pixels = batch["pixel_values"].to(self.device, self.dtype)
                out.append(_features(self.model.get_image_features(pixel_values=pixels)).float().cpu().numpy())
        return l2_normalize(np.concatenate(out)) if out else np.zeros((0, self.dim), np.float32)

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        torch = self._torch
        out = []
        with torch.inference_mode():
            for start in range(0, len(texts), self.text_batch_size):
                batch = self.processor(text=list(texts[start:start + self.text_batch_size]), padding=self._padding,
                                       truncation=True, max_length=self.max_length, return_tensors="pt")
                batch = {k: v.to(self.device) for k, v in batch.items() if k in ("input_ids", "attention_mask")}
                out.append(_features(self.model.get_text_features(**batch)).float().cpu().numpy())
        return l2_normalize(np.concatenate(out)) if out else np.zeros((0, self.dim), np.float32)
