"""``geotext:<checkpoint>``: the GeoText-1652 baseline as a stage-1 dual encoder (ITC), and
``geotext-itm:<checkpoint>``: its ITM head as the optional rescoring stage.

Inputs are prepared as the official eval: ``pre_caption`` (50 words), the BERT tokenizer padded to
``max_tokens`` = 50, bicubic 384 px resize with CLIP mean/std. The ITM score is the "match" logit
``itm_head(...)[:, 1]`` of the fusion layers' first token, as the official score matrix: a logit,
not a cosine, so fusion with caption scores must normalise it.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from PIL import Image
from pydantic import Field

from ...errors import DataError, ModelLoadError
from ...fingerprint import weights_fingerprint
from ...registry import Options
from ..base import ENCODERS, RESCORERS, DualEncoder, Rescorer
from .config import GeoTextConfig

DEFAULT_TOKENIZER = "bert-base-uncased"


def resolve_device(device: str | None) -> str:
    import torch

    return ("cuda" if torch.cuda.is_available() else "cpu") if device in (None, "", "auto") else device


def load_tokenizer(name: str | None):
    """The BERT tokenizer (a local folder or hub id; default bert-base-uncased); a ModelLoadError naming it."""
    from transformers import AutoTokenizer

    from ...fingerprint import require_hub_copy

    name = str(name or DEFAULT_TOKENIZER)
    require_hub_copy(name, "tokenizer")
    try:
        return AutoTokenizer.from_pretrained(name)
    except Exception as exc:
        raise ModelLoadError(f"cannot load the BERT tokenizer {name!r} (a local folder or hub id): {exc}") from exc


def resolve_config(config: str | GeoTextConfig | dict | None, from_file: GeoTextConfig | None) -> GeoTextConfig:
    """The architecture: an explicit ``config`` ("official", "tiny", a JSON path or dict) wins, then the
    checkpoint's own ``geotext_config``, then the official one."""
    if isinstance(config, GeoTextConfig):
        return config
    if isinstance(config, dict):
        return GeoTextConfig.from_dict(config)
    if config in (None, ""):
        return from_file or GeoTextConfig.official()
    if config in ("official", "tiny"):
        return getattr(GeoTextConfig, config)()
    file = Path(config)
    try:
        return GeoTextConfig.from_dict(json.loads(file.read_text(encoding="utf-8")))
    except FileNotFoundError as exc:
        raise ModelLoadError(f"GeoText config not found: {file} (use 'official', 'tiny' or a JSON file)") from exc
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise ModelLoadError(f"{file}: not a GeoText config: {exc}") from exc


class GeoTextRuntime:
    """A loaded model on its device plus tokenizer and transforms, shared by the encoder and rescorer."""

    def __init__(self, checkpoint: str | Path, tokenizer: str | None = None, device: str | None = None,
                 fp16: bool | None = None, config: str | GeoTextConfig | dict | None = None,
                 trust_checkpoint: bool = False) -> None:
        import torch

        from .checkpoint import load_checkpoint, load_into
        from .model import GeoTextModel
        from .preprocess import ImageTransform

        self.torch = torch
        self.path = Path(checkpoint)
        loaded = load_checkpoint(self.path, trust_checkpoint)
        self.config = resolve_config(config, loaded.geotext_config)
        self.device = resolve_device(device)
        self.fp16 = self.device.startswith("cuda") if fp16 is None else bool(fp16)
        if self.fp16 and not self.device.startswith("cuda"):
            raise ModelLoadError("fp16 needs a CUDA device; use fp16=False on CPU")
        model = GeoTextModel(self.config)
        load_into(model, loaded.state_dict, f"checkpoint {self.path}")
        self.dtype = torch.float16 if self.fp16 else torch.float32
        self.model = model.to(self.device, self.dtype).eval()   # the official eval halves the model too
        self.tokenizer = load_tokenizer(tokenizer)
        if len(self.tokenizer) > self.config.text.vocab_size:
            raise ModelLoadError(f"tokenizer {tokenizer or DEFAULT_TOKENIZER!r} has {len(self.tokenizer)} tokens, more than the model's "
                                 f"{self.config.text.vocab_size}-word vocabulary")
        self.transform = ImageTransform(self.config.image_res, self.config.image_mean, self.config.image_std)
        arch = hashlib.sha256(json.dumps(self.config.to_dict(), sort_keys=True).encode()).hexdigest()[:8]
        # path plus the content digest: retrained weights get a new id; hashed once, the encoder and rescorer share it
        self.weights = f"{self.path.resolve()}@{weights_fingerprint(self.path, length=12)}"
        self.id = f"geotext:{self.weights}:{arch}"

    def clean(self, texts: Sequence[str]) -> list[str]:
        from .preprocess import pre_caption

        out = []
        for i, text in enumerate(texts):
            try:
                out.append(pre_caption(text, self.config.max_words))
            except ValueError as exc:
                raise DataError(f"query {i} ({text[:40]!r}): no words left after GeoText text cleaning") from exc
        return out

    def tokenize(self, texts: Sequence[str]):
        batch = self.tokenizer(self.clean(texts), padding="max_length", truncation=True,
                               max_length=self.config.max_tokens, return_tensors="pt")
        return batch["input_ids"].to(self.device), batch["attention_mask"].to(self.device)

    def pixels(self, images: Sequence[Image.Image]):
        return self.transform.batch(images).to(self.device, self.dtype)


