import pytest

from cgrs.captioners import CAPTIONERS
from cgrs.data import READERS
from cgrs.encoders import ENCODERS, RESCORERS
from cgrs.errors import UnknownBackendError
from cgrs.fusion import NORMALIZERS
from cgrs.index import INDEXES
from cgrs.registry import Registry
from cgrs.text import TEXT_ENCODERS


def test_spec_parsing_and_unknown_names():
    reg: Registry[tuple] = Registry("widget")

    @reg.register("echo", "returns its arguments")
    def echo(arg=None, **kw):
        return arg, kw

    assert reg.create("echo") == (None, {})
    assert reg.create("echo:some/hub-id", x=1) == ("some/hub-id", {"x": 1})
    assert reg.create("echo:C:/path/with:colon") == ("C:/path/with:colon", {})
    assert reg.describe() == {"echo": "returns its arguments"}
    with pytest.raises(UnknownBackendError) as err:
        reg.create("nope:x")
    assert "nope:x" in str(err.value) and "echo" in str(err.value)
    with pytest.raises(ValueError, match="registered twice"):
        reg.register("echo")(echo)


def test_every_role_has_its_backends():
    assert {"lite", "hf"} <= set(ENCODERS.names())
    assert {"exact", "faiss-flat", "faiss-hnsw", "faiss-ivf"} <= set(INDEXES.names())
    assert {"retrieval"} <= set(CAPTIONERS.names())
    assert {"minilm", "st", "bert-mean"} <= set(TEXT_ENCODERS.names())
    assert set(NORMALIZERS) == {"none", "minmax", "zscore"}
    assert {"captions-jsonl", "geotext", "folder"} == set(READERS.names())
    for registry in (ENCODERS, INDEXES, CAPTIONERS, TEXT_ENCODERS, RESCORERS):
        with pytest.raises(UnknownBackendError, match=f"unknown {registry.role} backend 'bogus'"):
            registry.create("bogus")


def test_open_dataset_dispatches_through_the_readers_detect(tmp_path, demo_dir):
    from cgrs.data import open_dataset

    (tmp_path / "plain").mkdir()
    assert READERS.detect(demo_dir) == "captions-jsonl"
    assert READERS.detect(tmp_path / "test.json") == "geotext"
    assert READERS.detect(tmp_path / "plain") == "folder"
    assert READERS.detect(tmp_path / "notes.txt") is None
    assert len(open_dataset(demo_dir, "val").images) == 210
    image = next((demo_dir / "images").iterdir())
    (tmp_path / "plain" / image.name).write_bytes(image.read_bytes())
    assert [im.image_id for im in open_dataset(tmp_path / "plain").images] == [image.stem]
