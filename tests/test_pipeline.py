"""The two stages end to end on real images with the embedded default models."""

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from cgrs.cli import app
from cgrs.data import read_captions_jsonl
from cgrs.pipeline import Pipeline, PipelineConfig, evaluate


@pytest.fixture(scope="module")
def small(small_gallery):
    return read_captions_jsonl(small_gallery)


@pytest.fixture(scope="module")
def pipe(tmp_path_factory):
    pipeline = Pipeline(PipelineConfig(cache_dir=tmp_path_factory.mktemp("cache")))
    yield pipeline
    pipeline.close()


def test_evaluate_reports_every_stage_direction_and_protocol(pipe, small):
    report = evaluate(pipe, small)
    assert set(report.results) == {"text_to_image", "image_to_text"}
    for direction in report.results.values():
        assert set(direction) == {"sentence", "strict"}
        for stages in direction.values():
            assert set(stages) == {"coarse", "reranked"}
            for r in stages.values():
                assert all(0 <= v <= 100 for v in r.recalls.values())
    t2i = report.results["text_to_image"]
    # sentence relevance contains strict relevance: never lower recall
    for stage in ("coarse", "reranked"):
        for k in (1, 5, 10):
            assert t2i["sentence"][stage].recalls[k] >= t2i["strict"][stage].recalls[k]
    # 24 images, 8 classes: the real models are far above chance (R@10 of chance is 10/24)
    assert t2i["sentence"]["coarse"].recalls[10] > 60
    summary = report.summary()
    assert set(summary["strict"]["coarse"]) == {"R@1", "R@5", "R@10"}


def test_second_run_embeds_and_captions_nothing(pipe, small):
    calls = {"images": 0, "captions": 0}
    encode, caption_batch = pipe.encoder.encode_images, pipe.captioner.caption_batch

    def counting_encode(images):
        calls["images"] += len(images)
        return encode(images)

    def counting_caption(jobs):
        calls["captions"] += len(jobs)
        return caption_batch(jobs)

    pipe.encoder.encode_images, pipe.captioner.caption_batch = counting_encode, counting_caption
    try:
        assert pipe.pending_embeddings(small.images) == 0
        evaluate(pipe, small)
        fresh = Pipeline(PipelineConfig(cache_dir=pipe.config.cache_dir))
        assert fresh.pending_embeddings(small.images) == 0
        assert fresh.caption_store.count(fresh.captioner.id) == len(small.images)
    finally:
        pipe.encoder.encode_images, pipe.captioner.caption_batch = encode, caption_batch
    assert calls == {"images": 0, "captions": 0}


def test_retrieval_captioner_reuses_the_stored_gallery_embeddings(small, tmp_path):
    """Indexed images are captioned from their stored lite embeddings: no image is decoded or encoded
    again, and the captions are those the captioner makes from the pixels."""
    from cgrs.captioners.runner import jobs_for

    images = small.images[:6]
    pipeline = Pipeline(PipelineConfig(cache_dir=tmp_path))
    pipeline.embed_gallery(images)
    captioner = pipeline.captioner
    assert captioner.encoder.id == pipeline.encoder.id
    calls = []
    encode = captioner.encoder.encode_images
    captioner.encoder.encode_images = lambda batch: calls.append(len(batch)) or encode(batch)
    reused = captioner.caption_batch(jobs_for(images))
    assert calls == [] and all(o.ok for o in reused)
    assert captioner.embeddings is pipeline.embedding_store          # the pipeline's own store, not a copy
    captioner.embeddings = None                                        # nothing stored: encode the pixels
    from_pixels = captioner.caption_batch(jobs_for(images))
    assert calls == [len(images)]
    assert [o.text for o in reused] == [o.text for o in from_pixels]
    # a stored image and a new one in the same batch: only the new one is encoded
    captioner.embeddings = pipeline.embedding_store
    extra = small.images[6:7]
    mixed = captioner.caption_batch(jobs_for(list(images[:2]) + list(extra)))
    assert calls == [len(images), 1] and [o.text for o in mixed[:2]] == [o.text for o in from_pixels[:2]]
    pipeline.close()


