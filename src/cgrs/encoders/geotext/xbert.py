"""The X-VLM text encoder: BERT whose layers from ``fusion_layer`` on add cross-attention to image tokens.

Parameter names are BERT's (``embeddings.word_embeddings``, ``encoder.layer.i.attention.self.query``,
``...crossattention.self.key`` with ``encoder_width`` inputs, ``intermediate.dense``, ``output.dense``)
plus the persistent ``embeddings.position_ids`` buffer, with no pooler: the layout of the official
``text_encoder.*`` keys. Three modes, as the reference:

- ``text``: embeddings and layers ``0..fusion_layer-1`` (the unimodal text tower, used for ITC);
- ``fusion``: layers ``fusion_layer..`` on given text hidden states, cross-attending to the image;
- ``multi_modal``: all layers from token ids.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from .config import TextConfig

MASK_VALUE = -10000.0  # the reference's additive mask for padded positions


def additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, L) 1/0 attention mask -> (B, 1, 1, L) additive mask in ``dtype``."""
    return (1.0 - mask[:, None, None, :].to(dtype)) * MASK_VALUE


class BertEmbeddings(nn.Module):
    def __init__(self, config: TextConfig) -> None:
        super().__init__()
        self.word_embeddings = nn.Embedding(config.vocab_size, config.hidden_size, padding_idx=config.pad_token_id)
        self.position_embeddings = nn.Embedding(config.max_position_embeddings, config.hidden_size)
        self.token_type_embeddings = nn.Embedding(config.type_vocab_size, config.hidden_size)
        self.LayerNorm = nn.LayerNorm(config.hidden_size, eps=config.layer_norm_eps)
        self.dropout = nn.Dropout(config.hidden_dropout_prob)
        self.register_buffer("position_ids", torch.arange(config.max_position_embeddings)[None])

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        length = input_ids.shape[1]
        if length > self.position_ids.shape[1]:
            raise ValueError(f"text of {length} tokens exceeds the {self.position_ids.shape[1]} positions of the model")
        x = (self.word_embeddings(input_ids) + self.token_type_embeddings(torch.zeros_like(input_ids))
             + self.position_embeddings(self.position_ids[:, :length]))
        return self.dropout(self.LayerNorm(x))


class BertSelfAttention(nn.Module):
    def __init__(self, config: TextConfig, kv_width: int) -> None:
        super().__init__()
        self.heads = config.num_attention_heads
        self.query = nn.Linear(config.hidden_size, config.hidden_size)
        self.key = nn.Linear(kv_width, config.hidden_size)
        self.value = nn.Linear(kv_width, config.hidden_size)
        self.dropout_p = config.attention_probs_dropout_prob

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        return x.reshape(b, n, self.heads, c // self.heads).transpose(1, 2)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None, context: torch.Tensor | None = None) -> torch.Tensor:
        source = x if context is None else context
        q, k, v = self._split(self.query(x)), self._split(self.key(source)), self._split(self.value(source))
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                             dropout_p=self.dropout_p if self.training else 0.0)
        b, _, n, _ = out.shape
        return out.transpose(1, 2).reshape(b, n, -1)


class BertOutput(nn.Module):
    """``LayerNorm(dropout(dense(h)) + residual)``: after the attention (``in_dim`` hidden) and the feed-forward."""

    def __init__(self, config: TextConfig, in_dim: int) -> None:
        super().__init__()
        self.dense = nn.Linear(in_dim, config.hidden_size)
        self.LayerNorm = nn.LayerNorm(config.hidden_size, eps=config.layer_norm_eps)
        self.dropout = nn.Dropout(config.hidden_dropout_prob)

    def forward(self, h: torch.Tensor, residual: torch.Tensor) -> torch.Tensor:
        return self.LayerNorm(self.dropout(self.dense(h)) + residual)


class BertAttention(nn.Module):
    def __init__(self, config: TextConfig, kv_width: int) -> None:
        super().__init__()
        self.self = BertSelfAttention(config, kv_width)
        self.output = BertOutput(config, config.hidden_size)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None, context: torch.Tensor | None = None) -> torch.Tensor:
        return self.output(self.self(x, mask, context), x)


class BertLayer(nn.Module):
    def __init__(self, config: TextConfig, index: int, encoder_width: int) -> None:
        super().__init__()
        self.attention = BertAttention(config, config.hidden_size)
        self.has_cross_attention = index >= config.fusion_layer
        if self.has_cross_attention:
            self.crossattention = BertAttention(config, encoder_width)
        self.intermediate = nn.Sequential(OrderedDict(dense=nn.Linear(config.hidden_size, config.intermediate_size),
                                                      act=nn.GELU()))
        self.output = BertOutput(config, config.intermediate_size)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None, image: torch.Tensor | None,
                image_mask: torch.Tensor | None) -> torch.Tensor:
        x = self.attention(x, mask)
        if self.has_cross_attention:
            if image is None:
                raise ValueError("a fusion layer needs image tokens (encoder_hidden_states)")
            x = self.crossattention(x, image_mask, image)
        return self.output(self.intermediate(x), x)


class FusionBert(nn.Module):
    """BERT (no pooler) with cross-attention in layers ``fusion_layer..``; see the module docstring."""

    def __init__(self, config: TextConfig, encoder_width: int) -> None:
        super().__init__()
        self.config = config
        self.embeddings = BertEmbeddings(config)
        # ``encoder.layer.i``, BERT's key layout
        self.encoder = nn.ModuleDict({"layer": nn.ModuleList([BertLayer(config, i, encoder_width)
                                                              for i in range(config.num_hidden_layers)])})
        self.apply(self._init)

    def _init(self, module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def forward(self, input_ids: torch.Tensor | None = None, attention_mask: torch.Tensor | None = None,
                encoder_embeds: torch.Tensor | None = None, encoder_hidden_states: torch.Tensor | None = None,
                encoder_attention_mask: torch.Tensor | None = None, mode: str = "multi_modal") -> torch.Tensor:
        """The last hidden state, (B, L, hidden). ``encoder_embeds`` are text hidden states for ``fusion``."""
        fusion = self.config.fusion_layer
        spans = {"text": (0, fusion), "fusion": (fusion, self.config.num_hidden_layers),
                 "multi_modal": (0, self.config.num_hidden_layers)}
        if mode not in spans:
            raise ValueError(f"mode {mode!r} is not one of {', '.join(spans)}")
        start, stop = spans[mode]
        x = encoder_embeds if encoder_embeds is not None else self.embeddings(input_ids)
        if attention_mask is None:
            attention_mask = torch.ones(x.shape[:2], device=x.device)
        mask = additive_mask(attention_mask, x.dtype)
        image_mask = None
        if encoder_hidden_states is not None:
            if encoder_attention_mask is None:
                encoder_attention_mask = torch.ones(encoder_hidden_states.shape[:2], device=x.device)
            image_mask = additive_mask(encoder_attention_mask, x.dtype)
        for layer in self.encoder.layer[start:stop]:
            x = layer(x, mask, encoder_hidden_states, image_mask)
        return x
