"""How the commands assemble their config: --set beside the config file and the named flags (caption's
captioner settings included), where a cache folder came from, and what calibrate records and refuses."""

from __future__ import annotations

import typer

from cgrs.cli.app import app
from cgrs.cli.common import parse_set
from conftest import run_cli


def test_set_keys_take_dashes_and_toml_values():
    assert parse_set(["warmup-steps=10", "encoder-options.precision=fp32", "top_k=30", "name=a b"]) == {
        "warmup_steps": 10, "encoder_options": {"precision": "fp32"}, "top_k": 30, "name": "a b"}


def test_caption_set_wins_over_the_file_and_names_the_captioner_the_set_picks(tmp_path):
    from cgrs.cli.captions import _captioner_config

    config = tmp_path / "cgrs.toml"
    config.write_text('captioner = "openai:gpt-4o"\n[captioner_options]\nconcurrency = 4\nrpm = 50\n')
    cfg = _captioner_config(config, None, None, None, {}, cache=None, set=["captioner_options.concurrency=16"])
    assert cfg.captioner_options == {"concurrency": 16, "rpm": 50}
    cfg = _captioner_config(config, None, None, None, {"concurrency": 2}, cache=None, set=["captioner_options.concurrency=16"])
    assert cfg.captioner_options["concurrency"] == 2                 # a named flag still beats --set
    cfg = _captioner_config(None, None, None, 64, {}, cache=None, set=["captioner=transformers:some/model"])
    assert cfg.captioner_options == {"max_new_tokens": 64}


def test_a_bad_cache_folder_names_where_it_came_from(tmp_path):
    a_file = tmp_path / "not-a-folder"
    a_file.write_text("x")
    config = tmp_path / "cgrs.toml"
    config.write_text("top_k = 5\n")                                  # no cache_dir: the folder is not the file's
    data = ["--data", str(tmp_path / "missing")]
    result = run_cli(["index", "-c", config, *data], env={"CGRS_CACHE_DIR": str(a_file)})
    assert result.code == 2 and "CGRS_CACHE_DIR" in result.error_lines[-1] and "cache_dir of" not in result.stderr
    result = run_cli(["index", "-c", config, "--set", f"cache_dir={a_file}", *data])
    assert result.code == 2 and "--set cache_dir" in result.error_lines[-1]
    config.write_text(f'cache_dir = "{a_file}"\n')
    result = run_cli(["index", "-c", config, *data])
    assert result.code == 2 and f"cache_dir of {config}" in result.error_lines[-1]


def test_calibrate_records_each_set_pair_and_offers_no_fitted_flag(tmp_path):
    from cgrs.cli.calibrate import _command_line

    command = typer.main.get_command(app).commands["calibrate"]
    ctx = command.make_context("calibrate", ["--data", "d.jsonl", "--set", "top_k=30", "--set", "k=5"])
    assert _command_line(ctx) == "cgrs calibrate --data d.jsonl --set top_k=30 --set k=5"
    help_text = run_cli(["calibrate", "--help"]).stdout
    assert "--alpha-step" in help_text and "--alpha " not in help_text and "--normalization " not in help_text
    for flag, value in (("--alpha", "0.5"), ("--normalization", "zscore")):
        result = run_cli(["calibrate", "--data", str(tmp_path / "missing.jsonl"), flag, value])
        assert result.code == 2 and flag in result.stderr and "missing.jsonl" not in result.stderr
