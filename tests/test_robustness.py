"""Retrieval under corruption end to end: the embedded default on real demo images, API and CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from cgrs.cli import app
from cgrs.data import read_captions_jsonl
from cgrs.data.corrupt import Corruption, corrupt_dataset
from cgrs.pipeline import Pipeline, PipelineConfig, evaluate, evaluate_corruptions
from cgrs.pipeline.robustness import RobustnessReport, relative_drop
from cgrs.report.plots import robustness as plot_robustness


@pytest.fixture(scope="module")
def tiny_dir(small_gallery, tmp_path_factory):
    """A captions JSONL folder with the first 9 real demo images of the small gallery (3 classes x 3)."""
    root = tmp_path_factory.mktemp("tiny")
    (root / "images").mkdir()
    records = [json.loads(line) for line in (small_gallery / "captions.jsonl").read_text().splitlines()][:9]
    for record in records:
        (root / record["image"]).write_bytes((small_gallery / record["image"]).read_bytes())
    (root / "captions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return root


@pytest.fixture(scope="module")
def tiny(tiny_dir):
    return read_captions_jsonl(tiny_dir)


def test_relative_drop_by_hand():
    assert relative_drop({1: 50.0, 5: 80.0}, {1: 25.0, 5: 80.0}) == pytest.approx(25.0)   # (50% + 0%) / 2
    assert relative_drop({1: 0.0, 5: 40.0}, {1: 10.0, 5: 50.0}) == pytest.approx(-25.0)   # K with clean 0 left out
    report = RobustnessReport("d", (1,), {"strict": {"coarse": {1: 40.0}}},
                              {Corruption("fog", 1): {"strict": {"coarse": {1: 30.0}}},
                               Corruption("fog", 5): {"strict": {"coarse": {1: 10.0}}}})
    assert report.drop("strict", "coarse") == pytest.approx(50.0)
    assert "| fog | 5 | 10.00 | 75.0 |" in report.markdown()


def test_robustness_markdown_is_plain_text():
    """Plain markdown, whatever prints it: no rich markup, no escape codes, every table row one line
    with its table's number of cells."""
    clean = {"strict": {"coarse": {1: 40.0, 5: 70.0}, "reranked": {1: 45.0, 5: 72.0}}}
    report = RobustnessReport("d", (1, 5), clean, {Corruption("fog", s): clean for s in (1, 2)})
    text = report.markdown()
    assert "\x1b" not in text and "[bold" not in text and "[/" not in text
    tables = [block.splitlines() for block in text.split("\n\n") if block.startswith("|")]
    assert len(tables) == 2
    for rows in tables:
        assert len({row.count("|") for row in rows}) == 1, rows


def test_evaluate_corruptions_keeps_clean_and_corrupted_apart(tiny, tmp_path):
    pipe = Pipeline(PipelineConfig(cache_dir=tmp_path / "cache"))
    specs = [Corruption("occlusion", 5), Corruption("gaussian_noise", 5)]
    report = evaluate_corruptions(pipe, tiny, specs, ks=(1, 5))
    clean = evaluate(pipe, tiny, (1, 5), directions=("text_to_image",))
    for protocol, stages in clean.results["text_to_image"].items():
        assert {s: dict(r.recalls) for s, r in stages.items()} == report.clean[protocol]
    assert list(report.corrupted) == specs
    assert set(report.clean["strict"]) == {"coarse", "reranked"}
    # the corrupted images were embedded and captioned under their own keys: a rerun needs nothing new
    for spec in specs:
        noisy = corrupt_dataset(tiny, spec, tmp_path / "cache" / "corrupted")
        assert not {i.key for i in noisy.images} & {i.key for i in tiny.images}
        assert pipe.pending_embeddings(noisy.images) == 0
        assert not pipe.caption_store.missing([i.key for i in noisy.images], pipe.captioner.id, pipe.captioner.prompt_hash)
    data = report.to_json()
    assert set(data["corrupted"]) == {"occlusion:5", "gaussian_noise:5"}
    mean = data["relative_drop_percent"]["strict"]["reranked"]["mean"]
    assert np.isnan(mean) or mean == pytest.approx(np.nanmean(
        [data["relative_drop_percent"]["strict"]["reranked"][s.label] for s in specs]), abs=1e-3)
    table = report.markdown()
    assert "| clean | - |" in table and "| occlusion | 5 |" in table and "| **all** |" in table
    plot_robustness(report, tmp_path / "robustness.png", "strict")
    assert (tmp_path / "robustness.png").stat().st_size > 10_000
    pipe.close()


def test_cli_evaluate_corrupt_prints_the_table_and_writes_json(tiny_dir, tmp_path):
    out = tmp_path / "r.json"
    args = ["evaluate", "--data", str(tiny_dir), "--cache-dir", str(tmp_path / "c"), "--ks", "1,5",
            "--corrupt", "jpeg:5,contrast:4", "--output-json", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "| jpeg | 5 |" in result.output and "| contrast | 4 |" in result.output
    data = json.loads(out.read_text())
    assert data["direction"] == "text_to_image" and set(data["corrupted"]) == {"jpeg:5", "contrast:4"}
    assert set(data["clean"]) == {"sentence", "strict"} and set(data["clean"]["strict"]["coarse"]) == {"R@1", "R@5"}


def test_cli_rejects_a_bad_corruption_before_any_work(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cgrs", "evaluate", "--cache-dir", str(tmp_path / "c"),
                           "--corrupt", "fog:3,snow"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "error: --corrupt: unknown corruption 'snow'; allowed: gaussian_noise" in proc.stderr
    assert not (tmp_path / "c").exists()   # nothing was built or written
