"""The ``ray`` executor on a local Ray cluster started here (2 CPUs): same embeddings and captions as
``local``, one model load per actor, a killed worker loses and duplicates nothing, a killed driver
resumes without recomputing committed work.

Workers import this module (``worker_imports``) to register the small doubles below; the real
``lite`` encoder and ``retrieval`` captioner are exercised through the CLI when their weights exist.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from cgrs.captioners import CAPTIONERS, Captioner, CaptionOutcome, CaptionStore
from cgrs.captioners.prompts import PAPER_PROMPT
from cgrs.data.dataset import GalleryImage
from cgrs.data.images import load_image
from cgrs.encoders import ENCODERS, DualEncoder, l2_normalize
from cgrs.errors import DataError
from cgrs.executors import EXECUTORS
from cgrs.executors.ray_executor import CaptionWorker, EmbedWorker, RayExecutor, RayOptions
from cgrs.pipeline import Pipeline, PipelineConfig
from cgrs.registry import Options

pytestmark = pytest.mark.filterwarnings("ignore:.*deprecated.*:DeprecationWarning")  # Ray Data's own settings

DEMO = Path(__file__).resolve().parents[1] / "src" / "cgrs" / "assets" / "demo" / "images"
TESTS = Path(__file__).resolve().parent
N_IMAGES = 20


# -- doubles (registered in the test process and, through worker_imports, in every Ray worker) ----------
def _maybe_die(marker: str | None, calls: int) -> None:
    """Kill this process (SIGKILL, no clean-up) on its second batch, once per marker file."""
    if marker and calls == 2 and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)


def _log(path: str | None, line: str) -> None:
    if path:
        with open(path, "a") as handle:
            handle.write(line + "\n")


class TinyEncoder(DualEncoder):
    """Deterministic per-image features (8x8 thumbnail through a fixed projection): batch-independent."""

    id = "ray-test-encoder-v1"
    dim = 48

    def __init__(self, die_once: str | None = None, log: str | None = None, device: str | None = None) -> None:
        self.die_once, self.log, self.calls = die_once, log, 0
        self.w = np.random.default_rng(7).standard_normal((192, self.dim)).astype(np.float32)
        _log(log, f"init {os.getpid()}")

    def encode_images(self, images):
        self.calls += 1
        _maybe_die(self.die_once, self.calls)
        feats = np.stack([np.asarray(im.resize((8, 8)), dtype=np.float32).reshape(-1) / 255 for im in images])
        _log(self.log, f"batch {os.getpid()} {len(images)}")
        return l2_normalize(feats @ self.w)

    def encode_texts(self, texts):
        return l2_normalize(np.ones((len(texts), self.dim), np.float32))


class TinyCaptioner(Captioner):
    """A caption from the image's mean colour; logs each key it captions."""

    id = "ray-test-captioner-v1"
    batch_size = 2

    def __init__(self, die_once: str | None = None, log: str | None = None, delay: float = 0.0,
                 prompt: str = PAPER_PROMPT) -> None:
        self.die_once, self.log, self.delay, self.prompt, self.calls = die_once, log, delay, prompt, 0
        _log(log, f"init {os.getpid()}")

    def caption_batch(self, jobs):
        self.calls += 1
        _maybe_die(self.die_once, self.calls)
        time.sleep(self.delay)
        out = []
        for job in jobs:
            r, g, b = np.asarray(load_image(job.path), dtype=np.float32).mean(axis=(0, 1))
            out.append(CaptionOutcome(job.key, text=f"mean colour {r:.2f} {g:.2f} {b:.2f}"))
            _log(self.log, f"key {job.key}")
        return out


class TinyEncoderOptions(Options):
    die_once: str | None = None
    log: str | None = None
    device: str | None = None


class TinyCaptionerOptions(Options):
    die_once: str | None = None
    log: str | None = None
    delay: float = 0.0
    prompt: str = PAPER_PROMPT


if "ray-test" not in ENCODERS.names():
    ENCODERS.register("ray-test", "test double", options=TinyEncoderOptions, argument=None)(TinyEncoder)
    CAPTIONERS.register("ray-test", "test double", options=TinyCaptionerOptions, argument=None)(TinyCaptioner)


def _images(n: int = N_IMAGES) -> list[GalleryImage]:
    paths = sorted(DEMO.glob("*.jpg"))[::7][:n]
    return [GalleryImage(p.stem, p) for p in paths]


def _lines(path: Path, prefix: str) -> list[str]:
    return [line.split(" ", 1)[1] for line in path.read_text().splitlines() if line.startswith(prefix)] if path.exists() else []


