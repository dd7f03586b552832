"""The GeoText-1652 model: official state-dict layout, preprocessing, ITC top-k, ITM rescoring, checkpoints."""

from __future__ import annotations

import json
import math
import pickle
import sys
import types

import numpy as np
import pytest
import torch
from PIL import Image

from cgrs.data.readers import building_labels
from cgrs.encoders import ENCODERS, RESCORERS
from cgrs.encoders.geotext import checkpoint as ckpt
from cgrs.encoders.geotext.config import CLIP_MEAN, CLIP_STD, GeoTextConfig
from cgrs.encoders.geotext.model import GeoTextModel, roi_align
from cgrs.encoders.geotext.preprocess import ImageTransform, pre_caption
from cgrs.errors import DataError, ModelLoadError
from cgrs.metrics import recall_from_scores
from test_geotext_helpers import MANIFEST, minilm_dir, one_thread, save_tiny_checkpoint, tiny_model  # noqa: F401


# -- the official layout ------------------------------------------------------------------------------
def test_full_size_model_matches_the_official_manifest():
    manifest = json.loads(MANIFEST.read_text())
    with torch.device("meta"):
        model = GeoTextModel(GeoTextConfig.official())
    ours = [[k, list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in model.state_dict().items()]
    expected = manifest["keys"]
    assert {k for k, _, _ in ours} == {k for k, _, _ in expected}
    assert {k: (s, d) for k, s, d in ours} == {k: (s, d) for k, s, d in expected}
    assert ours == expected  # same order too (registration order as the reference)
    buffers = sorted(name for name, _ in model.named_buffers())
    assert buffers == manifest["buffers"]
    assert sum(p.numel() for p in model.parameters()) == manifest["num_parameters"] == 217_130_629


def test_official_architecture_facts():
    config = GeoTextConfig.official()
    assert (config.vision.image_res, config.vision.window_size, config.vision.depths) == (384, 12, (2, 2, 18, 2))
    assert (config.vision.embed_dim, config.vision.width, config.vision.grid) == (128, 1024, 12)
    assert (config.text.num_hidden_layers, config.text.fusion_layer, config.embed_dim) == (12, 6, 256)
    assert (config.k_test, config.max_tokens, config.max_words) == (256, 50, 50)
    assert GeoTextConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_tiny_model_shapes_and_modes():
    model = tiny_model()
    cfg = model.config
    pixels = torch.randn(2, 3, cfg.image_res, cfg.image_res)
    tokens = model.embed_image(pixels)
    assert tokens.shape == (2, 1 + cfg.vision.grid ** 2, cfg.vision.width)
    assert torch.allclose(tokens[:, 0], tokens[:, 1:].mean(dim=1), atol=1e-5)   # the mean token first
    ids = torch.randint(1000, 2000, (2, 9))
    mask = torch.ones_like(ids)
    text = model.embed_text(ids, mask)
    assert text.shape == (2, 9, cfg.text.hidden_size)
    feats = model.image_feat(tokens), model.text_feat(text)
    assert all(torch.allclose(f.norm(dim=-1), torch.ones(2)) for f in feats)
    assert model.itm_logits(text, mask, tokens).shape == (2, 2)
    box = model.predict_bbox(tokens, text, mask)
    assert box.shape == (2, 4) and bool(((box > 0) & (box < 1)).all())
    with pytest.raises(ValueError, match="32x32"):
        model.embed_image(torch.randn(1, 3, 16, 16))


def test_padding_does_not_change_the_text_features():
    model = tiny_model()
    ids = torch.randint(1000, 2000, (1, 6))
    padded = torch.cat([ids, torch.zeros(1, 4, dtype=torch.long)], dim=1)
    mask = torch.cat([torch.ones(1, 6), torch.zeros(1, 4)], dim=1).long()
    with torch.no_grad():
        a = model.text_feat(model.embed_text(ids, torch.ones_like(ids)))
        b = model.text_feat(model.embed_text(padded, mask))
    assert torch.allclose(a, b, atol=1e-5)


# -- preprocessing as the official eval -----------------------------------------------------------------
def test_pre_caption_matches_the_official_cleaning():
    assert pre_caption("In the CENTER, a big (white) building-block; roofs/trees: 'many'!") == \
        "in the center a big white building block roofs trees many"
    assert pre_caption("  <person> stands   here ~ #1  ") == "person stands here 1"
    assert pre_caption(" ".join(f"w{i}" for i in range(80)), 50).split() == [f"w{i}" for i in range(50)]
    with pytest.raises(ValueError):
        pre_caption(" ... !!! ")


def test_image_transform_is_bicubic_resize_and_clip_normalisation():
    rng = np.random.default_rng(0)
    image = Image.fromarray(rng.integers(0, 256, (50, 70, 3), dtype=np.uint8))
    out = ImageTransform(32)(image)
    expected = np.asarray(image.resize((32, 32), Image.BICUBIC), dtype=np.float32) / 255.0
    expected = (expected - np.array(CLIP_MEAN)) / np.array(CLIP_STD)
    assert out.shape == (3, 32, 32)
    assert np.allclose(out.permute(1, 2, 0).numpy(), expected, atol=1e-5)


def _roi_reference(feat: np.ndarray, box, out: int) -> np.ndarray:
    """torchvision's roi_align (aligned=False, sampling_ratio=-1, scale 1) written out scalar by scalar."""
    c, h, w = feat.shape
    x1, y1, x2, y2 = box
    rw, rh = max(x2 - x1, 1.0), max(y2 - y1, 1.0)
    bw, bh = rw / out, rh / out
    gw, gh = math.ceil(rw / out), math.ceil(rh / out)

    def bilinear(y, x):
        if y < -1.0 or y > h or x < -1.0 or x > w:
            return np.zeros(c)
        y, x = max(y, 0.0), max(x, 0.0)
        yl, xl = int(y), int(x)
        if yl >= h - 1:
            yl = yh = h - 1
            y = float(yl)
        else:
            yh = yl + 1
        if xl >= w - 1:
            xl = xh = w - 1
            x = float(xl)
        else:
            xh = xl + 1
        ly, lx = y - yl, x - xl
        return ((1 - ly) * (1 - lx) * feat[:, yl, xl] + (1 - ly) * lx * feat[:, yl, xh]
                + ly * (1 - lx) * feat[:, yh, xl] + ly * lx * feat[:, yh, xh])

    res = np.zeros((c, out, out))
    for ph in range(out):
        for pw in range(out):
            acc = np.zeros(c)
            for iy in range(gh):
                for ix in range(gw):
                    acc += bilinear(y1 + ph * bh + (iy + 0.5) * bh / gh, x1 + pw * bw + (ix + 0.5) * bw / gw)
            res[:, ph, pw] = acc / (gh * gw)
    return res


def test_roi_align_matches_torchvision_semantics():
    torch.manual_seed(0)
    feat = torch.randn(3, 5, 5, dtype=torch.float64)
    boxes = torch.tensor([[0.5, 1.0, 3.7, 4.2], [0.0, 0.0, 5.0, 5.0], [-0.8, 2.0, 1.0, 6.5], [2.0, 2.0, 2.3, 2.2],
                          [0.0, 0.0, 12.0, 3.0]], dtype=torch.float64)
    got = roi_align(feat, boxes, 5)
    for n, box in enumerate(boxes.tolist()):
        assert np.allclose(got[n].numpy(), _roi_reference(feat.numpy(), box, 5), atol=1e-10), box


# -- the official evaluation (Method/re_bbox.py itm_eval), an oracle for cgrs's metric ----------------------
def _numbered(labels) -> list[int]:
    seen: dict[str, int] = {}
    return [seen.setdefault(label, len(seen)) for label in labels]


def official_recalls(scores_t2i: np.ndarray, txt2img, img2building) -> dict[str, float]:
    """``img_r1/5/10`` as ``itm_eval`` prints them: a hit is any image of the text's building label;
    ``np.argsort(row)[::-1]`` order (ties: the higher index first)."""
    img_building = np.asarray(img2building)
    ranks = [np.where(img_building[np.argsort(row, kind="stable")[::-1]] == img_building[txt2img[q]])[0][0]
             for q, row in enumerate(scores_t2i)]
    return {f"img_r{k}": 100.0 * float(np.mean(np.asarray(ranks) < k)) for k in (1, 5, 10)}


def test_building_labels_reproduce_the_official_counter_quirk():
    ids = ["0001/a.jpeg", "0001/b.jpeg", "0001/c.jpeg", "0002/a.jpeg", "0002/b.jpeg", "0003/a.jpeg", "0001/z.jpeg",
           "0004/a.jpeg", "0004/b.jpeg"]
    # checked against Method/dataset/re_bbox_dataset.py re_eval_dataset run on these ids
    assert _numbered(building_labels(ids, off_by_one=True)) == [0, 0, 0, 0, 1, 1, 2, 3, 4]
    assert _numbered(building_labels(ids)) == [0, 0, 0, 1, 1, 2, 0, 3, 3]


@pytest.mark.parametrize("off_by_one", [False, True])
def test_cgrs_recall_equals_the_official_evaluation(off_by_one):
    rng = np.random.default_rng(3)
    ids = [f"{b:04d}/image-{i}.jpeg" for b in range(12) for i in range(rng.integers(1, 5))]
    labels = _numbered(building_labels(ids, off_by_one=off_by_one))
    txt2img = rng.integers(0, len(ids), 40).tolist()
    scores = np.round(rng.random((40, len(ids))), 1)       # coarse values: many ties
    relevant = [[i for i, lab in enumerate(labels) if lab == labels[t]] for t in txt2img]
    ours = recall_from_scores(scores, relevant, (1, 5, 10))
    theirs = official_recalls(scores, txt2img, labels)
    assert [ours.recalls[k] for k in (1, 5, 10)] == pytest.approx([theirs[f"img_r{k}"] for k in (1, 5, 10)])


# -- the registered encoder and rescorer ------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("geotext_ckpt"))


def _images(n: int, seed: int = 0) -> list[Image.Image]:
    rng = np.random.default_rng(seed)
    return [Image.fromarray(rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)) for _ in range(n)]


