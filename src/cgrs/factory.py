"""Components from a ``PipelineConfig``: the one place backends are built, and checked before any work.

``validate_config`` checks every backend spec and its options (encoder, rescorer, index, captioner,
text encoder) against the backends' option models without loading a model, so a misspelt
or ill-typed option stops a command with one line, before any image is read or any store written.
The pipeline, the executors and the Ray workers build what they need here (a worker builds one model,
never a whole pipeline; a caption worker for ``retrieval`` over a ``lite`` stage 1 builds that encoder,
the one model caption transfer runs).

Example:
    >>> from cgrs.pipeline.config import PipelineConfig
    >>> cfg = PipelineConfig(index="faiss-ivf", index_options={"nprobe": "8"})
    >>> validate_config(cfg)
    >>> build_index(cfg).nprobe
    8
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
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

# Captioner backends that embed images with a dual encoder, and the encoder backend whose model they can
# take from stage 1 (``build_captioner``): ``retrieval`` runs the reference set's ``lite`` model.
ENCODER_SHARING = {"retrieval": "lite"}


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


def _build(cfg: PipelineConfig, field: str, objects: Mapping[str, Any] | None = None) -> Any:
    for registry, name, spec, options, source in _roles(cfg, resolve_prompt=field == "captioner"):
        if name == field:
            return registry.create(spec, source, objects=objects, **options)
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


def shares_stage1_encoder(cfg: PipelineConfig) -> bool:
    """Whether the captioner of ``cfg`` is offered the stage-1 encoder (``ENCODER_SHARING``: ``retrieval``
    over a ``lite`` stage 1, whatever its folder or options)."""
    from .captioners import CAPTIONERS
    from .encoders import ENCODERS

    wanted = ENCODER_SHARING.get(CAPTIONERS.split(cfg.captioner)[0])
    return wanted is not None and ENCODERS.split(cfg.encoder)[0] == wanted


def build_captioner(cfg: PipelineConfig, embedding_lookup: EmbeddingLookup | None = None,
                    stage1_encoder: Callable[[], DualEncoder] | None = None) -> Captioner:
    """The captioner (``captioner``, ``captioner_options``, the resolved ``prompt``).

    A captioner that embeds images itself (``retrieval``) over a stage 1 of the same backend (``lite``) is
    handed the stage-1 encoder, which it uses when it is the same model (the reference set's weights; see
    ``RetrievalCaptioner``): then the captioner's encoder id is stage 1's, whatever ``encoder_options``
    force (``precision``, ``device``), so the stage-1 embeddings in the store are found instead of
    the gallery being encoded a second time, and no second model loads.

    Args:
        cfg: the pipeline configuration.
        embedding_lookup: the stored image embeddings a captioner working from a dual encoder's
            embeddings may reuse (``Captioner.use_embedding_lookup``); None in a worker.
        stage1_encoder: returns the stage-1 encoder already built (or to build) in this process (the
            pipeline's); called only when the captioner is offered it. None (a worker): built here from
            ``cfg`` (``build_encoder``), so a worker's captioner has the driver's encoder settings.
    Returns:
        the captioner (models load on its first batch where the backend allows).
    """
    objects = None
    if shares_stage1_encoder(cfg):
        objects = {"stage1_encoder": stage1_encoder() if stage1_encoder is not None else build_encoder(cfg)}
    captioner = _build(cfg, "captioner", objects)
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


__all__ = ["ENCODER_SHARING", "build_captioner", "build_encoder", "build_index", "build_rescorer", "build_text_encoder",
           "config_sources", "open_caption_store", "open_embedding_store", "option_sources", "shares_stage1_encoder",
           "validate_config"]