# -- no cluster needed ----------------------------------------------------------------------------------
def test_executor_registry_and_options():
    assert {"local", "ray"} <= set(EXECUTORS.names())
    with pytest.raises(DataError, match="num_gpu"):
        EXECUTORS.create("ray", num_gpu=1)
    opts = RayOptions(num_gpus="0.5", batch_size="8", worker_imports="a,b")  # -O style text converts
    assert opts.num_gpus == 0.5 and opts.worker_imports == ["a", "b"]


def test_workers_build_one_model_from_the_config_not_a_pipeline(tmp_path):
    """What an actor does, in this process: the factory builds the encoder (or captioner) from the driver's
    config; a bad option comes back as the driver's one-line error instead of a dead actor."""
    images = _images(3)
    batch = {"key": np.asarray([im.key for im in images]), "image_id": np.asarray([im.image_id for im in images]),
             "path": np.asarray([str(im.path) for im in images])}
    config = PipelineConfig(encoder="ray-test", captioner="ray-test", cache_dir=tmp_path)
    embed = EmbedWorker(config)
    assert embed.fatal == "" and isinstance(embed.encoder, TinyEncoder) and not hasattr(embed, "pipeline")
    out = embed(batch)
    assert out["vector"].shape == (3, TinyEncoder.dim) and set(out["encoder_id"]) == {TinyEncoder.id}
    caption = CaptionWorker(config)
    assert caption.fatal == "" and caption(batch)["ok"].all()
    assert not (tmp_path / "captions.sqlite").exists() and not (tmp_path / "embeddings").exists()  # workers never write
    bad = EmbedWorker(config.model_copy(update={"encoder_options": {"die": "x"}}))
    assert bad.encoder is None and bad.fatal.startswith("DataError\tencoder 'ray-test': unknown option 'die'")


class _FakeRay:
    def __init__(self, **resources):
        self.resources = resources

    def cluster_resources(self):
        return self.resources


def test_actor_pool_plan():
    # 2 CPUs, no GPU: two actors that leave room for Ray Data's own tasks (the 2-CPU hang)
    plan = RayExecutor()._plan(_FakeRay(CPU=2.0), n_items=100, batch_size=10)
    assert plan.actors == 2 and plan.num_cpus * 2 <= 1.5 and plan.threads == 1 and plan.num_gpus == 0
    # GPUs: one actor per GPU (or per fraction), never more actors than batches
    plan = RayExecutor(num_gpus=1)._plan(_FakeRay(CPU=64.0, GPU=8.0), n_items=10_000, batch_size=64)
    assert plan.actors == 8 and plan.num_gpus == 1 and plan.num_cpus == 1.0 and plan.threads is None
    assert RayExecutor(num_gpus=0.5)._plan(_FakeRay(CPU=64.0, GPU=8.0), 10_000, 64).actors == 16
    assert RayExecutor(num_gpus=1)._plan(_FakeRay(CPU=64.0, GPU=8.0), 100, 64).actors == 2
    plan = RayExecutor(num_actors=3, num_cpus=4)._plan(_FakeRay(CPU=8.0), 1000, 10)
    assert (plan.actors, plan.num_cpus, plan.threads) == (3, 4, 4)
    # a big gallery is cut into at most MAX_BLOCKS blocks of whole batches
    from cgrs.executors.ray_executor import MAX_BLOCKS

    assert RayExecutor()._plan(_FakeRay(CPU=2.0), 1_000_000, 32).blocks <= MAX_BLOCKS


def test_duplicated_batches_commit_once(tmp_path, monkeypatch):
    """A batch Ray delivers twice (a retried task) writes each caption and vector once."""
    images = _images(6)
    pipe = Pipeline(PipelineConfig(encoder="ray-test", captioner="ray-test", cache_dir=tmp_path, executor="ray"))
    executor = RayExecutor()
    cap = pipe.captioner

    def fake_run(worker_cls, config, rows, batch_size):
        keys = np.asarray([r["key"] for r in rows], dtype=object)
        if worker_cls.__name__ == "CaptionWorker":
            batch = {"key": keys, "text": np.asarray([f"caption {k[:6]}" for k in keys], dtype=object),
                     "ok": np.ones(len(keys), bool), "error": np.asarray([""] * len(keys), dtype=object),
                     "prompt_tokens": np.full(len(keys), -1), "completion_tokens": np.full(len(keys), -1),
                     "captioner": np.asarray([f"{cap.id}\t{cap.prompt_hash}"] * len(keys), dtype=object),
                     "fatal": np.asarray([""] * len(keys), dtype=object)}
        else:
            batch = {"key": keys, "vector": np.eye(len(keys), 48, dtype=np.float32),
                     "encoder_id": np.asarray([pipe.encoder.id] * len(keys)),
                     "error": np.asarray([""] * len(keys), dtype=object)}
        yield batch
        yield batch  # the duplicate

    monkeypatch.setattr(executor, "_run", fake_run)
    report = executor.caption(pipe.config, cap, pipe.caption_store, images)
    assert report.captioned == 6 and report.failed == 0
    assert pipe.caption_store.count(cap.id) == 6
    assert executor.embed(pipe.config, lambda: pipe.encoder, pipe.embedding_store, images) == 6
    keys_files = list(pipe.embedding_store.dir.glob("shard-*.keys"))
    assert sum(len(f.read_text().split()) for f in keys_files) == 6


