"""The miss breakdown of bench/bench_errors.py: hand-checked cases and the ceiling oracle."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _module():
    sys.path.insert(0, str(BENCH))   # the script imports its sibling `common`
    try:
        spec = importlib.util.spec_from_file_location("bench_errors", BENCH / "bench_errors.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(str(BENCH))


def test_breakdown_splits_hits_same_class_and_other_class_misses():
    errors = _module()
    classes = np.array(["a", "a", "b", "b"])
    own = np.array([0, 1, 2, 3])
    top1 = np.array([0, 0, 1, 3])   # hit, same-class miss, other-class miss, hit
    assert errors.breakdown(top1, own, classes) == {"hit": 50.0, "same class": 25.0, "other class": 25.0}


def test_per_query_ceiling_matches_the_strict_ceiling_and_classes_come_from_the_jsonl(ucm_dir):
    from cgrs.data import read_captions_jsonl
    from cgrs.metrics.ceiling import strict_ceiling

    errors = _module()
    data = read_captions_jsonl(ucm_dir, split="val")
    best = errors.per_query_ceiling(data)
    assert best.shape == (len(data.queries),) and best.max() == 1.0 and best.min() == 0.0
    assert abs(100 * best.mean() - strict_ceiling(data, (1,))[1]) < 1e-9
    assert round(100 * best.mean(), 2) == 40.0   # the maximum achievable strict R@1 on UCM val
    classes = errors.image_classes(ucm_dir, data)
    assert len(set(classes)) == 21 and classes[0] == "agricultural"
