from pathlib import Path

import pytest

from cgrs.errors import DataError
from cgrs.fusion import resolve_normalization
from cgrs.pipeline import PipelineConfig


def test_defaults_are_the_paper_and_the_embedded_models():
    cfg = PipelineConfig()
    assert (cfg.encoder, cfg.captioner, cfg.text_encoder, cfg.index) == ("lite", "retrieval", "minilm", "exact")
    assert (cfg.top_k, cfg.alpha) == (20, None)  # None: the calibrated alpha, else the paper's 0.3
    assert resolve_normalization(cfg.normalization, rescored=bool(cfg.rescorer)) == "none"
    assert resolve_normalization("auto", rescored=True) == "minmax"  # with a rescorer
    assert resolve_normalization("zscore", rescored=True) == "zscore"


def test_toml_values_and_flag_overrides(tmp_path):
    path = tmp_path / "cgrs.toml"
    path.write_text('[pipeline]\nalpha = 0.5\ntop_k = 30\ncache_dir = "~/cgrs-cache"\n[pipeline.captioner_options]\nk = 7\n')
    cfg = PipelineConfig.load(path, alpha=0.2, top_k=None)
    assert cfg.alpha == 0.2 and cfg.top_k == 30 and cfg.captioner_options == {"k": 7}
    assert cfg.cache_dir == Path("~/cgrs-cache").expanduser()


@pytest.mark.parametrize("text, message", [
    ("alpha = 2\n", "alpha: Input should be less than or equal to 1"),
    ("alhpa = 0.2\n", "alhpa: Extra inputs are not permitted"),
    ("alpha = \n", "invalid TOML"),
])
def test_bad_config_names_file_and_field(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(DataError, match=message) as err:
        PipelineConfig.load(path)
    assert str(path) in str(err.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(DataError, match="config file not found"):
        PipelineConfig.load(tmp_path / "absent.toml")


# -- issue 18.7: config files: nothing dropped or misplaced, paths relative to the file -----------------------
def test_top_level_values_beside_a_pipeline_table_are_merged(tmp_path):
    path = tmp_path / "cgrs.toml"
    path.write_text('alpha = 0.9\ntop_k = 5\n[pipeline.index_options]\nprecision = "fp32"\n')
    cfg = PipelineConfig.load(path)
    assert (cfg.alpha, cfg.top_k, cfg.index_options) == (0.9, 5, {"precision": "fp32"})
    path.write_text('top_k = 5\n[pipeline]\ntop_k = 6\n')
    with pytest.raises(DataError, match="top_k") as err:
        PipelineConfig.load(path)
    assert str(path) in str(err.value)


def test_relative_paths_in_a_config_file_are_the_files(tmp_path, monkeypatch):
    folder = tmp_path / "project"
    folder.mkdir()
    (folder / "prompt.txt").write_text("Describe the roofs.")
    path = folder / "cgrs.toml"
    path.write_text('cache_dir = "rel_cache"\nprompt = "@prompt.txt"\ncalibration = "cal.json"\n')
    monkeypatch.chdir(tmp_path)  # elsewhere: the paths still mean the file's folder
    cfg = PipelineConfig.load(path)
    assert cfg.cache_dir == folder / "rel_cache" and cfg.calibration == folder / "cal.json"
    assert cfg.prompt == "@" + str(folder / "prompt.txt")


@pytest.mark.parametrize("text", ["pipeline = 5\n", 'pipeline = "ab"\n', 'cache_dir = "~nouser-cgrs-x/y"\n'])
def test_malformed_config_values_are_one_line_errors(tmp_path, text):
    path = tmp_path / "cgrs.toml"
    path.write_text(text)
    with pytest.raises(DataError) as err:
        PipelineConfig.load(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_a_cache_dir_flag_that_cannot_expand_is_one_line(tmp_path):
    from conftest import run_cli

    result = run_cli(["search", "boats", "--cache-dir", "~nouser-cgrs-x/y", "--data", str(tmp_path / "none")])
    assert result.code == 2 and "cache_dir" in result.stderr and "Traceback" not in result.stderr


# -- issue 18.8 / 18.9: the Python API validates what it is given -----------------------------------------------
def test_retriever_overrides_are_validated_like_the_config(tmp_path):
    from cgrs import Retriever

    base = PipelineConfig(cache_dir=tmp_path)
    assert Retriever(base, cache_dir=str(tmp_path / "x")).config.cache_dir == tmp_path / "x"
    for bad in ({"top_k": 0}, {"top_k": -3}, {"colour": "red"}, {"captioner_options": {"rule": "nope"}}):
        with pytest.raises(DataError, match=next(iter(bad)).split("_")[0]):
            Retriever(base, **bad)


def test_retriever_misuse_is_a_clear_error(tmp_path, small_gallery):
    from cgrs import Retriever

    retriever = Retriever(cache_dir=tmp_path)
    retriever.index(small_gallery, progress=False)
    for bad in (None, 5, b"a river", {"q": 1}):
        with pytest.raises(DataError, match="a query must be a string or a list of strings"):
            retriever.search(bad)
    with pytest.raises(DataError, match="surrogate"):
        retriever.search("river \ud800")
    retriever.close()
    with pytest.raises(DataError, match="closed"):
        retriever.search("a river")
    with pytest.raises(DataError, match="closed"):
        retriever.index(small_gallery)
