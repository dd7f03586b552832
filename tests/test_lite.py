"""The embedded ``lite`` dual encoder: the shipped weights on real images and texts, its id, and a
short real training run (few real images, tiny epochs) into a temp folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cgrs.data import load_image
from cgrs.encoders import ENCODERS
from cgrs.encoders.lite import DEFAULT_LITE_DIR, HEADS_FILE, LiteEncoder
from cgrs.errors import DataError, ModelLoadError

DEMO = Path(__file__).resolve().parent.parent / "src" / "cgrs" / "assets" / "demo"
SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "ucm_captions"
IMAGE_SOURCES = [DEMO / "images", SHARED / "images"]


def real_images(names: list[str]) -> list[Path]:
    for folder in IMAGE_SOURCES:
        paths = [folder / f"{n}.jpg" for n in names]
        if all(p.is_file() for p in paths):
            return paths
    pytest.skip(f"real UCM images {names} not found in {IMAGE_SOURCES}")


@pytest.fixture(scope="module")
def shipped() -> LiteEncoder:
    return ENCODERS.create("lite", device="cpu")


def test_shipped_model_encodes_real_images_and_texts(shipped):
    paths = real_images(["airplane80", "beach80"])
    images = [load_image(p) for p in paths]
    emb = shipped.encode_images(images)
    assert emb.shape == (2, shipped.dim) and emb.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(emb, shipped.encode_images(images))          # deterministic
    texts = shipped.encode_texts(["many planes are parked at the airport", "a beach with blue sea water"])
    assert texts.shape == (2, shipped.dim) and texts.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(texts, axis=1), 1.0, atol=1e-5)
    assert shipped.encode_texts([]).shape == (0, shipped.dim)
    assert shipped.id.startswith(f"lite:default{shipped.precision.tag}@")   # precision named unless fp32


def test_shipped_model_matches_texts_to_their_images(shipped):
    """On real demo images, each caption's own image beats the other image (a basic sanity check)."""
    paths = real_images(["airplane80", "beach80", "forest80"])
    images = shipped.encode_images([load_image(p) for p in paths])
    texts = shipped.encode_texts(["there are many planes at the airport", "a sandy beach next to the blue sea",
                                  "a dense forest with many green trees"])
    assert list((texts @ images.T).argmax(axis=1)) == [0, 1, 2]


def test_id_changes_when_weights_change(tmp_path, shipped):
    from safetensors.torch import load_file, save_file

    folder = tmp_path / "copy"
    shutil.copytree(DEFAULT_LITE_DIR, folder)
    same = LiteEncoder(folder, device="cpu")
    assert same.id.split("@")[1] == shipped.id.split("@")[1]                   # same weights, same hash
    state = load_file(str(folder / HEADS_FILE))
    name = next(k for k in state if k.endswith("linear.weight"))
    state[name] = state[name] + 0.01
    save_file(state, str(folder / HEADS_FILE))
    assert LiteEncoder(folder, device="cpu").id != same.id


def test_missing_or_bad_folder_is_a_clear_error(tmp_path):
    with pytest.raises(ModelLoadError, match="not a lite model folder"):
        ENCODERS.create(f"lite:{tmp_path}")
    (tmp_path / "config.json").write_text("{not json")
    (tmp_path / HEADS_FILE).write_bytes(b"")
    with pytest.raises(ModelLoadError, match="invalid JSON"):
        LiteEncoder(tmp_path)
    config = json.loads((DEFAULT_LITE_DIR / "config.json").read_text())
    (tmp_path / "config.json").write_text(json.dumps({**config, "image_parts": ["r5_mean", "r5_median"]}))
    with pytest.raises(ModelLoadError, match=r"config\.json: bad lite head config .*'r5_median'"):
        LiteEncoder(tmp_path)


