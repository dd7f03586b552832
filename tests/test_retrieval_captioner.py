"""The retrieval captioner on a hand-made reference set: own-caption exclusion by content hash,
consensus choice, ids, and the store keys it shares with every captioner."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cgrs.captioners import CAPTIONERS, PAPER_PROMPT
from cgrs.captioners.base import CaptionJob
from cgrs.captioners.retrieval import ReferenceSet, RetrievalCaptioner, RetrievalSettings, make_reference, transfer_captions
from cgrs.data import content_hash
from cgrs.errors import ModelLoadError

COLOURS = {"red": (250, 10, 10), "red2": (240, 30, 20), "red3": (230, 20, 40), "blue": (10, 10, 250), "green": (10, 250, 10)}


def _embed_colour(rgb) -> np.ndarray:
    v = np.asarray(rgb, dtype=np.float32) + 1.0
    return v / np.linalg.norm(v)


class ColourEncoder:
    """A stand-in image encoder: the mean colour of the image, normalised."""

    id = "colour-test-encoder"
    dim = 3

    def encode_images(self, images):
        return np.stack([_embed_colour(np.asarray(im, dtype=np.float32).reshape(-1, 3).mean(0)) for im in images])

    def encode_texts(self, texts):
        """Texts land on the colour they name (the image-text space of this stand-in)."""
        words = {"red": "red", "crimson": "red", "lake": "blue", "blue": "blue", "water": "blue"}
        return np.stack([_embed_colour(next((COLOURS[c] for w, c in words.items() if w in t.lower()), (90, 90, 90)))
                         for t in texts])


def bag_of_letters(texts) -> np.ndarray:
    """A stand-in sentence encoder: letter counts, normalised (identical texts -> cosine 1)."""
    out = np.zeros((len(texts), 26), dtype=np.float32)
    for i, text in enumerate(texts):
        for ch in text.lower():
            if "a" <= ch <= "z":
                out[i, ord(ch) - 97] += 1
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-9)


def _image(folder: Path, name: str) -> Path:
    path = folder / f"{name}.png"
    Image.new("RGB", (8, 8), COLOURS[name]).save(path)
    return path


@pytest.fixture()
def reference(tmp_path):
    """Three red images (two share a caption), one blue; saved and loaded back."""
    paths = {name: _image(tmp_path, name) for name in ("red", "red2", "red3", "blue")}
    captions = {
        "red": ["a red roof", "the own caption of red"],
        "red2": ["a red roof", "a crimson building"],
        "red3": ["a red roof", "a building with a red roof"],
        "blue": ["a lake", "blue water"],
    }
    names = list(captions)
    encoder = ColourEncoder()
    embeddings = np.stack([_embed_colour(COLOURS[n]) for n in names])
    meta = {"encoder": encoder.id, "source": "hand-made"}
    ref = make_reference([content_hash(paths[n]) for n in names], [captions[n] for n in names], embeddings,
                         bag_of_letters, encoder.encode_texts, meta)
    ref.save(tmp_path / "ref")
    return tmp_path, paths, encoder


def test_saved_reference_loads_back_identical(reference):
    tmp_path, _, _ = reference
    ref = ReferenceSet.load(tmp_path / "ref")
    assert ref.captions[0] == "a red roof" and len(ref.captions) == 6   # 8 captions, "a red roof" stored once
    assert ref.content_digest() == ref.digest
    (tmp_path / "ref" / "keys.txt").write_text("".join(c * 64 + "\n" for c in "0123"))
    with pytest.raises(ModelLoadError, match="digest"):
        ReferenceSet.load(tmp_path / "ref")


def test_an_image_never_receives_its_own_captions(reference):
    tmp_path, paths, encoder = reference
    captioner = RetrievalCaptioner(tmp_path / "ref", RetrievalSettings(k=1, lines=2, rule="vote", cross_weight=0),
                                   encoder=encoder)
    # The reference image "red" itself: its nearest neighbour is itself, excluded by content hash.
    (outcome,) = captioner.caption_batch([CaptionJob(content_hash(paths["red"]), "red", paths["red"])])
    assert outcome.ok
    assert "the own caption of red" not in outcome.text
    # The same bytes under another name are the same image: still excluded.
    copy = tmp_path / "renamed.png"
    copy.write_bytes(paths["red"].read_bytes())
    (again,) = captioner.caption_batch([CaptionJob(content_hash(copy), "renamed", copy)])
    assert "the own caption of red" not in again.text
    # A new image with the same colour but other bytes is not excluded: it gets red's captions.
    other = tmp_path / "red_new.png"
    Image.new("RGB", (9, 9), COLOURS["red"]).save(other)
    (new,) = captioner.caption_batch([CaptionJob(content_hash(other), "red_new", other)])
    assert "the own caption of red" in new.text.split("\n")


def test_consensus_picks_the_caption_the_neighbours_agree_on(reference):
    tmp_path, paths, encoder = reference
    ref = ReferenceSet.load(tmp_path / "ref")
    query = _embed_colour(COLOURS["red"])[None]
    for rule in ("consensus", "vote"):
        (chosen,) = transfer_captions(query, ref, RetrievalSettings(k=3, lines=1, rule=rule, cross_weight=0))
        assert ref.captions[chosen[0]] == "a red roof"          # on all three red neighbours
    # With the query's own image excluded, the two remaining neighbours still agree on it.
    (chosen,) = transfer_captions(query, ref, RetrievalSettings(k=3, lines=3, rule="consensus", cross_weight=0), [{0}])
    texts = [ref.captions[c] for c in chosen]
    assert texts[0] == "a red roof" and "the own caption of red" not in texts
    assert "a lake" not in texts                                   # the blue image is not a neighbour


def test_id_names_k_rule_and_reference_hash_and_prompt_is_the_papers(reference):
    tmp_path, _, encoder = reference
    a = RetrievalCaptioner(tmp_path / "ref", RetrievalSettings(k=3, lines=1), encoder=encoder)
    b = RetrievalCaptioner(tmp_path / "ref", RetrievalSettings(k=5, lines=1), encoder=encoder)
    assert a.id != b.id and "k3" in a.id and "consensus" in a.id and a.reference.digest[:12] in a.id
    assert a.prompt == PAPER_PROMPT
    assert "not a VLM" in RetrievalCaptioner.__doc__
    assert "retrieval" in CAPTIONERS.names()


def test_encoder_mismatch_and_missing_files_are_clear_errors(reference, tmp_path):
    folder, _, _ = reference

    class Other(ColourEncoder):
        id = "another-encoder"

    with pytest.raises(ModelLoadError, match="rebuild"):
        RetrievalCaptioner(folder / "ref", encoder=Other())

    class Copied(ColourEncoder):
        id = "lite:copied-folder@colour-test-encoder"   # the same weights hash under another folder name

    assert RetrievalCaptioner(folder / "ref", encoder=Copied()).encoder.id == Copied.id
    with pytest.raises(ModelLoadError, match="not a caption reference set"):
        ReferenceSet.load(tmp_path / "nowhere")


def test_unreadable_image_is_a_recorded_failure(reference):
    tmp_path, paths, encoder = reference
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not an image")
    captioner = RetrievalCaptioner(tmp_path / "ref", RetrievalSettings(k=2, lines=1), encoder=encoder)
    good, broken = captioner.caption_batch([CaptionJob("k1", "blue", paths["blue"]), CaptionJob("k2", "broken", bad)])
    assert good.ok and broken.error and "broken.png" in broken.error


def test_pipeline_captioner_shares_the_forced_precision_stage1_encoder(small_gallery, tmp_path, monkeypatch):
    """With the stage-1 ``lite`` precision forced (fp32) where ``auto`` would pick another (fp16 image tower,
    simulated here), the pipeline's retrieval captioner runs the stage-1 encoder itself: the same id (and,
    in-process, the same instance), so captioning finds every stored embedding and no image is encoded twice.
    A caption worker (the Ray path) builds an encoder with the same id; a stand-alone captioner is unchanged."""
    from cgrs.captioners.runner import jobs_for
    from cgrs.data import read_captions_jsonl
    from cgrs.encoders import lite
    from cgrs.executors.ray_executor import CaptionWorker
    from cgrs.pipeline import Pipeline, PipelineConfig

    monkeypatch.setattr(lite, "native_reduced_precisions", lambda device="cpu", flags=None: {"fp16"})
    assert lite.resolve_precision("auto", "cpu").image == "fp16"      # `auto` would not give fp32 here
    images = read_captions_jsonl(small_gallery).images[:4]
    pipeline = Pipeline(PipelineConfig(cache_dir=tmp_path, device="cpu", encoder_options={"precision": "fp32"}))
    stage1_id = pipeline.encoder.id
    assert "+image-" not in stage1_id                                   # fp32: no precision tag

    calls: list[tuple[str, int]] = []
    encode = lite.LiteEncoder.encode_images

    def counting_encode(self, batch):
        calls.append((self.id, len(batch)))
        assert self.id == stage1_id, f"images encoded by {self.id}, not the stage-1 {stage1_id}"
        return encode(self, batch)

    monkeypatch.setattr(lite.LiteEncoder, "encode_images", counting_encode)
    try:
        pipeline.embed_gallery(images)
        assert sum(n for _, n in calls) == len(images)
        captioner = pipeline.captioner
        assert captioner.encoder.id == stage1_id and captioner.encoder is pipeline.encoder   # no second model
        keys = [image.key for image in images]
        assert captioner.embeddings is pipeline.embedding_store and all(k in captioner.embeddings for k in keys)
        report = pipeline.caption(images)
        assert report.captioned == len(images) and report.failed == 0
        assert sum(n for _, n in calls) == len(images)                  # captioning encoded nothing again
        assert all(pipeline.captions_for(images))
        # the Ray worker path: no pipeline, the driver's config; the factory builds the same encoder
        worker = CaptionWorker(pipeline.config.model_copy(update={"executor": "local", "executor_options": {}}))
        assert worker.fatal == "" and worker.captioner.encoder.id == stage1_id
        assert worker.captioner.encoder is not pipeline.encoder
        # stand-alone: its own lite encoder at precision auto, as before
        alone = CAPTIONERS.create("retrieval", device="cpu")
        assert alone.encoder.id != stage1_id and "+image-fp16" in alone.encoder.id
        assert captioner.caption_batch(jobs_for(images[:1]))[0].ok and sum(n for _, n in calls) == len(images)
    finally:
        pipeline.close()
