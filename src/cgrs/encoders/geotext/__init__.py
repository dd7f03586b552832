"""The GeoText-1652 baseline (X-VLM style: Swin-B 384 + BERT-base with 6 fusion layers).

Registered backends: ``geotext:<checkpoint>`` (stage-1 ITC dual encoder, ``ENCODERS``) and
``geotext-itm:<checkpoint>`` (ITM rescorer, ``RESCORERS``). The model is our own implementation
whose state-dict layout is the official one, so ``geotext_official_checkpoint.pth`` loads strictly.
Importing the package registers the backends without importing torch; the model, checkpoint and
preprocessing modules (``.model``, ``.checkpoint``, ``.preprocess``) load on use.
"""

from .config import CLIP_MEAN, CLIP_STD, GeoTextConfig, SwinConfig, TextConfig
from .encoder import GeoTextEncoder, GeoTextRescorer, GeoTextRuntime, geotext_encoder, geotext_rescorer

__all__ = ["CLIP_MEAN", "CLIP_STD", "GeoTextConfig", "GeoTextEncoder", "GeoTextRescorer", "GeoTextRuntime",
           "SwinConfig", "TextConfig", "geotext_encoder", "geotext_rescorer"]
