"""``ray``: embedding and captioning on a Ray cluster (Ray Data ``map_batches`` over an actor pool).

Each actor builds the model once (``cgrs.factory.build_encoder`` / ``build_captioner`` from the
driver's ``PipelineConfig``, sent pickled, exactly as the driver does; never a whole pipeline) and then
maps batches of ``batch_size`` images; GPUs and CPUs per actor are options.
Workers read the images from their paths, so the gallery must be visible at the same path on every
node (a shared file system or the same mount).

**The store hand-off.** Workers never touch the stores. Each finished batch (keys and vectors, or
keys and caption outcomes) streams back to the driver, which commits it at once: captions one
``INSERT OR IGNORE`` each into the SQLite caption store, vectors buffered into embedding-store shards
(flushed every ``shard_rows`` rows or ``flush_s`` seconds). SQLite is safe with one writer on a local
disk and unsafe with many writers over a network file system; results are small (a 256-float vector,
a caption), so sending them to the driver costs little and needs neither a shared writable file
system nor a database server. Restart-safety follows from the stores: a run asks only for what is
not committed, and a batch that Ray retries (a lost worker) or duplicates is dropped on commit (the
caption store's primary key, first write wins; the embedding store skips stored keys).
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import numpy as np
from pydantic import Field, field_validator

from .. import errors
from ..errors import CgrsError, ModelLoadError
from ..registry import Options, validate_options
from .base import EXECUTORS, Executor, Progress

if TYPE_CHECKING:
    from ..captioners import CaptionRunReport
    from ..data.dataset import GalleryImage
    from ..pipeline.config import PipelineConfig

log = logging.getLogger(__name__)

MAX_BLOCKS = 4096   # input blocks of a job; a block is the unit Ray retries and the driver commits


class RayOptions(Options):
    """Options of the ``ray`` executor (``executor_options`` in the config)."""

    ray_address: str | None = None       # "auto", "ray://host:10001", host:port; None: RAY_ADDRESS or a local cluster
    num_actors: int | None = Field(None, ge=1)   # actor pool size; default: GPUs / num_gpus, or the cluster's CPUs
    num_gpus: float = Field(0.0, ge=0)   # GPUs per actor (fractions share a GPU)
    num_cpus: float | None = Field(None, gt=0)   # CPUs per actor; default 1, less on a small cluster (see _plan)
    batch_size: int | None = Field(None, ge=1)   # images per actor call; default image_batch_size / captioner.batch_size
    worker_imports: list[str] = Field(default_factory=list)   # modules that register backends, imported on workers
    runtime_env: dict[str, Any] | None = None                 # passed to ray.init (pip, env_vars, working_dir ...)
    shard_rows: int | None = Field(None, ge=1)   # embedding-store shard size for this run (default: the store's)
    flush_s: float | None = Field(None, gt=0)    # write a shard at least this often (default: the store's, 10 s)

    @field_validator("worker_imports", mode="before")
    @classmethod
    def _comma_list(cls, value: Any) -> Any:
        return [m.strip() for m in value.split(",") if m.strip()] if isinstance(value, str) else value


def _ray():
    try:
        import ray
        import ray.data  # noqa: F401
    except ImportError as exc:  # pragma: no cover - ray is an optional dependency
        raise ModelLoadError(f"the ray executor needs Ray Data: pip install 'cgrs[ray]' ({exc})") from exc
    return ray


def _unwrap(exc: BaseException) -> BaseException | None:
    """The CgrsError (bad image, model that will not load ...) inside a Ray error chain, if any."""
    seen: set[int] = set()
    stack = [exc]
    while stack:
        current = stack.pop()
        if current is None or id(current) in seen:
            continue
        seen.add(id(current))
        if isinstance(current, CgrsError):
            return current
        stack.extend([current.__cause__, current.__context__, getattr(current, "cause", None),
                      *[a for a in getattr(current, "args", ()) if isinstance(a, BaseException)]])
    match = re.search(r"cgrs\.errors\.(\w+): ([^\n]+)", str(exc))  # a remote traceback kept only as text
    cls = _error_class(match.group(1)) if match else None
    return cls(match.group(2).strip()) if cls else None


def _error_class(name: str) -> type[CgrsError] | None:
    cls = getattr(errors, name, None)
    return cls if isinstance(cls, type) and issubclass(cls, CgrsError) else None


# -- worker side ----------------------------------------------------------------------------------------
def _build(role: str, config: PipelineConfig, imports: Sequence[str], threads: int | None) -> tuple[Any, str]:
    """(model, "") for an actor, built once as the driver builds it (``cgrs.factory.build_<role>`` of its config),
    or (None, the error text) to send back with every batch: Ray alone would only say "actor died"."""
    try:
        for module in imports:   # modules that register backends
            importlib.import_module(module)
        if threads:
            import torch

            torch.set_num_threads(threads)
        from .. import factory

        return getattr(factory, f"build_{role}")(config), ""
    except Exception as exc:
        return None, _error_text(exc)


class EmbedWorker:
    """One actor: builds the encoder once, then embeds batches of image paths."""

    def __init__(self, config: PipelineConfig, imports: Sequence[str] = (), threads: int | None = None) -> None:
        self.config = config
        self.encoder, self.fatal = _build("encoder", config, imports, threads)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from ..data.dataset import GalleryImage
        from ..data.loader import load_images

        images = [GalleryImage(str(i), Path(str(p))) for i, p in zip(batch["image_id"], batch["path"])]
        error, vectors = self.fatal, np.zeros((len(images), getattr(self.encoder, "dim", 1)), dtype=np.float32)
        if self.encoder is not None:
            try:
                vectors = np.asarray(self.encoder.encode_images(load_images(images, self.config.workers)), dtype=np.float32)
            except CgrsError as exc:  # a bad image: sent back as data, raised on the driver as the same error
                error = _error_text(exc)
        return {"key": np.asarray(batch["key"]), "vector": vectors,
                "encoder_id": np.asarray([getattr(self.encoder, "id", "")] * len(images)),
                "error": np.asarray([error] * len(images), dtype=object)}


def _error_text(exc: BaseException) -> str:
    name = type(exc).__name__ if isinstance(exc, CgrsError) else "ModelLoadError"
    detail = str(exc) if isinstance(exc, CgrsError) else f"a Ray worker could not build the model: {type(exc).__name__}: {exc}"
    return f"{name}\t{detail}"


def _check_batch(out: dict[str, np.ndarray], errors_in: str, built: str, expected: str, hint: str = "") -> None:
    """On the driver: re-raise the first error a worker sent back (``"<class name>\t<message>"`` in column
    ``errors_in``), or refuse a model (column ``built``) other than the driver's."""
    failed = [e for e in out[errors_in].tolist() if e]
    if failed:
        name, _, message = str(failed[0]).partition("\t")
        raise (_error_class(name) or CgrsError)(message)
    ids = set(out[built].tolist())
    if ids != {expected}:
        raise ModelLoadError(f"Ray workers built {built.removesuffix('_id')} {sorted(ids)} but the driver has {expected!r}{hint}")