def test_search_scores_ranks_and_captions(pipe, small):
    gallery = pipe.build_index(small.images)
    result = pipe.search(gallery, ["many buildings and green trees are in a dense residential area"], k=10, alpha=0.3)[0]
    hits = result.hits
    assert len(hits) == 10
    assert [h.final_rank for h in hits] == list(range(1, 11))
    assert sorted(h.coarse_rank for h in hits) == list(range(1, 11))
    assert all(hits[i].final_score >= hits[i + 1].final_score for i in range(9))
    for h in hits:
        assert h.caption and h.caption_score is not None
        assert h.final_score == pytest.approx(0.3 * h.coarse_score + 0.7 * h.caption_score, abs=1e-5)
    assert "residential" in hits[0].image_id
    assert set(result.timings_ms) == {"encode_query", "stage1", "captions", "caption_scores", "rerank"}


def test_hf_encoder_runs_through_the_pipeline(tiny_clip, small, tmp_path):
    pipeline = Pipeline(PipelineConfig(encoder=f"hf:{tiny_clip}", cache_dir=tmp_path))
    gallery = pipeline.build_index(small.images)
    assert gallery.vectors.shape == (24, 16)
    assert np.allclose(np.linalg.norm(gallery.vectors, axis=1), 1, atol=1e-5)
    result = pipeline.search(gallery, ["a river"], k=5)[0]
    assert len(result.hits) == 5


def test_cli_evaluate_writes_the_json_contract(small_gallery, tmp_path):
    out = tmp_path / "r.json"
    result = CliRunner().invoke(app, ["evaluate", "--data", str(small_gallery), "--cache-dir", str(tmp_path / "c"),
                                      "--output-json", str(out), "--per-query", str(tmp_path / "q.jsonl"), "--t2i-only"])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert set(data) == {"sentence", "strict"}
    assert set(data["strict"]) == {"coarse", "reranked"}
    assert set(data["strict"]["reranked"]) == {"R@1", "R@5", "R@10"}
    lines = (tmp_path / "q.jsonl").read_text().splitlines()
    assert len(lines) == 120 and "first_hit_rank" in json.loads(lines[0])


@pytest.mark.parametrize("args, message", [
    (["evaluate", "--encoder", "bogus"], "error: unknown encoder backend 'bogus'"),
    (["index", "--data", "/nonexistent/gallery.jsonl"], "error: file not found: /nonexistent/gallery.jsonl"),
])
def test_cli_errors_are_one_clear_line(args, message):
    proc = subprocess.run([sys.executable, "-m", "cgrs", *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert message in proc.stderr and "Traceback" not in proc.stderr


def test_corrupt_image_stops_indexing_with_its_name_and_keeps_finished_batches(tmp_path, demo_dir):
    from cgrs.data import read_image_folder
    from cgrs.errors import ImageLoadError

    folder = tmp_path / "gallery"
    folder.mkdir()
    for f in sorted((demo_dir / "images").iterdir())[:4]:
        (folder / f.name).write_bytes(f.read_bytes())
    (folder / "zz_corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    data = read_image_folder(folder)
    pipeline = Pipeline(PipelineConfig(cache_dir=tmp_path / "c", image_batch_size=2))
    with pytest.raises(ImageLoadError, match="zz_corrupt.jpg"):
        pipeline.build_index(data.images)
    assert pipeline.pending_embeddings(data.images) == 1  # the two finished batches are kept
    (folder / "zz_corrupt.jpg").write_bytes(sorted((demo_dir / "images").iterdir())[10].read_bytes())
    fixed = read_image_folder(folder)
    assert pipeline.build_index(fixed.images).vectors.shape[0] == 5


def test_cli_search_prints_one_line_per_hit_and_json(small_gallery, tmp_path):
    """`cgrs search`: a table row per hit (the caption's whole first line when the output is not a terminal) and
    the whole hits as JSON."""
    args = ["search", "many buildings and green trees in a residential area", "--data", str(small_gallery),
            "--cache-dir", str(tmp_path), "-k", "3"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    rows = [line for line in result.output.splitlines() if line.startswith("│")]
    assert len(rows) == 3
    assert [row.split("│")[1].strip() for row in rows] == ["1", "2", "3"]
    as_json = CliRunner().invoke(app, args + ["--json"])
    assert as_json.exit_code == 0, as_json.output
    payload = json.loads(as_json.output[as_json.output.index("{"):])
    hits = payload["hits"]
    assert len(hits) == 3 and [h["final_rank"] for h in hits] == [1, 2, 3]
    first_line = hits[0]["caption"].split("\n")[0]
    assert first_line in result.output