def _tiny_dataset(tmp_path: Path) -> Path:
    """Six real UCM images (four train, two val) with their real captions, in a temp captions JSONL."""
    names = {"train": ["airplane80", "beach80", "forest80", "harbor80"], "val": ["airplane81", "beach81"]}
    wanted = names["train"] + names["val"]
    records = {}
    for folder in (DEMO, SHARED):
        file = folder / "captions.jsonl"
        if file.is_file():
            for line in file.read_text(encoding="utf-8").splitlines():
                record = json.loads(line)
                stem = Path(record["image"]).stem
                if stem in wanted and (folder / record["image"]).is_file():
                    records.setdefault(stem, (folder, record))
    if len(records) < len(wanted):
        pytest.skip("real UCM images for the tiny training set not found")
    root = tmp_path / "data"
    (root / "images").mkdir(parents=True)
    with open(root / "captions.jsonl", "w", encoding="utf-8") as out:
        for split, stems in names.items():
            for stem in stems:
                folder, record = records[stem]
                shutil.copy(folder / record["image"], root / "images" / f"{stem}.jpg")
                out.write(json.dumps({"image": f"images/{stem}.jpg", "captions": record["captions"][:3],
                                      "split": split}) + "\n")
    return root


@pytest.mark.slow
def test_short_training_run_writes_a_loadable_model_and_caches_features(tmp_path):
    from cgrs.captioners.base import CaptionJob
    from cgrs.captioners.retrieval import RetrievalCaptioner
    from cgrs.data import content_hash
    from cgrs.training.lite import LiteTrainConfig, train_lite

    data = _tiny_dataset(tmp_path)
    stages: list[str] = []
    cfg = LiteTrainConfig(data=data, output=tmp_path / "model", cache_dir=tmp_path / "cache",
                          reference_output=tmp_path / "reference", epochs=2, batch_size=8, dim=16, hidden=32,
                          members=2, train_views=[0, 1], views=[0, 1], threads=2, command="pytest")
    result = train_lite(cfg, progress=lambda stage, done, total: stages.append(stage))
    assert "image features" in stages and "training" in stages
    model = tmp_path / "model"
    for name in ("heads.safetensors", "config.json", "MODEL_CARD.md"):
        assert (model / name).is_file()
    assert (model / "heads.safetensors").stat().st_size < 2_000_000          # small heads, no backbone inside
    card = (model / "MODEL_CARD.md").read_text()
    assert "pytest" in card and "text-to-image" in card and "maximum achievable" in card
    assert set(result["val"]["recall"]) == {"strict", "sentence"}

    encoder = LiteEncoder(model, device="cpu")
    assert encoder.dim == 32 and encoder.id.endswith(result["heads_sha256"][:16])
    emb = encoder.encode_images([load_image(data / "images" / "beach81.jpg")])
    np.testing.assert_allclose(np.linalg.norm(emb, axis=1), 1.0, atol=1e-5)

    # The reference set follows the trained encoder; a train image never gets its own captions.
    captioner = RetrievalCaptioner(tmp_path / "reference", encoder=encoder)
    path = data / "images" / "airplane80.jpg"
    (outcome,) = captioner.caption_batch([CaptionJob(content_hash(path), "airplane80", path)])
    own = json.loads((data / "captions.jsonl").read_text().splitlines()[0])["captions"]
    assert outcome.ok and not set(outcome.text.split("\n")) & set(own)

    # A second run with other hyper-parameters extracts nothing: features come from the cache.
    stages.clear()
    again = train_lite(LiteTrainConfig(**{**cfg.__dict__, "output": tmp_path / "model2", "epochs": 1,
                                          "reference_output": None}),
                       progress=lambda stage, done, total: stages.append(stage))
    assert "image features" not in stages and "text features" not in stages
    assert again["heads_sha256"] != result["heads_sha256"]


def test_config_errors_name_the_field(tmp_path):
    from cgrs.training.lite import LiteTrainConfig, train_lite

    with pytest.raises(DataError, match="data"):
        train_lite(LiteTrainConfig(output=tmp_path))
    with pytest.raises(DataError, match="output"):
        train_lite(LiteTrainConfig(data=tmp_path))
    with pytest.raises(DataError, match="views"):
        train_lite(LiteTrainConfig(data=tmp_path, output=tmp_path, train_views=[9]))
