"""Calibrated fusion: held-out folds never see their own captions, the stored calibration is the
triple's default alpha (an explicit alpha wins, an uncalibrated captioner keeps 0.3), and
``cgrs calibrate`` end to end on a few real UCM train images with the embedded default."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cgrs.captioners.retrieval import DEFAULT_REFERENCE_DIR, RetrievalCaptioner
from cgrs.errors import DataError
from cgrs.fusion.calibration import (
    CALIBRATION_FILE,
    PAPER_ALPHA,
    CalibrationResult,
    assign_folds,
    calibration_key,
    resolve_fusion,
    write_calibration,
)
from cgrs.pipeline import PipelineConfig


@pytest.fixture(scope="module")
def captioner() -> RetrievalCaptioner:
    return RetrievalCaptioner(device="cpu")


def test_exclusion_takes_held_out_images_out_of_the_reference(captioner):
    ref = captioner.reference
    carriers: dict[int, set[int]] = {}
    for row, caps in enumerate(ref.image_captions):
        for c in caps:
            carriers.setdefault(c, set()).add(row)
    # held-out folds made of images that share a caption nobody else carries (the case that leaks)
    groups = sorted({tuple(sorted(rows)) for rows in carriers.values() if 3 <= len(rows) <= 12}, key=lambda g: (-len(g), g))[:12]
    number = {text: i for i, text in enumerate(ref.captions)}
    leaked_without = 0
    for held in groups:
        keys = [ref.keys[i] for i in held]
        fold = RetrievalCaptioner(exclude=keys, encoder=captioner.encoder)
        assert fold.id.startswith(captioner.id + f"-excl{len(held)}-")
        outside = {c for row, caps in enumerate(ref.image_captions) if row not in held for c in caps}
        for text in fold.caption_embeddings(ref.image_emb[list(held)], keys):
            # every caption a held-out image gets is carried by an image outside the fold
            assert all(number[line] in outside for line in text.split("\n")), text
        normal = captioner.caption_embeddings(ref.image_emb[list(held)], keys)
        leaked_without += sum(number[line] not in outside for text in normal for line in text.split("\n"))
    assert leaked_without > 0, "without the exclusion, held-out images would get captions only other held-out images carry"
    keys = [ref.keys[i] for i in groups[0]]
    assert RetrievalCaptioner(exclude=list(reversed(keys)), encoder=captioner.encoder).id == \
        RetrievalCaptioner(exclude=keys, encoder=captioner.encoder).id != captioner.id      # a set: order free


def test_assign_folds_stratified_and_deterministic():
    ids = [f"{cls}{i:02d}" for cls in ("beach", "forest", "harbor") for i in range(8)]
    folds = assign_folds(ids, 4, seed=3)
    assert folds == assign_folds(ids, 4, seed=3) and folds != assign_folds(ids, 4, seed=4)
    assert sorted(i for f in folds for i in f) == sorted(ids)
    for fold in folds:
        assert len(fold) == 6 and {i.rstrip("0123456789") for i in fold} == {"beach", "forest", "harbor"}
    with pytest.raises(DataError, match="--folds"):
        assign_folds(ids, 1)


def _result(key: dict, alpha: float, norm: str, by_norm: dict) -> CalibrationResult:
    fold = {"fold": 1, "images": 3, "queries": 15, "captioner": key["captioner"],
            **{stage: {"strict": {"R@1": 10.0, "R@5": 50.0, "R@10": 90.0}} for stage in ("coarse", "chosen", "paper_alpha")}}
    stat = {"mean": 50.0, "se_over_folds": 1.0}
    return CalibrationResult(key=key, alpha=alpha, normalization=norm, objective=51.0, by_normalization=by_norm,
                             grid={n: [50.0] for n in by_norm}, alphas=[alpha], folds=[fold],
                             summary={"coarse": stat, "chosen": stat, "paper_alpha": stat, "chosen_minus_coarse": stat,
                                      "chosen_minus_paper_alpha": stat,
                                      "mean_recall": {s: {"strict": fold[s]["strict"]} for s in ("coarse", "chosen", "paper_alpha")}},
                             data="ucm", split="train", settings={"folds": 2, "seed": 0, "ks": [1, 5, 10],
                                                                  "held_out_from_reference": False},
                             command="cgrs calibrate --data ucm")


def test_resolve_fusion_order(tmp_path):
    cfg = PipelineConfig(cache_dir=tmp_path, captioner="openai:gpt-4o")
    args = ("openai:gpt-4o-t0-m256", "lite:a@1", "minilm:b")
    uncalibrated = resolve_fusion(cfg, *args)
    assert (uncalibrated.alpha, uncalibrated.normalization) == (PAPER_ALPHA, "auto")  # the ranking core resolves "auto" per candidate list
    assert "paper" in uncalibrated.source and uncalibrated.file is None

    key = calibration_key(cfg, *args)
    path = write_calibration(_result(key, 0.65, "zscore", {"none": {"alpha": 0.8, "objective": 50.0},
                                                           "zscore": {"alpha": 0.65, "objective": 51.0}}),
                             tmp_path / CALIBRATION_FILE)
    assert (tmp_path / "calibration.md").read_text().count("alpha 0.65") >= 1    # the card section beside it
    found = resolve_fusion(cfg, *args)
    assert (found.alpha, found.normalization, found.file) == (0.65, "zscore", str(path))
    assert "calibrated" in found.source
    # the same weights in another compute precision share the calibration: the key is the model id

    class Fp16Encoder:
        id, model_id = "lite:a+image-fp16+text-bf16@1", "lite:a@1"

    fp16 = resolve_fusion(cfg, args[0], Fp16Encoder(), args[2])
    assert (fp16.alpha, fp16.file) == (0.65, str(path))
    # an encoder whose id names only its weights (hf:, geotext:) is keyed by that id
    from cgrs.encoders.base import DualEncoder

    class HubEncoder(DualEncoder):
        id, encode_images, encode_texts = "lite:a@1", None, None

    assert calibration_key(cfg, args[0], HubEncoder(), args[2]) == key
    assert resolve_fusion(cfg, args[0], HubEncoder(), args[2]).file == str(path)
    # an explicit normalisation takes the calibrated alpha for that normalisation
    none = resolve_fusion(cfg.model_copy(update={"normalization": "none"}), *args)
    assert (none.alpha, none.normalization, none.file) == (0.8, "none", str(path))
    # an explicit alpha (config or argument) always wins, with the configured normalisation
    explicit = resolve_fusion(cfg.model_copy(update={"alpha": 0.3}), *args)
    assert (explicit.alpha, explicit.normalization, explicit.file) == (0.3, "auto", None)
    assert resolve_fusion(cfg, *args, alpha=0.4).alpha == 0.4
    # another top-k is not calibrated by this entry, and the source says which top-k is
    other = resolve_fusion(cfg.model_copy(update={"top_k": 10}), *args)
    assert other.alpha == PAPER_ALPHA and "top_k 20" in other.source
    # --calibration names the one file to read
    elsewhere = resolve_fusion(cfg.model_copy(update={"calibration": tmp_path / "none.json"}), *args)
    assert elsewhere.alpha == PAPER_ALPHA and elsewhere.file is None

    # a second triple is added beside the first, the same triple replaced
    write_calibration(_result(calibration_key(cfg.model_copy(update={"top_k": 10}), *args), 0.9, "none",
                              {"none": {"alpha": 0.9, "objective": 50.0}}), path)
    write_calibration(_result(key, 0.7, "none", {"none": {"alpha": 0.7, "objective": 50.0}}), path)
    entries = json.loads(path.read_text())["entries"]
    assert sorted(e["alpha"] for e in entries) == [0.7, 0.9]

    path.write_text("{not json")
    with pytest.raises(DataError, match="calibration.json"):
        resolve_fusion(cfg, *args)


def test_shipped_calibration_is_the_embedded_default(captioner, tmp_path):
    shipped = DEFAULT_REFERENCE_DIR / CALIBRATION_FILE
    if not shipped.is_file():
        pytest.skip("no calibration shipped with the reference set yet (run `cgrs calibrate`)")
    from cgrs.text import TEXT_ENCODERS

    text_id = TEXT_ENCODERS.create("minilm", device="cpu").id
    fusion = resolve_fusion(PipelineConfig(cache_dir=tmp_path), captioner, captioner.encoder, text_id)
    assert fusion.file == str(shipped)
    entry = json.loads(shipped.read_text())["entries"][0]
    assert (fusion.alpha, fusion.normalization) == (entry["alpha"], entry["normalization"])
    assert entry["settings"]["held_out_from_reference"] is True and entry["split"] == "train"
    assert len(entry["folds"]) == entry["settings"]["folds"]
    assert "## Calibrated fusion" in (DEFAULT_REFERENCE_DIR / "MODEL_CARD.md").read_text()


@pytest.fixture(scope="module")
def train_subset(ucm_dir, tmp_path_factory) -> Path:
    """18 real UCM train images (3 classes x 6), as a captions JSONL folder."""
    root = tmp_path_factory.mktemp("train_subset")
    (root / "images").mkdir()
    counts: dict[str, int] = {}
    with open(ucm_dir / "captions.jsonl") as src, open(root / "captions.jsonl", "w") as dst:
        for line in src:
            record = json.loads(line)
            if record["split"] != "train" or record["class"] not in ("beach", "harbor", "forest"):
                continue
            if counts.get(record["class"], 0) >= 6:
                continue
            counts[record["class"]] = counts.get(record["class"], 0) + 1
            (root / record["image"]).write_bytes((ucm_dir / record["image"]).read_bytes())
            dst.write(line)
    return root


@pytest.mark.slow  # embeds 18 images with the 4-view lite encoder
def test_calibrate_command_end_to_end(train_subset, captioner, tmp_path):
    from cgrs.captioners import CaptionStore
    from cgrs.cli import app

    cache, output = tmp_path / "cache", tmp_path / "cal" / CALIBRATION_FILE
    args = ["calibrate", "--data", str(train_subset), "--folds", "3", "--alpha-step", "0.25", "--top-k", "10",
            "--cache-dir", str(cache), "--device", "cpu", "--output", str(output)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())
    assert "chosen: alpha" in said and f"--calibration {output}" in said and output.is_file()  # not a file runs read

    entry = json.loads(output.read_text())["entries"][0]
    assert entry["settings"]["held_out_from_reference"] is True
    assert entry["alphas"] == [0.0, 0.25, 0.5, 0.75, 1.0] and set(entry["grid"]) == {"none", "minmax", "zscore"}
    assert [f["images"] for f in entry["folds"]] == [6, 6, 6] and all(f["queries"] == 30 for f in entry["folds"])
    best = max(max(v) for v in entry["grid"].values())
    assert entry["objective"] == best and entry["grid"][entry["normalization"]][entry["alphas"].index(entry["alpha"])] == best
    assert entry["command"].startswith("cgrs calibrate --data ")
    assert "## Calibrated fusion" in output.with_suffix(".md").read_text()

    # held-out captions live under their own captioner ids, one per fold; none under the normal id
    fold_ids = {f["captioner"] for f in entry["folds"]}
    assert len(fold_ids) == 3 and all("-excl6-" in i for i in fold_ids)
    assert entry["key"]["captioner"] not in fold_ids and all(i.startswith(entry["key"]["captioner"]) for i in fold_ids)
    store = CaptionStore(cache / "captions.sqlite")
    from cgrs.data import read_captions_jsonl

    keys = [image.key for image in read_captions_jsonl(train_subset, "train").images]
    cap = captioner
    assert not store.get_many(keys, entry["key"]["captioner"], cap.prompt_hash)
    assert sum(len(store.get_many(keys, i, cap.prompt_hash)) for i in fold_ids) == 18

    # in a cache folder (or named by --calibration), the file becomes the default
    from cgrs.text import TEXT_ENCODERS

    text_id = TEXT_ENCODERS.create("minilm", device="cpu").id
    for cfg in (PipelineConfig(cache_dir=output.parent, top_k=10), PipelineConfig(calibration=output, top_k=10)):
        fusion = resolve_fusion(cfg, cap, cap.encoder, text_id)
        assert fusion.file == str(output) and fusion.alpha == entry["alpha"]


def test_identical_reference_images_are_all_left_out(captioner):
    """UCM train holds two byte-identical images: captioning that content leaves out both rows."""
    ref = captioner.reference
    rows: dict[str, list[int]] = {}
    for i, key in enumerate(ref.keys):
        rows.setdefault(key, []).append(i)
    twins = [group for group in rows.values() if len(group) > 1]
    if not twins:
        pytest.skip("the shipped reference set has no identical images")
    group = twins[0]
    assert captioner._rows_of_key[ref.keys[group[0]]] == set(group)   # both rows are the image's own
    outside = {c for row, caps in enumerate(ref.image_captions) if row not in group for c in caps}
    number = {text: i for i, text in enumerate(ref.captions)}
    text = captioner.caption_embeddings(ref.image_emb[group[:1]], [ref.keys[group[0]]])[0]
    assert all(number[line] in outside for line in text.split("\n"))


@pytest.mark.slow  # embeds 24 images with the 4-view lite encoder
def test_calibrate_a_captioner_without_reference_writes_to_the_cache(small_gallery, tmp_path):
    import re

    from cgrs.captioners import CAPTIONERS, Captioner, CaptionOutcome
    from cgrs.cli import app
    from cgrs.text import TEXT_ENCODERS

    class ClassName(Captioner):
        """A stand-in for a VLM (no reference set): the UCM class of the image id."""

        id, prompt, batch_size = "calibration-test-classname", "describe the scene", 64

        def caption_batch(self, jobs):
            return [CaptionOutcome(j.key, text=f"an aerial photograph of {re.sub(r'[0-9]+$', '', j.image_id)}")
                    for j in jobs]

    if "calibration-test" not in CAPTIONERS.names():
        CAPTIONERS.register("calibration-test", "test captioner: the image's class name")(ClassName)
    cache = tmp_path / "cache"
    result = CliRunner().invoke(app, ["calibrate", "--data", str(small_gallery), "--split", "val", "--folds", "3",
                                      "--alpha-step", "0.5", "--captioner", "calibration-test", "--cache-dir", str(cache),
                                      "--device", "cpu"])
    assert result.exit_code == 0, result.output
    path = cache / CALIBRATION_FILE                       # no reference set: the cache folder
    entry = json.loads(path.read_text())["entries"][0]
    assert entry["settings"]["held_out_from_reference"] is False
    assert {f["captioner"] for f in entry["folds"]} == {"calibration-test-classname"}
    assert [f["images"] for f in entry["folds"]] == [8, 8, 8]
    cfg = PipelineConfig(cache_dir=cache, captioner="calibration-test")
    from cgrs.encoders import ENCODERS

    fusion = resolve_fusion(cfg, ClassName(), ENCODERS.create("lite", device="cpu"), TEXT_ENCODERS.create("minilm", device="cpu").id)
    assert fusion.file == str(path) and fusion.alpha == entry["alpha"]