# -- a local cluster ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_MODE", "PYTHONPATH")}
    os.environ["RAY_AUTH_MODE"] = "disabled"   # before ray is imported (conftest.py sets it too)
    ray = pytest.importorskip("ray")
    from ray._raylet import Config

    Config.initialize("")   # re-read the auth mode, in case a test before this one cached another
    # Workers (spawned by the raylet, which inherits this environment) import this module.
    os.environ["PYTHONPATH"] = os.pathsep.join([str(TESTS)] + ([saved["PYTHONPATH"]] if saved["PYTHONPATH"] else []))
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


RAY_OPTIONS = {"worker_imports": ["test_ray_executor"]}


@pytest.mark.ray
def test_embed_ray_equals_local_with_killed_worker(ray_cluster, tmp_path):
    images = _images()
    local = Pipeline(PipelineConfig(encoder="ray-test", cache_dir=tmp_path / "local", image_batch_size=4))
    expected = local.embed_gallery(images)
    log, marker = tmp_path / "embed.log", tmp_path / "embed.died"
    remote = Pipeline(PipelineConfig(encoder="ray-test", encoder_options={"die_once": str(marker), "log": str(log)},
                                     cache_dir=tmp_path / "ray", image_batch_size=4, executor="ray",
                                     executor_options=RAY_OPTIONS))
    got = remote.embed_gallery(images)
    assert marker.exists(), "the double never killed its worker"
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    # nothing lost or duplicated: every key in exactly one shard row
    stored = [k for f in remote.embedding_store.dir.glob("shard-*.keys") for k in f.read_text().split()]
    assert sorted(stored) == sorted(image.key for image in images)
    # one model load per actor process (the driver's own instance aside)
    pids = [line.split()[0] for line in _lines(log, "init")]
    assert len(pids) == len(set(pids)) and int(marker.read_text()) in map(int, pids)
    assert sum(int(line.split()[1]) for line in _lines(log, "batch")) == N_IMAGES  # the killed batch never finished
    assert remote.embed_gallery(images) is not None and remote.pending_embeddings(images) == 0


@pytest.mark.ray
def test_caption_ray_equals_local_with_killed_worker(ray_cluster, tmp_path):
    images = _images()
    images = images + [GalleryImage("copy-of-" + images[0].image_id, images[0].path)]  # same content: captioned once
    local = Pipeline(PipelineConfig(captioner="ray-test", cache_dir=tmp_path / "local"))
    local.caption(images)
    log, marker = tmp_path / "cap.log", tmp_path / "cap.died"
    remote = Pipeline(PipelineConfig(captioner="ray-test", captioner_options={"die_once": str(marker), "log": str(log)},
                                     cache_dir=tmp_path / "ray", executor="ray", executor_options=RAY_OPTIONS))
    report = remote.caption(images)
    assert marker.exists()
    assert report.captioned == N_IMAGES and report.failed == 0 and report.requested == N_IMAGES
    assert remote.captions_for(images) == local.captions_for(images)
    assert remote.caption_store.count(remote.captioner.id) == N_IMAGES
    assert len(remote.caption_store.failures()) == 0
    again = remote.caption(images)
    assert again.cached == N_IMAGES and again.captioned == 0


@pytest.mark.ray
def test_bad_image_on_a_worker_is_a_clear_error(ray_cluster, tmp_path):
    from cgrs.errors import ImageLoadError

    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    images = _images(3) + [GalleryImage("broken", bad)]
    pipe = Pipeline(PipelineConfig(encoder="ray-test", cache_dir=tmp_path / "c", image_batch_size=1, executor="ray",
                                   executor_options=RAY_OPTIONS))
    with pytest.raises(ImageLoadError, match="broken.jpg"):
        pipe.embed_gallery(images)


