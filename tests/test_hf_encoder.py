import numpy as np
import pytest
from PIL import Image

from cgrs.encoders import ENCODERS
from cgrs.errors import ModelLoadError


def test_tiny_clip_from_local_folder(tiny_clip, demo_dir):
    encoder = ENCODERS.create(f"hf:{tiny_clip}", device="cpu")
    images = [Image.open(p).convert("RGB") for p in sorted((demo_dir / "images").iterdir())[:3]]
    iv = encoder.encode_images(images)
    tv = encoder.encode_texts(["a red roof", "a wide river with trees on both sides"])
    assert iv.shape == (3, 16) and tv.shape == (2, 16) and encoder.dim == 16
    assert np.allclose(np.linalg.norm(iv, axis=1), 1, atol=1e-5)
    assert np.allclose(np.linalg.norm(tv, axis=1), 1, atol=1e-5)
    again = ENCODERS.create(f"hf:{tiny_clip}", device="cpu")
    assert again.id == encoder.id and np.allclose(again.encode_images(images), iv, atol=1e-6)


def test_tiny_siglip_from_local_folder(tmp_path, minilm_path, demo_dir):
    import torch
    from transformers import BertTokenizerFast, SiglipConfig, SiglipImageProcessor, SiglipModel, SiglipProcessor

    tokenizer = BertTokenizerFast.from_pretrained(str(minilm_path))
    config = SiglipConfig(
        text_config=dict(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=16, pad_token_id=tokenizer.pad_token_id,
                         bos_token_id=tokenizer.cls_token_id, eos_token_id=tokenizer.sep_token_id),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=32, patch_size=8),
    )
    torch.manual_seed(0)
    SiglipModel(config).save_pretrained(tmp_path)
    SiglipProcessor(image_processor=SiglipImageProcessor(size={"height": 32, "width": 32}),
                    tokenizer=tokenizer).save_pretrained(tmp_path)
    encoder = ENCODERS.create(f"hf:{tmp_path}", device="cpu")
    image = Image.open(next((demo_dir / "images").iterdir())).convert("RGB")
    assert encoder.encode_images([image]).shape == (1, 32)
    assert encoder.encode_texts(["a short text", "a somewhat longer text about a harbour"]).shape == (2, 32)


def test_missing_model_folder_is_a_clear_error(tmp_path):
    with pytest.raises(ModelLoadError, match="absent"):     # the culprit is named, at once (no hub retries)
        ENCODERS.create(f"hf:{tmp_path / 'absent'}")


# -- the id names the weights: a changed weight file is a new id (the embedding store never goes stale) ---
def _reseed(folder, seed: int) -> None:
    import torch
    from transformers import CLIPModel

    torch.manual_seed(seed)
    CLIPModel(CLIPModel.config_class.from_pretrained(folder)).save_pretrained(folder)


def test_folder_id_follows_the_weight_files_content(tiny_clip, tmp_path):
    import os
    import shutil

    folder = tmp_path / "clip"
    shutil.copytree(tiny_clip, folder)
    first = ENCODERS.create(f"hf:{folder}", device="cpu").id
    weights = next(folder.glob("*.safetensors"))
    os.utime(weights, (1, 1))  # a touched file is the same weights: same id
    assert ENCODERS.create(f"hf:{folder}", device="cpu").id == first
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)  # the same files elsewhere: same digest
    assert ENCODERS.create(f"hf:{copy}", device="cpu").id.rpartition("@")[2] == first.rpartition("@")[2]
    _reseed(folder, 1)  # retrained in place, same file names and sizes
    assert ENCODERS.create(f"hf:{folder}", device="cpu").id != first


HUB_CHILD = r"""
import sys
from pathlib import Path
from cgrs.encoders import ENCODERS

refs = Path(sys.argv[1]) / "models--cgrs-test--tiny-clip" / "refs" / "main"
ids = []
for commit in sys.argv[2:]:
    refs.write_text(commit)
    ids.append(ENCODERS.create("hf:cgrs-test/tiny-clip", device="cpu").id)
print("\n".join(ids))
"""


def test_hub_id_includes_the_resolved_commit(tiny_clip, tmp_path):
    """A hub id resolves to a commit; new weights pushed under the same name (a new commit) are a new id.
    The hub is a local hub cache (the layout huggingface_hub writes), loaded offline in a child process
    so that the cache location is read from the environment as it is for a user."""
    import os
    import shutil
    import subprocess
    import sys

    cache = tmp_path / "hub"
    repo = cache / "models--cgrs-test--tiny-clip"
    old, new = "a" * 40, "b" * 40
    shutil.copytree(tiny_clip, repo / "snapshots" / old)
    shutil.copytree(tiny_clip, repo / "snapshots" / new)
    _reseed(repo / "snapshots" / new, 1)
    (repo / "refs").mkdir()
    env = os.environ | {"HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", HUB_CHILD, str(cache), old, old, new], env=env, text=True,
                          capture_output=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    first, again, pushed = done.stdout.split()
    assert first == again == f"hf:cgrs-test/tiny-clip@{old}"
    assert pushed == f"hf:cgrs-test/tiny-clip@{new}"


def test_fingerprint_helper(tmp_path):
    from types import SimpleNamespace

    from cgrs.fingerprint import folder_digest, weights_fingerprint

    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "model.safetensors").write_bytes(b"one")
    (tmp_path / "m" / "notes.txt").write_text("not a weight")
    before = folder_digest(tmp_path / "m")
    (tmp_path / "m" / "notes.txt").write_text("edited notes")
    assert folder_digest(tmp_path / "m") == before
    (tmp_path / "m" / "model.safetensors").write_bytes(b"two")
    assert folder_digest(tmp_path / "m") != before
    assert weights_fingerprint(tmp_path / "m" / "model.safetensors") != weights_fingerprint(tmp_path / "m")
    assert weights_fingerprint("org/model", loaded=SimpleNamespace(config=SimpleNamespace(_commit_hash="c0ffee"))) == "c0ffee"
    assert weights_fingerprint("org/never-downloaded").startswith("unresolved-")