def test_registered_encoder_and_rescorer(tiny_ckpt):
    encoder = ENCODERS.create(f"geotext:{tiny_ckpt}", tokenizer=str(minilm_dir()), device="cpu", image_batch_size=3)
    images = _images(5)
    vectors = encoder.encode_images(images)
    assert vectors.shape == (5, encoder.dim) and vectors.dtype == np.float32
    assert np.allclose(np.linalg.norm(vectors, axis=1), 1, atol=1e-5)
    texts = encoder.encode_texts(["A big white building, with a parking lot!", "trees"])
    assert texts.shape == (2, encoder.dim)
    assert encoder.id.startswith("geotext:")

    rescorer = RESCORERS.create(f"geotext-itm:{tiny_ckpt}", tokenizer=str(minilm_dir()), device="cpu", batch_size=2)
    assert rescorer.runtime is encoder.runtime          # one loaded model for both stages
    scores = rescorer.rescore("a big white building with a parking lot", images)
    assert scores.shape == (5,) and np.isfinite(scores).all()
    # batched rescoring = one pair at a time = the model's ITM "match" logit on the eval inputs
    rt = rescorer.runtime
    with torch.no_grad():
        ids, mask = rt.tokenize(["a big white building with a parking lot"])
        text = rt.model.embed_text(ids, mask)
        one = [rt.model.itm_logits(text, mask, rt.model.embed_image(rt.pixels([im])))[0, 1].item() for im in images]
    assert np.allclose(scores, one, atol=1e-5)
    assert len(set(np.round(scores, 5))) > 1
    # image tokens are cached across queries (keyed by pixels), bounded by token_cache
    assert len(rescorer._cache) == 5
    assert np.allclose(rescorer.rescore("a big white building with a parking lot", images[::-1]), scores[::-1], atol=1e-5)
    small = RESCORERS.create(f"geotext-itm:{tiny_ckpt}", tokenizer=str(minilm_dir()), device="cpu", token_cache=2)
    assert np.allclose(small.rescore("a big white building with a parking lot", images + images[:1]),
                       list(scores) + [scores[0]], atol=1e-5)
    assert len(small._cache) == 2


