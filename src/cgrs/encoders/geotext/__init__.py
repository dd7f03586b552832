"""The GeoText-1652 baseline (X-VLM style: Swin-B 384 + BERT-base with 6 fusion layers).

Registered backends: ``geotext:<checkpoint>`` (stage-1 ITC dual encoder, ``ENCODERS``) and
``geotext-itm:<checkpoint>`` (ITM rescorer, ``RESCORERS``). The model is our own implementation
whose state-dict layout is the official one, so ``geotext_official_checkpoint.pth`` loads strictly.
Importing the package registers the backends without importing torch; the rest loads on use.
"""

from importlib import import_module
from typing import Any

from .config import CLIP_MEAN, CLIP_STD, GeoTextConfig, SwinConfig, TextConfig
from .encoder import GeoTextEncoder, GeoTextRescorer, GeoTextRuntime, geotext_encoder, geotext_rescorer

_LAZY = {
    "Checkpoint": "checkpoint", "load_checkpoint": "checkpoint", "load_into": "checkpoint",
    "save_checkpoint": "checkpoint", "GeoTextModel": "model", "ImageTransform": "preprocess",
    "RandomAugment": "preprocess", "pre_caption": "preprocess",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["CLIP_MEAN", "CLIP_STD", "GeoTextConfig", "GeoTextEncoder", "GeoTextRescorer", "GeoTextRuntime",
           "SwinConfig", "TextConfig", "geotext_encoder", "geotext_rescorer", *_LAZY]
