"""Parts that delegate to a well-kept library keep the behaviour they had: the server's LRU
(cachetools), recall of an approximate index (faiss.contrib.evaluation), the lite model card
(a Jinja2 template), prompt files read through cgrs.io."""

from __future__ import annotations

import numpy as np
import pytest

from cgrs.errors import DataError


def test_lru_cache_evicts_the_least_recently_used_and_counts():
    from cgrs.server.service import LRUCache

    cache: LRUCache[int] = LRUCache(2)
    cache.put("a", 1)
    cache.put("b", 2)
    assert cache.get("a") == 1              # "a" is now the most recent
    cache.put("c", 3)                       # evicts "b"
    assert cache.get("b") is None and cache.get("c") == 3 and len(cache) == 2
    assert cache.peek("a") == 1 and cache.peek("zzz") is None
    assert cache.stats() == {"entries": 2, "size": 2, "hits": 2, "misses": 1}   # peek counts nothing
    cache.put("a", 10)                      # overwrite keeps the size
    assert cache.get("a") == 10 and len(cache) == 2
    off = LRUCache(0)
    off.put("a", 1)
    assert off.get("a") is None and len(off) == 0 and off.stats()["misses"] == 1


def _recall_by_definition(found, truth, k):
    k = min(k, truth.shape[1])
    return float(np.mean([len(set(f[:k].tolist()) & set(t[:k].tolist()) - {-1}) for f, t in zip(found, truth)]) / k)


def test_recall_at_k_is_the_mean_top_k_intersection():
    from cgrs.index import recall_at_k

    rng = np.random.default_rng(0)
    truth = np.stack([rng.permutation(50)[:10] for _ in range(30)])
    found = truth.copy()
    found[:, 7:] = rng.integers(0, 50, size=(30, 3))
    found[::4, -2:] = -1                    # an index that could not fill its list pads with -1
    for k in (1, 5, 10, 25):
        assert recall_at_k(found, truth, k) == pytest.approx(_recall_by_definition(found, truth, k))
    padded_truth = truth.copy()
    padded_truth[:, -1] = -1
    assert recall_at_k(found, padded_truth, 10) == pytest.approx(_recall_by_definition(found, padded_truth, 10))
    assert recall_at_k(truth, truth, 10) == 1.0
    assert recall_at_k(found[:0], truth[:0], 10) == 1.0


def _card_inputs(with_val: bool):
    from cgrs.training.lite import LiteTrainConfig

    rec = {"R@1": 16.1904, "R@5": 60.7619, "R@10": 92.5714}
    val = {"images": 210, "queries": 1050, "recall": {p: {"t2i": rec, "i2t": rec} for p in ("strict", "sentence")},
           "strict_ceiling": {"t2i": rec, "i2t": rec}}
    result = {"train_images": 1680, "train_captions": 8400, "temperature": 0.0464, "train_seconds": 118.0,
              "machine": "x86_64, torch threads 2", "feature_seconds": 17.2, "val": val if with_val else None}
    cfg = LiteTrainConfig(data="ucm_captions", output="out", command="cgrs train --data ucm_captions",
                          val_split="val" if with_val else None)
    return cfg, result


def test_model_card_template_renders_every_section():
    from cgrs.training.lite import model_card

    card = model_card(*_card_inputs(True))
    assert card.startswith("# lite: the embedded default dual encoder of cgrs\n")
    assert "(linear + MLP 256 -> 256-d, L2-normalised); 4 independently seeded pairs of heads" in card
    assert "\n    cgrs train --data ucm_captions\n" in card
    assert "| lr | 0.0005 |\n| weight_decay | 0.5 |" in card
    assert "| strict | text-to-image | 16.19 | 60.76 | 92.57 |" in card
    assert "one query is 0.10 points" in card and "about 1.1 points" in card
    assert card.endswith("R@10 92.57.\n")
    short = model_card(*_card_inputs(False))
    assert "## Validation" not in short and short.endswith("(cached after the first run).\n")


def test_prompt_files_are_read_with_errors_that_name_them(tmp_path):
    from cgrs.captioners import PAPER_PROMPT, resolve_prompt

    assert resolve_prompt(None) == PAPER_PROMPT
    (tmp_path / "p.txt").write_text("  Describe the roofs.\n", encoding="utf-8")
    assert resolve_prompt(f"@{tmp_path / 'p.txt'}") == "Describe the roofs."
    assert resolve_prompt(str(tmp_path / "p.txt")) == "Describe the roofs."
    assert resolve_prompt("Describe the roads.") == "Describe the roads."
    with pytest.raises(DataError, match="prompt file not found: .*missing.txt"):
        resolve_prompt(f"@{tmp_path / 'missing.txt'}")
    (tmp_path / "bad.txt").write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(DataError, match="cannot read prompt file .*bad.txt"):
        resolve_prompt(f"@{tmp_path / 'bad.txt'}")