def test_encoder_option_errors(tiny_ckpt, tmp_path):
    with pytest.raises(DataError, match="needs a checkpoint"):
        ENCODERS.create("geotext")
    with pytest.raises(DataError, match="unknown option 'tokenizr'"):
        ENCODERS.create(f"geotext:{tiny_ckpt}", tokenizr="x")
    with pytest.raises(ModelLoadError, match="not found"):
        ENCODERS.create(f"geotext:{tmp_path / 'missing.pth'}", tokenizer=str(minilm_dir()))
    with pytest.raises(ModelLoadError, match="tokenizer"):
        ENCODERS.create(f"geotext:{tiny_ckpt}", tokenizer=str(tmp_path / "no_tokenizer"), device="cpu")


# -- checkpoint formats -----------------------------------------------------------------------------------
def _fake_ruamel() -> dict[str, types.ModuleType]:
    """Modules named like ruamel.yaml's, so pickles reference ruamel.yaml.comments.CommentedMap etc."""
    comments = types.ModuleType("ruamel.yaml.comments")
    scalarfloat = types.ModuleType("ruamel.yaml.scalarfloat")

    class CommentedMap(dict):
        pass

    class CommentedSeq(list):
        pass

    class Format:
        pass

    class ScalarFloat(float):
        pass

    for cls, module in ((CommentedMap, comments), (CommentedSeq, comments), (Format, comments),
                        (ScalarFloat, scalarfloat)):
        cls.__module__, cls.__qualname__ = module.__name__, cls.__name__
        setattr(module, cls.__name__, cls)
    ruamel, yaml = types.ModuleType("ruamel"), types.ModuleType("ruamel.yaml")
    return {"ruamel": ruamel, "ruamel.yaml": yaml, "ruamel.yaml.comments": comments,
            "ruamel.yaml.scalarfloat": scalarfloat}


