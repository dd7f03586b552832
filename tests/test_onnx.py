"""The ONNX Runtime towers against torch, and the graph cache.

Each tower's ONNX graph (the lite image tower with its views and head, the lite text tower, the ``minilm``
sentence vectors) is compared with the torch reference on the real demo images and captions (cosine
>= 0.9999 each: what keeps the encoder ids and the stored embeddings valid); the ``tokenizers`` ids with
transformers'; one MiniLM session serves both text consumers; a stale, damaged or unwritable graph cache
still gives the right graph.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cgrs import onnx_cache
from cgrs.data import load_image
from cgrs.encoders.lite import LiteEncoder
from cgrs.text import TEXT_ENCODERS
from cgrs.text.minilm import MAX_LENGTH, OnnxMiniLM, packaged_minilm_path, tokenize

DEMO = Path(__file__).resolve().parent.parent / "src" / "cgrs" / "assets" / "demo"
LONG = " ".join(["a large white building with a parking lot on its right"] * 40)   # over 256 tokens


def demo_captions(n: int = 64) -> list[str]:
    lines = (DEMO / "captions.jsonl").read_text(encoding="utf-8").splitlines()
    return [c for line in lines for c in json.loads(line)["captions"]][:n] + ["", LONG]


@pytest.fixture(scope="module")
def encoder() -> LiteEncoder:
    return LiteEncoder(device="cpu", precision="fp32")


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    return (a * (b / np.linalg.norm(b, axis=1, keepdims=True))).sum(1)


def test_image_tower_matches_torch(encoder):
    images = [load_image(p) for p in sorted((DEMO / "images").glob("*.jpg"))[:12]]
    onnx = encoder.encode_images(images)
    torch_fp32 = encoder.embed_image_features(encoder.image_backbone.features(images, encoder.config.views))
    assert onnx.shape == (12, encoder.dim) and cosines(onnx, torch_fp32).min() >= 0.9999
    np.testing.assert_array_equal(encoder.encode_images(encoder.prepare_images(images)), onnx)


def test_text_tower_matches_torch(encoder):
    texts = demo_captions()
    onnx = encoder.encode_texts(texts)
    torch_fp32 = encoder.embed_text_features(encoder.text_backbone.features(texts))
    assert cosines(onnx, torch_fp32).min() >= 0.9999


def test_minilm_sentence_vectors_match_sentence_transformers():
    texts = demo_captions()
    onnx = TEXT_ENCODERS.create("minilm", device="cpu")
    st = TEXT_ENCODERS.create(f"st:{packaged_minilm_path()}", device="cpu")
    got, ref = onnx.encode(texts), st.encode(texts)
    assert got.shape == ref.shape == (len(texts), 384) and cosines(got, ref).min() >= 0.9999
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)
    assert onnx.id.startswith("minilm:all-MiniLM-L6-v2@") and onnx.encode([]).shape == (0, 384)


def test_tokenizer_ids_match_transformers():
    """Same ids and mask as transformers' tokenizer, truncated at 256 tokens, padded to the longest."""
    from transformers import AutoTokenizer

    texts = demo_captions(16) + ["Ünïcode   spaces\tand CAPITALS", "  leading and trailing  "]
    ref = AutoTokenizer.from_pretrained(str(packaged_minilm_path()))(texts, padding=True, truncation=True,
                                                                     max_length=MAX_LENGTH, return_tensors="np")
    ids, mask = tokenize(texts)
    assert ids.shape[1] == MAX_LENGTH
    np.testing.assert_array_equal(ids, ref["input_ids"])
    np.testing.assert_array_equal(mask, ref["attention_mask"])


def test_one_minilm_session_serves_both_text_consumers(encoder, monkeypatch):
    """One session, and one forward pass for a query both read (the lite text tower, then the sentence encoder)."""
    from cgrs.text import minilm

    encoder.encode_texts(["a beach"])
    sentence = TEXT_ENCODERS.create("minilm")
    assert sentence.model.session is OnnxMiniLM().session
    texts = ["a river with a bridge", "a dense forest"]
    fresh = sentence.encode(texts + ["another"])[:2]
    calls = []
    monkeypatch.setattr(minilm, "tokenize", lambda batch, folder=None: calls.append(batch) or tokenize(batch, folder))
    encoder.encode_texts(texts)
    np.testing.assert_allclose(sentence.encode(texts), fresh, atol=1e-6)
    assert len(calls) == 1


def test_graphs_are_written_once_and_rebuilt_when_stale_or_damaged(tmp_path):
    """A tiny real graph: cached with its sidecar, reused, rebuilt for other weights, another recipe or a
    damaged file; exported in memory where the folder cannot be written."""
    import torch

    exports: list[int] = []
    linear = torch.nn.Linear(3, 2)

    def export() -> bytes:
        exports.append(1)
        return onnx_cache.export_graph(linear, (torch.zeros(1, 3),), ["x"], ["y"], [linear])

    weights = tmp_path / "weights.bin"
    weights.write_bytes(b"one")
    folder = tmp_path / "models"

    def load(recipe=None) -> bytes:
        return onnx_cache.graph_bytes(folder, "tiny", recipe or {"v": 1}, [weights], export)

    first = load()
    assert len(exports) == 1 and (folder / "tiny.onnx").read_bytes() == first
    assert json.loads((folder / "tiny.json").read_text())["graph_sha256"]
    assert load() == first and len(exports) == 1                    # reused
    load({"v": 2})
    assert len(exports) == 2                                        # another recipe
    weights.write_bytes(b"two")
    load({"v": 2})
    assert len(exports) == 3                                        # other weights
    (folder / "tiny.onnx").write_bytes(first[:100])
    assert load({"v": 2}) == first and len(exports) == 4            # damaged: rebuilt
    (folder / "tiny.json").write_text("[not a sidecar")
    load({"v": 2})
    assert len(exports) == 5

    locked = tmp_path / "file-not-folder"
    locked.write_text("")
    data = onnx_cache.graph_bytes(locked / "models", "tiny", {"v": 1}, [weights], export)   # cannot be written
    assert data == first and not (locked / "models").exists()


def test_lite_graphs_live_in_the_given_cache_dir(tmp_path, monkeypatch):
    """``cache_dir`` puts the graphs in ``<cache_dir>/models`` (``CGRS_MODELS_DIR`` unset); a new process-level
    cache entry per folder."""
    import onnxruntime

    monkeypatch.delenv("CGRS_MODELS_DIR", raising=False)
    text = LiteEncoder(device="cpu", precision="fp32", cache_dir=tmp_path)
    session = text.text_session
    assert isinstance(session, onnxruntime.InferenceSession)
    names = sorted(p.name for p in (tmp_path / "models").iterdir())
    assert [n for n in names if n.startswith("lite-text-")] and all(n.endswith((".onnx", ".json")) for n in names)


def test_dihedral_views_are_torch_rot90s():
    """The views the graphs take (flips and transposes) are the quarter turns and flips the heads were trained on."""
    import torch

    from cgrs.encoders.lite import dihedral

    x = torch.arange(2 * 3 * 4 * 4, dtype=torch.float32).reshape(2, 3, 4, 4)
    for view in range(8):
        ref = torch.rot90(torch.flip(x, dims=(3,)) if view >= 4 else x, k=view % 4, dims=(2, 3))
        assert torch.equal(dihedral(x, view), ref), view