class CaptionWorker:
    """One actor: builds the captioner once, then captions batches (one outcome per image, failures too)."""

    def __init__(self, config: PipelineConfig, imports: Sequence[str] = (), threads: int | None = None) -> None:
        # ``retrieval`` over a ``lite`` stage 1: the factory builds that encoder from the driver's
        # config, so the worker's captioner embeds with the driver's settings (precision, device)
        self.captioner, self.fatal = _build("captioner", config, imports, threads)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from ..captioners.base import CaptionJob, CaptionOutcome
        from ..captioners.runner import _run_async

        jobs = [CaptionJob(str(k), str(i), Path(str(p))) for k, i, p in zip(batch["key"], batch["image_id"], batch["path"])]
        captioner = self.captioner
        if captioner is None:   # no outcome (neither text nor error): the driver raises ``fatal``
            outcomes = [CaptionOutcome(j.key) for j in jobs]
        elif captioner.is_async:
            found: list[CaptionOutcome] = []
            asyncio.run(_run_async(captioner, jobs, found.append))
            by_key = {o.key: o for o in found}
            outcomes = [by_key.get(j.key) or CaptionOutcome(j.key, error="no outcome") for j in jobs]
        else:
            try:
                outcomes = captioner.caption_batch(jobs)
            except Exception as exc:  # a failed batch is recorded per image, as the local runner does
                outcomes = [CaptionOutcome(j.key, error=f"{type(exc).__name__}: {exc}") for j in jobs]
        n = len(outcomes)
        return {
            "key": np.asarray([o.key for o in outcomes], dtype=object),
            "text": np.asarray([o.text if o.ok else "" for o in outcomes], dtype=object),
            "ok": np.asarray([o.ok for o in outcomes], dtype=bool),
            "error": np.asarray([o.error or "" for o in outcomes], dtype=object),
            "prompt_tokens": np.asarray([-1 if o.prompt_tokens is None else o.prompt_tokens for o in outcomes], dtype=np.int64),
            "completion_tokens": np.asarray([-1 if o.completion_tokens is None else o.completion_tokens for o in outcomes], dtype=np.int64),
            "captioner": np.asarray([f"{captioner.id}\t{captioner.prompt_hash}" if captioner is not None else ""] * n, dtype=object),
            "fatal": np.asarray([self.fatal] * n, dtype=object),
        }


