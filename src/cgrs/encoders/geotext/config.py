"""Typed configuration of the GeoText-1652 baseline (X-VLM style Swin-B + BERT with fusion layers).

``GeoTextConfig.official()`` is the published model: ``Method/configs/re_bbox.yaml`` with
``config_swinB_384.json`` and ``config_bert.json`` of the GeoText-1652 code. ``tiny()`` is the same
architecture at toy width, for tests and CPU smoke runs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Any

# The CLIP statistics the official eval normalises with (Method/dataset/__init__.py, create_dataset).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclass
class SwinConfig:
    """The Swin image encoder; its output is ``1 + grid**2`` tokens of ``width`` (mean token first)."""

    image_res: int = 384
    patch_size: int = 4
    embed_dim: int = 128
    depths: tuple[int, ...] = (2, 2, 18, 2)
    num_heads: tuple[int, ...] = (4, 8, 16, 32)
    window_size: int = 12
    mlp_ratio: float = 4.0
    drop_path_rate: float = 0.1

    def __post_init__(self) -> None:
        self.depths = tuple(int(d) for d in self.depths)
        self.num_heads = tuple(int(h) for h in self.num_heads)
        if len(self.depths) != len(self.num_heads):
            raise ValueError(f"swin: {len(self.depths)} stage depths but {len(self.num_heads)} head counts")
        side = self.image_res // self.patch_size
        if self.image_res % self.patch_size or side % (2 ** (len(self.depths) - 1)):
            raise ValueError(f"swin: image_res {self.image_res} does not divide into patches of {self.patch_size} "
                             f"and {len(self.depths) - 1} 2x merges")

    @property
    def width(self) -> int:
        """Channels of the last stage (1024 for Swin-B)."""
        return self.embed_dim * 2 ** (len(self.depths) - 1)

    @property
    def grid(self) -> int:
        """Side of the last stage's token grid (12 at 384 px)."""
        return self.image_res // self.patch_size // 2 ** (len(self.depths) - 1)


@dataclass
class TextConfig:
    """BERT-base; layers ``fusion_layer..`` add cross-attention to the image tokens."""

    vocab_size: int = 30522
    hidden_size: int = 768
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    intermediate_size: int = 3072
    max_position_embeddings: int = 512
    type_vocab_size: int = 2
    layer_norm_eps: float = 1e-12
    hidden_dropout_prob: float = 0.1
    attention_probs_dropout_prob: float = 0.1
    pad_token_id: int = 0
    fusion_layer: int = 6

    def __post_init__(self) -> None:
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(f"text: hidden size {self.hidden_size} is not a multiple of {self.num_attention_heads} heads")
        if not 0 <= self.fusion_layer <= self.num_hidden_layers:
            raise ValueError(f"text: fusion_layer {self.fusion_layer} outside 0..{self.num_hidden_layers}")


@dataclass
class GeoTextConfig:
    """The whole model plus the eval-time knobs of the official config (``re_bbox.yaml``)."""

    vision: SwinConfig = field(default_factory=SwinConfig)
    text: TextConfig = field(default_factory=TextConfig)
    embed_dim: int = 256          # ITC projection size
    temp: float = 0.07            # initial ITC temperature (a learned parameter)
    k_test: int = 256             # candidates the official eval rescores with ITM
    max_tokens: int = 50          # tokenizer max_length (eval pads to it)
    max_words: int = 50           # pre_caption word limit at eval
    max_words_train: int = 30     # pre_caption word limit in the training dataset
    image_mean: tuple[float, ...] = CLIP_MEAN
    image_std: tuple[float, ...] = CLIP_STD
    # The official spatial head passes its 6 outputs through a sigmoid before the cross-entropy.
    spatial_sigmoid: bool = True

    @property
    def image_res(self) -> int:
        return self.vision.image_res

    @classmethod
    def official(cls) -> GeoTextConfig:
        return cls()

    @classmethod
    def tiny(cls, vocab_size: int = 30522, image_res: int = 32, dropout: float = 0.0) -> GeoTextConfig:
        """A few-thousand-parameter body (plus the vocab embedding) with every official part present."""
        return cls(
            vision=SwinConfig(image_res=image_res, patch_size=4, embed_dim=16, depths=(2, 2), num_heads=(1, 2),
                              window_size=4, drop_path_rate=dropout),
            text=TextConfig(vocab_size=vocab_size, hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                            intermediate_size=64, max_position_embeddings=64, hidden_dropout_prob=dropout,
                            attention_probs_dropout_prob=dropout, fusion_layer=1),
            embed_dim=16, k_test=8, max_tokens=32,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types only (tuples as lists), so a checkpoint carrying it loads with ``weights_only=True``."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GeoTextConfig:
        def pick(kind, values: dict[str, Any]):
            unknown = sorted(set(values) - {f.name for f in fields(kind)})
            if unknown:
                raise ValueError(f"unknown {kind.__name__} fields: {', '.join(unknown)}")
            return kind(**values)

        data = {**data, "vision": pick(SwinConfig, data.get("vision", {})), "text": pick(TextConfig, data.get("text", {}))}
        data.update({key: tuple(data[key]) for key in ("image_mean", "image_std") if key in data})
        return pick(cls, data)
