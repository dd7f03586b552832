"""What `cgrs search` prints: text as data (issue 18.3), output that survives a pipe (19.4), the alpha and
where it came from (19.2), each hit's file (19.1), --version (19.5)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import DEMO, run_cli

LONG = "A beach [/INST] with [red]waves[/red] and [bold]x[/b] " + "and a very long tail of words " * 6


@pytest.fixture(scope="module")
def gallery(tmp_path_factory) -> tuple[Path, Path]:
    """Three demo images (one named with brackets) and a cache whose caption store holds a caption with
    markup-like brackets for each: what a VLM that leaks [/INST] would leave."""
    from cgrs import Retriever
    from cgrs.captioners.base import CaptionOutcome

    root = tmp_path_factory.mktemp("brackets")
    folder = root / "g"
    folder.mkdir()
    for name, target in (("beach80.jpg", "x[b].jpg"), ("river80.jpg", "river80.jpg"), ("forest80.jpg", "forest80.jpg")):
        shutil.copy(DEMO / "images" / name, folder / target)
    cache = root / "cache"
    with Retriever(cache_dir=cache) as retriever:
        retriever.index(folder, progress=False)
        captioner, store = retriever.pipeline.captioner, retriever.pipeline.caption_store
        for image in retriever.gallery.images:
            store.put(captioner.id, captioner.prompt_hash, CaptionOutcome(image.key, text=LONG), image.image_id)
    return folder, cache


def test_brackets_in_captions_and_ids_print_literally(gallery):
    folder, cache = gallery
    result = run_cli(["search", "a beach", "--data", folder, "--cache-dir", cache, "-k", "3"])
    assert result.code == 0, result.output
    assert "x[b]" in result.stdout and "[/INST]" in result.stdout and "[red]waves[/red]" in result.stdout


def test_piped_output_keeps_every_column_whole(gallery):
    folder, cache = gallery
    proc = subprocess.run([sys.executable, "-m", "cgrs", "search", "a beach", "--data", str(folder), "--cache-dir",
                           str(cache), "-k", "3"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert LONG.strip() in proc.stdout          # the whole first line of the caption, not cut at 80 columns
    assert "alpha 1 (calibrated for caption transfer: captions do not change the order)" in proc.stdout


def test_json_names_each_file_and_the_alpha(gallery):
    folder, cache = gallery
    result = run_cli(["search", "a beach", "--data", folder, "--cache-dir", cache, "-k", "2", "--json"])
    answer = json.loads(result.stdout)
    assert answer["alpha"] == 1.0 and "calibrated" in answer["alpha_source"]
    assert all(Path(h["path"]).is_file() and Path(h["path"]).is_absolute() for h in answer["hits"])
    assert answer["hits"][0]["caption"] == LONG


def test_more_results_than_the_reranked_top_k_follow_in_coarse_order(gallery):
    folder, cache = gallery
    answer = json.loads(run_cli(["search", "a beach", "--data", folder, "--cache-dir", cache, "--top-k", "1", "-k", "3",
                                 "--alpha", "0.3", "--json"]).stdout)
    assert len(answer["hits"]) == 3 and answer["hits"][0]["final_score"] is not None
    assert [h["final_score"] for h in answer["hits"][1:]] == [None, None]
    assert [h["coarse_rank"] for h in answer["hits"][1:]] == [2, 3]


def test_version():
    result = run_cli(["--version"])
    assert result.code == 0 and result.stdout.startswith("cgrs ")