DRIVER = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
import test_ray_executor as t
from cgrs.pipeline import Pipeline, PipelineConfig
pipe = Pipeline(PipelineConfig(captioner="ray-test", captioner_options={{"log": {log!r}, "delay": 0.4}},
                               cache_dir={cache!r}, executor="ray",
                               executor_options={{"ray_address": {address!r}, "batch_size": 1, "num_actors": 1,
                                                 "worker_imports": ["test_ray_executor"]}}))
pipe.caption(t._images())
"""


@pytest.mark.ray
def test_killed_driver_resumes_without_recomputing(ray_cluster, tmp_path):
    address = ray_cluster.get_runtime_context().gcs_address
    cache, first_log = tmp_path / "cache", tmp_path / "first.log"
    script = DRIVER.format(tests=str(TESTS), log=str(first_log), cache=str(cache), address=address)
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    db = cache / "captions.sqlite"
    committed = 0
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if db.exists():
                with CaptionStore(db) as store:
                    committed = store.count()
                if committed >= 4:
                    break
            time.sleep(0.1)
        assert proc.poll() is None, "the driver finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert 4 <= committed < N_IMAGES
    with CaptionStore(db) as store:
        done_before = {row.image_key for row in store.iter_all()}
    second_log = tmp_path / "second.log"
    pipe = Pipeline(PipelineConfig(captioner="ray-test", captioner_options={"log": str(second_log)}, cache_dir=cache,
                                   executor="ray", executor_options=RAY_OPTIONS))
    report = pipe.caption(_images())
    recomputed = set(_lines(second_log, "key"))
    assert not recomputed & done_before, "committed captions were computed again"
    assert report.cached == len(done_before) and report.captioned == N_IMAGES - len(done_before)
    assert pipe.caption_store.count() == N_IMAGES


def _real_models_available() -> bool:
    try:
        ENCODERS.create("lite")
        CAPTIONERS.create("retrieval")
    except Exception:
        return False
    return True


@pytest.mark.ray
@pytest.mark.slow
def test_cli_index_and_caption_ray_match_local(ray_cluster, tmp_path):
    """``cgrs index`` / ``cgrs caption --gallery-only`` with ``--executor ray`` vs ``local`` on real demo images,
    with the embedded default models (the doubles above until their weights are shipped)."""
    from typer.testing import CliRunner

    from cgrs.cli import app

    real = _real_models_available()
    encoder_flags = [] if real else ["--encoder", "ray-test"]
    captioner_flags = [] if real else ["--captioner", "ray-test"]
    n = 10  # the real models embed each image in 4 views and the captioner embeds it again: keep it small
    gallery = tmp_path / "gallery"
    gallery.mkdir()
    for image in _images(n):
        (gallery / image.path.name).write_bytes(image.path.read_bytes())
    runner = CliRunner()
    config_file = tmp_path / "cgrs.toml"  # the doubles' module must be imported on the workers
    config_file.write_text('[pipeline.executor_options]\nworker_imports = ["test_ray_executor"]\n')
    address = ray_cluster.get_runtime_context().gcs_address
    if not real:  # without worker_imports the workers cannot build the double: a clear error, not "actor died"
        from cgrs.errors import UnknownBackendError

        result = runner.invoke(app, ["index", *encoder_flags, "--data", str(gallery), "--cache-dir", str(tmp_path / "x"),
                                     "--executor", "ray", "--set", f"executor_options.ray_address={address}"])
        assert isinstance(result.exception, UnknownBackendError) and "ray-test" in str(result.exception)
    for executor in ("local", "ray"):
        common = ["--data", str(gallery), "--cache-dir", str(tmp_path / executor), "--executor", executor,
                  "--config", str(config_file)]
        if executor == "ray":
            common += ["--set", f"executor_options.ray_address={address}"]
        result = runner.invoke(app, ["index", "--set", "image_batch_size=4", *encoder_flags, *common])
        assert result.exit_code == 0, result.output
        assert f"by executor {executor}" in result.output
        result = runner.invoke(app, ["caption", "--gallery-only", *encoder_flags, *captioner_flags, *common])
        assert result.exit_code == 0, result.output
        assert f'"captioned": {n}' in result.output
    config = lambda executor: PipelineConfig(cache_dir=tmp_path / executor,  # noqa: E731
                                             **({} if real else {"encoder": "ray-test", "captioner": "ray-test"}))
    local, remote = Pipeline(config("local")), Pipeline(config("ray"))
    images = [GalleryImage(p.stem, p) for p in sorted(gallery.glob("*.jpg"))]
    keys = [image.key for image in images]
    np.testing.assert_allclose(remote.embedding_store.get(keys), local.embedding_store.get(keys), rtol=0, atol=1e-5)
    assert remote.captions_for(images) == local.captions_for(images)
    assert all(c for c in remote.captions_for(images))
