"""``hf:<hub id or local folder>``: transformers dual encoders (CLIP, SigLIP and kin) via ``from_pretrained``."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image

from ..errors import ModelLoadError
from .base import ENCODERS, DualEncoder, l2_normalize


def _features(output) -> torch.Tensor:  # noqa: F821
    """transformers 5 returns a ModelOutput from get_*_features (embedding in pooler_output); 4.x a tensor."""
    if hasattr(output, "pooler_output") and output.pooler_output is not None:
        return output.pooler_output
    if isinstance(output, (tuple, list)):
        return output[0]
    return output


def _weights_fingerprint(source: str) -> str:
    """A short hash of a local model folder's weight files (size + mtime), so retrained weights get a new id."""
    path = Path(source)
    if not path.is_dir():
        return source
    digest = hashlib.sha256()
    for file in sorted(path.glob("*.safetensors")) + sorted(path.glob("*.bin")):
        stat = file.stat()
        digest.update(f"{file.name}:{stat.st_size}:{int(stat.st_mtime)}".encode())
    return f"{path.resolve()}@{digest.hexdigest()[:12]}"


@ENCODERS.register("hf", "transformers dual encoder (CLIP, SigLIP, ...): hf:<hub id or local folder>")
class HFDualEncoder(DualEncoder):
    def __init__(self, model: str, device: str | None = None, dtype: str | None = None,
                 image_batch_size: int = 32, text_batch_size: int = 128, max_length: int | None = None) -> None:
        import torch
        from transformers import AutoModel, AutoProcessor

        self._torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        torch_dtype = getattr(torch, dtype) if dtype else (torch.float16 if self.device.startswith("cuda") else torch.float32)
        try:
            self.processor = AutoProcessor.from_pretrained(model)
            self.model = AutoModel.from_pretrained(model, dtype=torch_dtype).to(self.device).eval()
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
        self.id = f"hf:{_weights_fingerprint(model)}"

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