# -- driver side ----------------------------------------------------------------------------------------
@dataclass
class _Plan:
    actors: int
    num_cpus: float
    num_gpus: float
    batch_size: int
    blocks: int
    threads: int | None


@EXECUTORS.register("ray", "a Ray cluster: Ray Data map_batches over an actor pool, one model load per actor",
                    options=RayOptions, argument=None)
class RayExecutor(Executor):
    """Runs the gallery stages on a Ray cluster (``RayOptions``)."""

    name = "ray"

    def __init__(self, **values: Any) -> None:  # not ``options``: the registry would pass the model positionally
        self.options = validate_options(RayOptions, values, "executor 'ray'")

    # cluster --------------------------------------------------------------------------------------------
    def connect(self):
        """Connect to (or start) the cluster once per process; an existing connection is reused."""
        ray = _ray()
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"ignore_reinit_error": True}
            address = self.options.ray_address or os.environ.get("RAY_ADDRESS")
            if address:
                kwargs["address"] = address
            else:
                kwargs["include_dashboard"] = False
            if self.options.runtime_env:
                kwargs["runtime_env"] = self.options.runtime_env
            try:
                ray.init(**kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ModelLoadError(f"cannot connect to the Ray cluster at {address or 'a new local cluster'}: {exc}") from exc
        context = ray.data.DataContext.get_current()
        context.enable_progress_bars = context.enable_operator_progress_bars = False   # the CLI draws its own bar
        return ray

    def _plan(self, ray, n_items: int, batch_size: int) -> _Plan:
        resources = ray.cluster_resources()
        cpus = float(resources.get("CPU", 1.0))
        gpus = float(resources.get("GPU", 0.0))
        o = self.options
        if o.num_gpus and o.num_gpus > gpus:
            # An autoscaling cluster shows its GPUs only once nodes start: say so, do not refuse.
            log.warning("ray executor: %s GPUs per actor but the cluster shows %g GPUs now; the job waits for "
                        "GPU nodes (an autoscaler) and never starts without them", o.num_gpus, gpus)
        batches = max(1, math.ceil(n_items / batch_size))
        if o.num_actors:
            actors = o.num_actors
        elif o.num_gpus:
            actors = max(1, int(gpus // o.num_gpus))
        else:
            actors = max(1, int(cpus // (o.num_cpus or 1.0)))
        actors = max(1, min(actors, batches))
        num_cpus = o.num_cpus if o.num_cpus is not None else 1.0
        if o.num_cpus is None and actors * num_cpus > cpus - 0.5:
            # Leave half a CPU for Ray Data's own tasks: a pool that takes every CPU can stall the job
            # ("Active & requested resources: 3/2 CPU" on a 2-CPU machine).
            num_cpus = max(0.1, (cpus - 0.5) / actors)
        threads = None if o.num_gpus else max(1, int(round(num_cpus)))
        rows_per_block = max(batch_size, math.ceil(n_items / MAX_BLOCKS / batch_size) * batch_size)
        return _Plan(actors, round(num_cpus, 3), o.num_gpus, batch_size, max(1, math.ceil(n_items / rows_per_block)), threads)

    def _run(self, worker_cls, config: PipelineConfig, rows: list[dict], batch_size: int) -> Iterator[dict[str, np.ndarray]]:
        """Stream the output batches of ``worker_cls`` over ``rows`` as they finish."""
        ray = self.connect()
        plan = self._plan(ray, len(rows), batch_size)
        log.info("ray executor: %d rows, %d blocks, %d actors x (%s CPU, %s GPU), batch %d", len(rows), plan.blocks,
                 plan.actors, plan.num_cpus, plan.num_gpus, plan.batch_size)
        dataset = ray.data.from_items(rows, override_num_blocks=plan.blocks)
        mapped = dataset.map_batches(
            worker_cls, batch_size=plan.batch_size, batch_format="numpy",
            compute=ray.data.ActorPoolStrategy(size=plan.actors),
            fn_constructor_kwargs={"config": config, "imports": list(self.options.worker_imports), "threads": plan.threads},
            num_cpus=plan.num_cpus, **({"num_gpus": plan.num_gpus} if plan.num_gpus else {}))
        try:
            yield from mapped.iter_batches(batch_size=None, batch_format="numpy", prefetch_batches=0)
        except Exception as exc:
            cause = _unwrap(exc)
            if cause is not None:
                raise type(cause)(str(cause)) from exc
            raise

    @staticmethod
    def _config(config: PipelineConfig, **updates: Any) -> PipelineConfig:
        """The driver's config for the workers (pickled by Ray)."""
        return config.model_copy(update={"executor": "local", "executor_options": {}, **updates})

    # stages ---------------------------------------------------------------------------------------------
    def embed(self, config: PipelineConfig, encoder, store, images: Sequence[GalleryImage],
              progress: Progress | None = None) -> int:
        keys = [image.key for image in images]
        todo = store.pending_positions(keys)
        if not todo:
            return 0
        rows = [{"key": keys[i], "image_id": images[i].image_id, "path": str(Path(images[i].path).resolve())} for i in todo]
        batch_size = self.options.batch_size or config.image_batch_size
        expected = store.encoder_id
        seen: set[str] = set()   # a retried or duplicated batch is dropped here (and by the store)
        with store.writer(self.options.shard_rows, self.options.flush_s) as writer:
            for out in self._run(EmbedWorker, self._config(config), rows, batch_size):
                _check_batch(out, "error", "encoder_id", expected, ": is the model folder the same on every node?")
                fresh = [i for i, k in enumerate(out["key"].tolist()) if not (k in seen or seen.add(k))]
                if not fresh:
                    continue
                writer.add([str(out["key"][i]) for i in fresh], out["vector"][fresh])
                if progress:
                    progress(len(fresh))
        return len(todo)

    def caption(self, config: PipelineConfig, captioner, store, images: Sequence[GalleryImage],
                progress: Progress | None = None) -> CaptionRunReport:
        from ..captioners.base import CaptionOutcome
        from ..captioners.runner import CaptionRunReport, commit_outcomes, jobs_for, pending_jobs

        jobs = jobs_for(images)
        todo = pending_jobs(captioner, jobs, store)
        report = CaptionRunReport(requested=len(jobs), cached=len(jobs) - len(todo))
        store.remember_prompt(captioner.prompt_hash, captioner.prompt)
        if not todo:
            return report
        image_id = {j.key: j.image_id for j in todo}
        rows = [{"key": j.key, "image_id": j.image_id, "path": str(Path(j.path).resolve())} for j in todo]
        batch_size = self.options.batch_size or max(1, captioner.batch_size)
        # The driver's resolved prompt travels as text: a prompt @file need not exist on the workers.
        config = self._config(config, prompt=captioner.prompt if config.prompt is not None else None)
        expected = f"{captioner.id}\t{captioner.prompt_hash}"
        seen: set[str] = set()   # a retried or duplicated batch is dropped here (and by the store's key)
        for out in self._run(CaptionWorker, config, rows, batch_size):
            _check_batch(out, "fatal", "captioner", expected)
            for key, text, ok, error, pt, ct in zip(out["key"], out["text"], out["ok"], out["error"],
                                                    out["prompt_tokens"], out["completion_tokens"]):
                key = str(key)
                if key in seen:
                    continue
                seen.add(key)
                outcome = CaptionOutcome(key, text=str(text) if ok else None, error=None if ok else str(error) or "unknown error",
                                         prompt_tokens=None if pt < 0 else int(pt),
                                         completion_tokens=None if ct < 0 else int(ct))
                commit_outcomes(store, captioner.id, captioner.prompt_hash, [(outcome, image_id.get(key))], report)
                if progress:
                    progress(1)
        return report