@lru_cache(maxsize=2)
def _runtime(checkpoint: str, mtime: float, tokenizer: str | None, device: str, fp16: bool | None,
             config: str | None, trust_checkpoint: bool) -> GeoTextRuntime:
    spec = json.loads(config) if config and config.startswith("{") else config
    return GeoTextRuntime(checkpoint, tokenizer, device, fp16, spec, trust_checkpoint)


def shared_runtime(checkpoint: str | Path, tokenizer: str | None = None, device: str | None = None,
                   fp16: bool | None = None, config: str | dict | None = None,
                   trust_checkpoint: bool = False) -> GeoTextRuntime:
    """One loaded model per (file, options): ``geotext`` and ``geotext-itm`` on the same file share it."""
    path = Path(checkpoint)
    if not path.is_file():
        raise ModelLoadError(f"GeoText checkpoint not found: {path}")
    return _runtime(str(path.resolve()), path.stat().st_mtime, None if tokenizer is None else str(tokenizer),
                    resolve_device(device), fp16,
                    json.dumps(config, sort_keys=True) if isinstance(config, dict) else config, trust_checkpoint)


class GeoTextEncoder(DualEncoder):
    """ITC embeddings: ``normalize(vision_proj(mean token))`` and ``normalize(text_proj([CLS]))``, 256-d."""

    def __init__(self, runtime: GeoTextRuntime, image_batch_size: int = 32, text_batch_size: int = 128) -> None:
        self.runtime = runtime
        self.id = runtime.id
        self.dim = runtime.config.embed_dim
        self.image_batch_size = image_batch_size
        self.text_batch_size = text_batch_size

    def _batched(self, items: Sequence, size: int, features) -> np.ndarray:
        with self.runtime.torch.inference_mode():
            out = [features(items[start:start + size]).float().cpu().numpy() for start in range(0, len(items), size)]
        return np.concatenate(out) if out else np.zeros((0, self.dim), np.float32)

    def encode_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        rt = self.runtime
        return self._batched(images, self.image_batch_size, lambda b: rt.model.image_feat(rt.model.embed_image(rt.pixels(b))))

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        rt = self.runtime
        return self._batched(texts, self.text_batch_size, lambda b: rt.model.text_feat(rt.model.embed_text(*rt.tokenize(b))))

    def rescorer(self, batch_size: int = 64, token_cache: int = 512) -> GeoTextRescorer:
        """The ITM rescorer on the same loaded weights."""
        return GeoTextRescorer(self.runtime, batch_size, token_cache)


