"""Typed pipeline configuration; a TOML file provides values, command-line flags override them."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ..errors import DataError
from ..io import load_toml


class PipelineConfig(BaseModel):
    """Everything that picks a backend or sets a knob of the two stages."""

    model_config = ConfigDict(extra="forbid")

    encoder: str = Field("lite", description="stage-1 dual encoder: lite | hf:<model> | geotext:<checkpoint>")
    encoder_options: dict[str, Any] = Field(default_factory=dict)
    index: str = Field("exact", description="exact | faiss-flat | faiss-hnsw | faiss-ivf")
    index_options: dict[str, Any] = Field(default_factory=dict)
    rescorer: str | None = Field(None, description="optional stage between ITC and captions, e.g. geotext-itm:<checkpoint>")
    rescorer_options: dict[str, Any] = Field(default_factory=dict)
    k_itm: int = Field(256, ge=1, description="candidates rescored by the rescorer (the official k_test)")
    captioner: str = Field("retrieval", description="retrieval | openai:<model> | transformers:<model>")
    captioner_options: dict[str, Any] = Field(default_factory=dict)
    prompt: str | None = Field(None, description="caption prompt text or @file; default: the paper's prompt")
    text_encoder: str = Field("minilm", description="minilm | st:<model> | bert-mean:<model>")
    text_encoder_options: dict[str, Any] = Field(default_factory=dict)
    top_k: int = Field(20, ge=1, le=1000, description="candidates re-ranked with captions (the paper's 20)")
    alpha: float = Field(0.3, ge=0.0, le=1.0, description="weight of the coarse score in the fusion")
    normalization: Literal["none", "minmax", "zscore", "auto"] = Field(
        "auto", description="coarse-score normalisation within each candidate list; auto = none for cosines, minmax for rescorer logits")
    caption_pooling: Literal["whole", "max"] = Field(
        "whole", description="whole: one embedding per caption; max: best line of a multi-line caption")
    cache_dir: Path = Field(Path(".cgrs-cache"), description="embedding store and caption store live here")
    device: str | None = None
    image_batch_size: int = Field(32, ge=1)
    workers: int = Field(2, ge=0, description="threads decoding images")
    executor: str = Field("local", description="local | ray (for index and caption)")
    executor_options: dict[str, Any] = Field(default_factory=dict)

    @field_validator("cache_dir", mode="before")
    @classmethod
    def _expand(cls, value: Any) -> Any:
        return Path(value).expanduser() if isinstance(value, (str, Path)) else value

    @property
    def caption_db(self) -> Path:
        return self.cache_dir / "captions.sqlite"

    @property
    def embedding_dir(self) -> Path:
        return self.cache_dir / "embeddings"

    def resolved_normalization(self) -> str:
        if self.normalization != "auto":
            return self.normalization
        return "minmax" if self.rescorer else "none"

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides: Any) -> PipelineConfig:
        """Values from a TOML file (top level or a ``[pipeline]`` table), then ``overrides`` that are not None."""
        values: dict[str, Any] = {}
        if path is not None:
            data = load_toml(path)
            values = dict(data.get("pipeline", data))
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls(**values)
        except ValidationError as exc:
            where = f"config file {path}" if path else "options"
            problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
            raise DataError(f"{where}: {problems}") from exc
