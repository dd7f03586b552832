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
    from .encoders import DualEncoder, Rescorer
    from .index import EmbeddingStore, VectorIndex
    from .pipeline.config import PipelineConfig
    from .text import SentenceEncoder

# Captioner backends that embed images with a dual encoder, and the encoder backend whose model they can
# take from stage 1 (``build_captioner``): ``retrieval`` runs the reference set's ``lite`` model.
ENCODER_SHARING = {"retrieval": "lite"}


def _roles(cfg: PipelineConfig) -> list[tuple[Registry, str, str, dict[str, Any]]]:
    """(registry, config field, spec, options) for every configured role."""
    from .captioners import CAPTIONERS
    from .encoders import ENCODERS, RESCORERS
    from .index import INDEXES
    from .text import TEXT_ENCODERS

    roles = [(ENCODERS, "encoder", cfg.encoder, cfg.encoder_options)]
    if cfg.rescorer:
        roles.append((RESCORERS, "rescorer", cfg.rescorer, cfg.rescorer_options))
    return roles + [(INDEXES, "index", cfg.index, cfg.index_options),
                    (CAPTIONERS, "captioner", cfg.captioner, cfg.captioner_options),
                    (TEXT_ENCODERS, "text_encoder", cfg.text_encoder, cfg.text_encoder_options)]


def _context(cfg: PipelineConfig, field: str, build: bool) -> dict[str, Any]:
    """The pipeline-wide values a backend gets where its options declare them."""
    context: dict[str, Any] = {"device": cfg.device, "cache_dir": cfg.cache_dir}
    if field == "captioner" and cfg.prompt is not None:
        from .captioners import resolve_prompt

        context["prompt"] = resolve_prompt(cfg.prompt) if build else cfg.prompt
    return context


def validate_config(cfg: PipelineConfig, source: str | None = None) -> None:
    """Check every backend spec of ``cfg`` and its options; loads no model, reads no image. (The executor is
    checked by ``cgrs.executors.validate_executor``: the executors import this module, not the reverse.)

    Args:
        cfg: the pipeline configuration.
        source: where its values came from, for the message ("config file cgrs.toml").
    Raises:
        UnknownBackendError or DataError: one line naming the backend, the option, what is allowed and
        where the value came from.
    Example:
        >>> from cgrs.pipeline.config import PipelineConfig
        >>> validate_config(PipelineConfig(captioner_options={"rule": "nope"}))
        Traceback (most recent call last):
        ...
        cgrs.errors.DataError: captioner 'retrieval' option rule: expected one of 'consensus', 'vote', 'cross', got 'nope'
    """
    for registry, field, spec, options in _roles(cfg):
        registry.validate(spec, options, source, _context(cfg, field, build=False))


def _build(cfg: PipelineConfig, field: str, objects: Mapping[str, Any] | None = None) -> Any:
    for registry, name, spec, options in _roles(cfg):
        if name == field:
            return registry.create(spec, context=_context(cfg, field, build=True), objects=objects, **options)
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


def build_captioner(cfg: PipelineConfig, stage1_encoder: Callable[[], DualEncoder] | None = None) -> Captioner:
    """The captioner (``captioner``, ``captioner_options``, the resolved ``prompt``).

    A captioner that embeds images itself (``retrieval``) over a stage 1 of the same backend (``lite``) is
    handed the stage-1 encoder, which it uses when it is the same model (the reference set's weights; see
    ``RetrievalCaptioner``): then the captioner's encoder id is stage 1's, whatever ``encoder_options``
    force (``precision``, ``device``), so the stage-1 embeddings in the store are found instead of
    the gallery being encoded a second time, and no second model loads.

    Args:
        cfg: the pipeline configuration.
        stage1_encoder: returns the stage-1 encoder already built (or to build) in this process (the
            pipeline's); called only when the captioner is offered it. None (a worker): built here from
            ``cfg`` (``build_encoder``), so a worker's captioner has the driver's encoder settings.
    Returns:
        the captioner (models load on its first batch where the backend allows).
    """
    objects = None
    if shares_stage1_encoder(cfg):
        objects = {"stage1_encoder": stage1_encoder() if stage1_encoder is not None else build_encoder(cfg)}
    return _build(cfg, "captioner", objects)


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
           "open_caption_store", "open_embedding_store", "shares_stage1_encoder", "validate_config"]