def _official_style_file(path, state):
    """A training-loop dict whose config is a ruamel-typed object (lists included), as the official saves."""
    modules = _fake_ruamel()
    saved = {name: sys.modules.get(name) for name in modules}
    sys.modules.update(modules)
    try:
        comments, scalar = modules["ruamel.yaml.comments"], modules["ruamel.yaml.scalarfloat"]
        config = comments.CommentedMap(image_res=384, k_test=256, temp=scalar.ScalarFloat(0.07),
                                       train_file=comments.CommentedSeq(["train.json"]),
                                       optimizer=comments.CommentedMap(opt="adamW", lr=scalar.ScalarFloat(3e-5)))
        config.fa = comments.Format()
        config["train_file"].ca = comments.Format()
        torch.save({"model": state, "optimizer": {"state": {}, "param_groups": []}, "lr_scheduler": {},
                    "config": config, "epoch": 0}, path)
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def test_official_training_dict_with_ruamel_config_loads_without_ruamel(tmp_path):
    model = tiny_model()
    file = tmp_path / "official_style.pth"
    _official_style_file(file, model.state_dict())
    assert "ruamel.yaml.comments" not in sys.modules
    with pytest.raises(pickle.UnpicklingError):   # what a plain weights-only load does with it
        torch.load(file, weights_only=True)
    loaded = ckpt.load_checkpoint(file)
    assert loaded.config == {"image_res": 384, "k_test": 256, "temp": 0.07, "train_file": ["train.json"],
                             "optimizer": {"opt": "adamW", "lr": 3e-5}}
    assert type(loaded.config["temp"]) is float and type(loaded.config["train_file"]) is list
    fresh = GeoTextModel(model.config)
    ckpt.load_into(fresh, loaded.state_dict)
    for key, value in model.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key


def test_bare_and_wrapped_state_dicts_load(tmp_path):
    model = tiny_model()
    state = model.state_dict()
    torch.save(state, tmp_path / "bare.pth")
    torch.save({"model": {f"module.{k}": v for k, v in state.items()}}, tmp_path / "ddp.pth")
    for name in ("bare.pth", "ddp.pth"):
        fresh = GeoTextModel(model.config)
        ckpt.load_into(fresh, ckpt.load_checkpoint(tmp_path / name).state_dict)
        assert torch.equal(fresh.itm_head[3].weight, model.itm_head[3].weight)
    # derived buffers may be absent: they are rebuilt identically
    lean = {k: v for k, v in state.items() if not k.endswith(("relative_position_index", "attn_mask", "position_ids"))}
    fresh = GeoTextModel(model.config)
    ckpt.load_into(fresh, lean)
    assert torch.equal(fresh.state_dict()["vision_encoder.layers.0.blocks.1.attn_mask"],
                       state["vision_encoder.layers.0.blocks.1.attn_mask"])


def test_mismatched_state_dict_is_refused_with_the_keys(tmp_path):
    model = tiny_model()
    state = dict(model.state_dict())
    state.pop("itm_head.3.weight")
    state["extra.weight"] = torch.zeros(1)
    state["vision_proj.weight"] = torch.zeros(3, 3)
    with pytest.raises(ModelLoadError) as info:
        ckpt.load_into(GeoTextModel(model.config), state, "checkpoint x.pth")
    message = str(info.value)
    assert "itm_head.3.weight" in message and "extra.weight" in message and "vision_proj.weight" in message


class _Evil:
    def __reduce__(self):
        return (print, ("this must never run",))


def test_unknown_globals_are_refused_and_the_message_names_the_trust_flag(tmp_path):
    file = tmp_path / "evil.pth"
    torch.save({"model": {"temp": torch.tensor(0.07)}, "config": _Evil()}, file)
    with pytest.raises(ModelLoadError) as info:
        ckpt.load_checkpoint(file)
    assert "builtins.print" in str(info.value) and "trust_checkpoint=True" in str(info.value)
    assert "weights_only=False" in str(info.value) and "--set trust_checkpoint=true" in str(info.value)


def test_our_checkpoints_carry_their_config(tmp_path):
    file = save_tiny_checkpoint(tmp_path)
    loaded = ckpt.load_checkpoint(file)
    assert loaded.geotext_config == tiny_model().config
    torch.load(file, weights_only=True)   # plain types only


def test_geotext_json_config_option(tmp_path):
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(GeoTextConfig.tiny().to_dict()))
    from cgrs.encoders.geotext.encoder import resolve_config

    assert resolve_config(str(cfg), None) == GeoTextConfig.tiny()
    assert resolve_config(None, None) == GeoTextConfig.official()
    with pytest.raises(ModelLoadError, match="not found"):
        resolve_config(str(tmp_path / "nope.json"), None)


def test_pre_caption_error_names_the_query(tiny_ckpt):
    encoder = ENCODERS.create(f"geotext:{tiny_ckpt}", tokenizer=str(minilm_dir()), device="cpu")
    with pytest.raises(DataError, match="query 1"):
        encoder.encode_texts(["fine text", "?!"])
