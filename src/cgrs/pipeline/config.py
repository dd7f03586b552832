"""Typed pipeline configuration; a TOML file provides values, command-line flags override them."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ..errors import DataError
from ..io import default_cache_dir, load_toml


def check_device(value: str) -> str:
    """``value`` if torch can run on it here, else a PydanticCustomError saying what can.

    Accepted: ``cpu``, ``cuda`` / ``cuda:<n>`` (a CUDA build of torch that sees that GPU), ``mps``.
    """
    from pydantic_core import PydanticCustomError

    device = value.strip().lower()
    kind, _, number = device.partition(":")
    if kind not in ("cpu", "cuda", "mps") or (number and (kind != "cuda" or not number.isdigit())):
        raise PydanticCustomError("device", f"{value!r} is not a device cgrs runs on: use cpu, cuda, cuda:<n> or mps")
    if kind == "cpu":
        return device
    import torch

    if kind == "mps":
        if not torch.backends.mps.is_available():
            raise PydanticCustomError("device", "'mps' is not available in this torch or on this machine; use cpu")
        return device
    if not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else "a CUDA build that sees no GPU"
        raise PydanticCustomError("device", f"{value!r}: this torch ({torch.__version__}) is {build}; use cpu")
    if number and int(number) >= torch.cuda.device_count():
        raise PydanticCustomError("device", f"{value!r}: torch sees {torch.cuda.device_count()} GPU(s) "
                                            f"(cuda:0..cuda:{torch.cuda.device_count() - 1})")
    return device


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
    alpha: float | None = Field(None, ge=0.0, le=1.0, description="weight of the coarse score in the fusion; "
                                "None: the calibrated value of the (encoder, captioner, sentence encoder) triple, "
                                "else the paper's 0.3 (cgrs.fusion.calibration.resolve_fusion)")
    normalization: Literal["none", "minmax", "zscore", "auto"] = Field(
        "auto", description="coarse-score normalisation within each candidate list; auto = none for cosines, minmax for rescorer logits")
    caption_pooling: Literal["whole", "max"] = Field(
        "whole", description="whole: one embedding per caption; max: best line of a multi-line caption")
    cache_dir: Path = Field(default_factory=default_cache_dir,
                            description="embedding store and caption store live here (default_cache_dir())")
    device: str | None = Field(None, description="cpu | cuda | cuda:<n> | mps; None: cpu for lite and minilm, else cuda when available")
    image_batch_size: int = Field(32, ge=1)
    workers: int = Field(2, ge=0, description="threads decoding images")
    executor: str = Field("local", description="local | ray (for index and caption)")
    executor_options: dict[str, Any] = Field(default_factory=dict)
    calibration: Path | None = Field(None, description="calibration file to take the default alpha from "
                                     "(default: the cache folder's, then the captioner's shipped one)")

    @field_validator("device")
    @classmethod
    def _device(cls, value: str | None) -> str | None:
        return None if value is None else check_device(value)

    @field_validator("cache_dir", "calibration", mode="before")
    @classmethod
    def _expand(cls, value: Any) -> Any:
        if not isinstance(value, (str, Path)):
            return value
        try:
            return Path(value).expanduser()
        except RuntimeError as exc:  # "~nouser/x"
            raise ValueError(f"cannot expand {str(value)!r}: {exc}") from None

    @property
    def caption_db(self) -> Path:
        return self.cache_dir / "captions.sqlite"

    @property
    def embedding_dir(self) -> Path:
        return self.cache_dir / "embeddings"

    @classmethod
    def load(cls, path: str | Path | None = None, base: PipelineConfig | None = None, source: str = "flags",
             **overrides: Any) -> PipelineConfig:
        """A validated config: ``base``'s values (or a TOML file's: top level and a ``[pipeline]`` table,
        merged; relative paths resolved against the file's folder), then ``overrides`` that are not None
        (an options table key by key). Every backend and option is checked (``validate_config``); an error
        is one ``DataError`` line naming the file or ``source`` (the values that brought it)."""
        values = base.model_dump(exclude_unset=True) if base is not None else {}
        if path is not None:
            values = _file_values(Path(path))
        overrides = {k: v for k, v in overrides.items() if v is not None}
        merged = {**values, **{k: ({**values[k], **v} if isinstance(v, dict) and isinstance(values.get(k), dict) else v)
                               for k, v in overrides.items()}}
        if path is None or not overrides:
            return _checked(cls, merged, f"config file {path}" if path is not None else source)
        try:
            return _checked(cls, merged, f"config file {path}")
        except DataError:
            _checked(cls, overrides, source)  # the flags alone wrong: they are named
            raise


def _checked(cls: type[PipelineConfig], values: dict[str, Any], source: str) -> PipelineConfig:
    from ..executors import validate_executor
    from ..factory import validate_config

    try:
        config = cls(**values)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise DataError(f"{source}: {problems}") from None
    validate_config(config, source)
    validate_executor(config, source)
    return config


PATH_FIELDS = ("cache_dir", "calibration")


def _file_values(path: Path) -> dict[str, Any]:
    """The pipeline values of a TOML file: its top level and its ``[pipeline]`` table (a key in both is an
    error); relative ``cache_dir``, ``calibration`` and ``prompt = "@file"`` resolve against the file's folder."""
    data = load_toml(path)
    table = data.pop("pipeline", {})
    if not isinstance(table, dict):
        raise DataError(f"config file {path}: 'pipeline' must be a table ([pipeline]), got {table!r}")
    twice = sorted(set(data) & set(table))
    if twice:
        raise DataError(f"config file {path}: {twice[0]!r} is set both at top level and in [pipeline]; keep one")
    values = {**data, **table}
    folder = path.resolve().parent
    for key in PATH_FIELDS:
        if isinstance(values.get(key), str) and not values[key].startswith("~") and not Path(values[key]).is_absolute():
            values[key] = str(folder / values[key])
    prompt = values.get("prompt")
    if isinstance(prompt, str) and prompt.startswith("@") and not Path(prompt[1:]).expanduser().is_absolute():
        values["prompt"] = "@" + str(folder / prompt[1:])
    return values
