import numpy as np

from cgrs.text import TEXT_ENCODERS

TEXTS = ["many buildings and green trees are in a dense residential area", "a plane is parked at the airport", ""]


def test_packaged_minilm_and_local_folder_agree(minilm_path):
    default = TEXT_ENCODERS.create("minilm")
    by_path = TEXT_ENCODERS.create(f"st:{minilm_path}")
    a, b = default.encode(TEXTS), by_path.encode(TEXTS)
    assert a.shape == (3, 384) and a.dtype == np.float32
    assert np.allclose(np.linalg.norm(a, axis=1), 1, atol=1e-5)
    assert np.allclose(a, b, atol=1e-5)         # ONNX Runtime (minilm) and sentence-transformers (st:)
    assert default.id.startswith("minilm:all-MiniLM-L6-v2@")
    assert default.encode([]).shape == (0, 384)


def test_bert_mean_pooling_matches_sentence_transformers(minilm_path):
    """The paper's BERT + mean pooling loads the same way; on MiniLM it equals the ST pipeline."""
    mean = TEXT_ENCODERS.create(f"bert-mean:{minilm_path}")
    st = TEXT_ENCODERS.create("minilm")
    assert np.allclose(mean.encode(TEXTS[:2]), st.encode(TEXTS[:2]), atol=1e-5)
    sims = st.encode(TEXTS[:2]) @ st.encode(["dense residential area with many buildings and trees"]).T
    assert sims[0, 0] > sims[1, 0]