class GeoTextRescorer(Rescorer):
    """ITM "match" logits of one query against candidate images, in batches of ``batch_size``.

    Queries of one gallery share many candidates, so the image tokens of the last ``token_cache``
    distinct images (keyed by a hash of their pixels) stay on the device; 0 turns the cache off.
    """

    def __init__(self, runtime: GeoTextRuntime, batch_size: int = 64, token_cache: int = 512) -> None:
        self.runtime = runtime
        self.id = f"geotext-itm:{runtime.weights}"
        self.batch_size = batch_size
        self.token_cache = token_cache
        self._cache: OrderedDict[str, Any] = OrderedDict()

    @staticmethod
    def _key(image: Image.Image) -> str:
        digest = hashlib.blake2b(image.tobytes(), digest_size=16)
        digest.update(f"{image.mode}:{image.size}".encode())
        return digest.hexdigest()

    def _embed(self, images: Sequence[Image.Image]):
        rt = self.runtime
        parts = [rt.model.embed_image(rt.pixels(images[s:s + self.batch_size]))
                 for s in range(0, len(images), self.batch_size)]
        return rt.torch.cat(parts)

    def image_tokens(self, images: Sequence[Image.Image]):
        """(n, 1 + grid**2, width) tokens on the device (n >= 1), from the cache where possible."""
        rt = self.runtime
        with rt.torch.inference_mode():
            if self.token_cache <= 0:
                return self._embed(images)
            keys = [self._key(image) for image in images]
            first = dict(zip(reversed(keys), reversed(images)))      # each key's first image
            missing = [key for key in dict.fromkeys(keys) if key not in self._cache]
            if missing:   # clones, not views: the batch tensor can go
                self._cache.update((key, t.clone()) for key, t in zip(missing, self._embed([first[k] for k in missing])))
            tokens = rt.torch.stack([self._cache[key] for key in keys])
            for key in dict.fromkeys(keys):
                self._cache.move_to_end(key)
            while len(self._cache) > self.token_cache:
                self._cache.popitem(last=False)
            return tokens

    def rescore(self, query: str, images: Sequence[Image.Image]) -> np.ndarray:
        rt = self.runtime
        if not images:
            return np.zeros(0, np.float32)
        tokens = self.image_tokens(images)
        with rt.torch.inference_mode():
            ids, mask = rt.tokenize([query])
            text = rt.model.embed_text(ids, mask)
            scores = []
            for start in range(0, len(tokens), self.batch_size):
                chunk = tokens[start:start + self.batch_size]
                n = len(chunk)
                logits = rt.model.itm_logits(text.expand(n, -1, -1), mask.expand(n, -1), chunk)
                scores.append(logits[:, 1].float().cpu())
        return rt.torch.cat(scores).numpy()


class _RuntimeOptions(Options):
    """The loaded model's options, shared by ``geotext`` and ``geotext-itm`` (``GeoTextRuntime``)."""

    tokenizer: str | None = None         # BERT tokenizer folder or hub id (default bert-base-uncased)
    device: str | None = None
    fp16: bool | None = None             # default: on for CUDA
    config: str | dict | None = None     # official | tiny | a JSON path or table (default: the checkpoint's)
    trust_checkpoint: bool = False


class GeoTextOptions(_RuntimeOptions):
    """Options of ``geotext:<checkpoint>``."""

    image_batch_size: int = Field(32, ge=1)
    text_batch_size: int = Field(128, ge=1)


class GeoTextRescorerOptions(_RuntimeOptions):
    """Options of ``geotext-itm:<checkpoint>``."""

    batch_size: int = Field(64, ge=1)    # candidates through the fusion layers at once
    token_cache: int = Field(512, ge=0)  # images whose tokens stay on the device (0: off)


@ENCODERS.register("geotext", "GeoText-1652 baseline (Swin-B + BERT, ITC): geotext:<checkpoint .pth>",
                   options=GeoTextOptions, argument="checkpoint", required=True)
def geotext_encoder(checkpoint: str, image_batch_size: int = 32, text_batch_size: int = 128,
                    **runtime: Any) -> GeoTextEncoder:
    """The ITC dual encoder; ``runtime``: tokenizer, device, fp16, config, trust_checkpoint (``GeoTextOptions``)."""
    return GeoTextEncoder(shared_runtime(checkpoint, **runtime), image_batch_size, text_batch_size)


@RESCORERS.register("geotext-itm", "GeoText-1652 ITM head (match logit of the fusion layers): geotext-itm:<checkpoint .pth>",
                    options=GeoTextRescorerOptions, argument="checkpoint", required=True)
def geotext_rescorer(checkpoint: str, batch_size: int = 64, token_cache: int = 512, **runtime: Any) -> GeoTextRescorer:
    """The ITM rescorer (``GeoTextRescorerOptions``); shares the loaded model with ``geotext`` on the same file."""
    return GeoTextRescorer(shared_runtime(checkpoint, **runtime), batch_size, token_cache)
