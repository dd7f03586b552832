"""Components from a ``PipelineConfig``: the one place backends are built, and checked before any work.

``validate_config`` checks every backend spec and its options (encoder, rescorer, index, captioner,
text encoder) against the backends' option models without loading a model, so a misspelt
or ill-typed option stops a command with one line, before any image is read or any store written.
The pipeline, the executors and the Ray workers build what they need here (a worker builds one model,
never a whole pipeline).

Example:
    >>> from cgrs.pipeline.config import PipelineConfig
    >>> cfg = PipelineConfig(index="faiss-ivf", index_options={"nprobe": "8"})
    >>> validate_config(cfg)
    >>> build_index(cfg).nprobe
    8
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from .registry import Registry

if TYPE_CHECKING:  # the pipeline package imports this module
    from .captioners import Captioner, CaptionStore
    from .captioners.base import EmbeddingLookup
    from .encoders import DualEncoder, Rescorer
    from .index import EmbeddingStore, VectorIndex
    from .pipeline.config import PipelineConfig
    from .text import SentenceEncoder

PYTHON = "Python"


def config_sources(cfg: PipelineConfig) -> dict[str, str]:
    """Where each field (``"encoder"``) and option (``"captioner_options.k"``) of ``cfg`` came from, as
    ``PipelineConfig.load`` recorded it ("config file X", "flag"); empty for a config built in Python."""
    private = getattr(cfg, "__pydantic_private__", None) or {}
    return dict(private.get("_sources") or {})


def option_sources(cfg: PipelineConfig, field: str, options: Mapping[str, Any],
                   injected: Mapping[str, str] | None = None) -> dict[str, str]:
    """The ``source`` mapping ``Registry.validate`` takes for the role ``field`` ("encoder"): "*" for the
    spec, one label per option (``injected``: labels of options the pipeline added, e.g. ``device``)."""
    injected = injected or {}
    recorded = config_sources(cfg)
    table = recorded.get(f"{field}_options", PYTHON)
    out = {"*": recorded.get(field, PYTHON)}
    for key in options:
        out[key] = recorded.get(f"{field}_options.{key}") or injected.get(key) or table
    return out


def _with_device(cfg: PipelineConfig, options: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
    values = dict(options)
    injected: dict[str, str] = {}
    if cfg.device and "device" not in values:
        values["device"] = cfg.device
        injected["device"] = config_sources(cfg).get("device", PYTHON)
    return values, injected


def _roles(cfg: PipelineConfig, resolve_prompt: bool = False) -> list[tuple[Registry, str, str, dict[str, Any], dict[str, str]]]:
    """(registry, config field, spec, options as the factory gets them, sources) for every configured role."""
    from .captioners import CAPTIONERS
    from .encoders import ENCODERS, RESCORERS
    from .index import INDEXES
    from .text import TEXT_ENCODERS

    roles = []
    options, injected = _with_device(cfg, cfg.encoder_options)
    roles.append((ENCODERS, "encoder", cfg.encoder, options, option_sources(cfg, "encoder", options, injected)))
    if cfg.rescorer:
        options, injected = _with_device(cfg, cfg.rescorer_options)
        roles.append((RESCORERS, "rescorer", cfg.rescorer, options, option_sources(cfg, "rescorer", options, injected)))
    options = dict(cfg.index_options)
    roles.append((INDEXES, "index", cfg.index, options, option_sources(cfg, "index", options, {})))
    options, injected = dict(cfg.captioner_options), {}
    if cfg.prompt is not None and "prompt" not in options:
        if resolve_prompt:
            from .captioners import resolve_prompt as read_prompt

            options["prompt"] = read_prompt(cfg.prompt)
        else:
            options["prompt"] = cfg.prompt
        injected["prompt"] = config_sources(cfg).get("prompt", PYTHON)
    roles.append((CAPTIONERS, "captioner", cfg.captioner, options, option_sources(cfg, "captioner", options, injected)))
    options, injected = _with_device(cfg, cfg.text_encoder_options)
    roles.append((TEXT_ENCODERS, "text_encoder", cfg.text_encoder, options,
                  option_sources(cfg, "text_encoder", options, injected)))
    return roles


def validate_config(cfg: PipelineConfig) -> None:
    """Check every backend spec of ``cfg`` and its options; loads no model, reads no image. (The executor is
    checked by ``cgrs.executors.validate_executor``: the executors import this module, not the reverse;
    ``Pipeline`` calls both.)

    Args:
        cfg: the pipeline configuration.
    Raises:
        UnknownBackendError or DataError: one line naming the backend, the option, what is allowed and
        where the value came from (a flag, the config file, Python).
    Example:
        >>> from cgrs.pipeline.config import PipelineConfig
        >>> validate_config(PipelineConfig(captioner_options={"rule": "nope"}))
        Traceback (most recent call last):
        ...
        cgrs.errors.DataError: captioner 'retrieval' option rule: expected one of 'consensus', 'vote', 'cross', got 'nope' (from Python)
    """
    for registry, _field, spec, options, source in _roles(cfg):
        registry.validate(spec, options, source)


def _build(cfg: PipelineConfig, field: str) -> Any:
    for registry, name, spec, options, source in _roles(cfg, resolve_prompt=field == "captioner"):
        if name == field:
            return registry.create(spec, source, **options)
    return None


def build_encoder(cfg: PipelineConfig) -> DualEncoder:
    """The stage-1 dual encoder (``encoder``, ``encoder_options``; ``device`` unless the options set it).

    Example:
        >>> build_encoder(PipelineConfig(device="cpu")).id  # doctest: +SKIP
        'lite:default@...'
    """
    return _build(cfg, "encoder")


def build_rescorer(cfg: PipelineConfig) -> Rescorer | None:
    """The optional rescorer (``rescorer``, ``rescorer_options``); None when none is configured."""
    return _build(cfg, "rescorer") if cfg.rescorer else None


def build_index(cfg: PipelineConfig) -> VectorIndex:
    """An empty stage-1 index (``index``, ``index_options``); ``build`` it with the gallery's vectors."""
    return _build(cfg, "index")


