"""``train_geotext`` on a tiny GeoText-format train.json: it trains, checkpoints, and resumes exactly."""

from __future__ import annotations

import json

import pytest
import torch

from cgrs.encoders import ENCODERS
from cgrs.errors import DataError
from cgrs.training.geotext import GeoTextTrainConfig, _Run, train_geotext
from cgrs.training.geotext_data import EpochSampler, read_train_json
from test_geotext_helpers import make_train_folder, minilm_dir, one_thread, save_tiny_checkpoint  # noqa: F401


@pytest.fixture(scope="module")
def train_file(tmp_path_factory):
    return make_train_folder(tmp_path_factory.mktemp("geotext_train"), buildings=3, images_per_building=2, captions=2)


@pytest.fixture(scope="module")
def init_ckpt(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("geotext_init"))


def _config(train_file, init_ckpt, output, **overrides) -> GeoTextTrainConfig:
    values = dict(data=train_file, output=output, init_checkpoint=init_ckpt, tokenizer=str(minilm_dir()),
                  batch_size=4, num_workers=0, device="cpu", seed=3, save_every=2, log_every=1, lr=1e-4)
    values.update(overrides)
    return GeoTextTrainConfig(**values)


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_train_then_resume_reproduces_an_uninterrupted_run(train_file, init_ckpt, tmp_path):
    # 12 records, batch 4 -> 3 optimiser steps per epoch; 2 epochs -> 6 steps
    calls = []
    straight = train_geotext(_config(train_file, init_ckpt, tmp_path / "straight", epochs=2),
                             progress=lambda stage, done, total: calls.append((stage, done, total)))
    assert straight["steps"] == straight["total_steps"] == 6 and straight["epochs_done"] == 2
    assert calls[-1] == ("train", 6, 6)
    assert set(straight["losses"]) >= {"itc", "itm", "grounding", "total"}
    log = [json.loads(line) for line in (tmp_path / "straight" / "train_log.jsonl").read_text().splitlines()]
    assert [entry["step"] for entry in log] == [1, 2, 3, 4, 5, 6]
    assert (tmp_path / "straight" / "checkpoint_epoch0.pth").is_file()

    first = train_geotext(_config(train_file, init_ckpt, tmp_path / "resumed", epochs=2, max_steps=4))
    assert first["steps"] == 4                     # stopped mid-epoch 1, one batch into it
    again = train_geotext(_config(train_file, init_ckpt, tmp_path / "resumed", epochs=2))
    assert again["steps"] == 6
    a, b = _weights(straight["checkpoint"]), _weights(again["checkpoint"])
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    start = _weights(init_ckpt)
    assert not torch.equal(a["itm_head.3.weight"], start["itm_head.3.weight"])   # it did train

    # the result is a checkpoint the geotext encoder loads
    encoder = ENCODERS.create(f"geotext:{straight['checkpoint']}", tokenizer=str(minilm_dir()), device="cpu")
    assert encoder.encode_texts(["a building"]).shape == (1, encoder.dim)


def test_grad_accumulation_and_random_init(train_file, tmp_path):
    result = train_geotext(GeoTextTrainConfig(data=train_file, output=tmp_path / "acc", tokenizer=str(minilm_dir()),
                                              model_config="tiny", batch_size=2, grad_accum=3, num_workers=0,
                                              device="cpu", augment=True, max_steps=1))
    assert result["steps"] == 1 and result["total_steps"] == 2
    assert result["mixed_precision"] == "no"


def test_bad_training_inputs_are_named(train_file, init_ckpt, tmp_path):
    records = json.loads(train_file.read_text())
    records[2]["bboxes"][0] = [0.1, 0.2, 0.3]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(records))
    with pytest.raises(DataError, match=r"record 2: field 'bboxes'\[0\]"):
        read_train_json(bad, train_file.parent / "images")
    records[2]["bboxes"][0] = None
    del records[5]["caption"]
    bad.write_text(json.dumps(records))
    with pytest.raises(DataError, match="record 5: field 'caption'"):
        read_train_json(bad, train_file.parent / "images")
    with pytest.raises(DataError, match="image file not found"):
        read_train_json(train_file, tmp_path)
    with pytest.raises(DataError, match="no training file"):
        train_geotext(GeoTextTrainConfig(output=tmp_path))
    with pytest.raises(DataError, match="fewer than grad_accum"):
        train_geotext(_config(train_file, init_ckpt, tmp_path / "x", batch_size=12, grad_accum=2))


def test_schedule_and_sampler(train_file, tmp_path):
    # 12 records, batch 4, 10 epochs -> 30 steps; warm-up 0.2 -> 6 steps up from 0, then linear down to 0
    run = _Run(GeoTextTrainConfig(data=train_file, output=tmp_path, tokenizer=str(minilm_dir()), model_config="tiny",
                                  batch_size=4, epochs=10, warmup=0.2, lr=1.0, num_workers=0, device="cpu"))
    lrs = []
    for _ in range(31):
        lrs.append(run.scheduler.get_last_lr()[0])
        run.optimizer.step()
        run.scheduler.step()
    assert [round(lrs[s], 3) for s in (0, 3, 6, 18, 30)] == [0.0, 0.5, 1.0, 0.5, 0.0]
    sampler = EpochSampler(10, seed=1, rank=1, world=3)
    sampler.set_epoch(2)
    share = list(sampler)
    assert len(share) == 4 == len(sampler)
    sampler.set_epoch(2, skip=2)
    assert list(sampler) == share[2:]
    whole = [i for r in range(3) for i in EpochSampler(10, seed=1, rank=r, world=3)]
    assert set(whole) == set(range(10))


def test_cgrs_train_model_geotext(train_file, tmp_path):
    from typer.testing import CliRunner

    import cgrs.cli  # noqa: F401
    from cgrs.cli.app import app

    result = CliRunner().invoke(app, ["train", "--model", "geotext", "--data", str(train_file), "-o", str(tmp_path / "run"),
                                      "--batch-size", "4", "--device", "cpu", "--set", f"tokenizer={minilm_dir()}",
                                      "--set", "model_config=tiny", "--set", "max_steps=1", "--set", "num_workers=0"])
    assert result.exit_code == 0, result.output + repr(result.exception)
    state = torch.load(tmp_path / "run" / "checkpoint_last.pth", weights_only=True)
    assert state["step"] == 1 and state["train_config"]["command"].startswith("cgrs ")
