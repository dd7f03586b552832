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