def build_captioner(cfg: PipelineConfig, embedding_lookup: EmbeddingLookup | None = None) -> Captioner:
    """The captioner (``captioner``, ``captioner_options``, the resolved ``prompt``).

    Args:
        cfg: the pipeline configuration.
        embedding_lookup: the stored image embeddings a captioner working from a dual encoder's
            embeddings may reuse (``Captioner.use_embedding_lookup``); None in a worker.
    Returns:
        the captioner (models load on its first batch where the backend allows).
    """
    captioner = _build(cfg, "captioner")
    if embedding_lookup is not None:
        captioner.use_embedding_lookup(embedding_lookup)
    return captioner


def build_text_encoder(cfg: PipelineConfig) -> SentenceEncoder:
    """The sentence encoder of stage 2 (``text_encoder``, ``text_encoder_options``, ``device``)."""
    return _build(cfg, "text_encoder")


def open_caption_store(cfg: PipelineConfig) -> CaptionStore:
    """The SQLite caption store under ``cfg.cache_dir``."""
    from .captioners import CaptionStore

    return CaptionStore(cfg.caption_db)


def open_embedding_store(cfg: PipelineConfig, encoder_id: str) -> EmbeddingStore:
    """The embedding store of the encoder ``encoder_id`` under ``cfg.cache_dir``."""
    from .index import EmbeddingStore

    return EmbeddingStore(cfg.embedding_dir, encoder_id)


__all__ = ["build_captioner", "build_encoder", "build_index", "build_rescorer", "build_text_encoder", "config_sources",
           "open_caption_store", "open_embedding_store", "option_sources", "validate_config"]
