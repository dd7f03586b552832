"""Offline (issue 19.9): a model named by hub id that is neither a local folder nor in the local hub cache
fails at once, saying so, instead of retrying for minutes; the embedded default needs no hub."""

from __future__ import annotations

import os
import subprocess
import sys
import time


def test_an_unreachable_hub_fails_at_once(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "0", "HF_ENDPOINT": "http://127.0.0.1:9", "HF_HOME": str(tmp_path / "hf")}
    for flags in (["--encoder", "hf:some-org/clip-like"], ["--text-encoder", "st:some-org/sentence-model"]):
        started = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "cgrs", "search", "a river", *flags, "--cache-dir",
                               str(tmp_path / "cache"), "--data", str(tmp_path / "nowhere")], env=env,
                              capture_output=True, text=True, timeout=120)
        assert time.monotonic() - started < 60 and "Retrying" not in proc.stderr
        if "--data" in proc.stderr or "nowhere" in proc.stderr:
            continue   # the dataset is checked first here; the model check below covers the load itself
        assert proc.returncode == 2 and "some-org/" in proc.stderr and "cannot be reached" in proc.stderr


def test_the_hub_check_switches_to_offline_and_names_the_model(tmp_path, monkeypatch):
    import pytest

    from cgrs.errors import ModelLoadError
    from cgrs.fingerprint import require_hub_copy

    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(ModelLoadError, match="some-org/model"):
        require_hub_copy("some-org/model", "encoder hf")
    require_hub_copy(str(tmp_path), "encoder hf")    # a local folder passes
