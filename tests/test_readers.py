import json
from pathlib import Path

import pytest

from cgrs.data import READERS, normalize_sentence, open_dataset, read_captions_jsonl, read_geotext_json, read_image_folder
from cgrs.data.readers import building_id, read_queries_file
from cgrs.errors import DataError


def test_ucm_val_split_and_protocols(ucm_dir):
    data = read_captions_jsonl(ucm_dir, split="val")
    assert len(data.images) == 210 and len(data.queries) == 1050
    assert set(data.protocols) == {"sentence", "strict"}
    for q, strict, sentence in zip(data.queries, data.relevance["strict"], data.relevance["sentence"]):
        assert strict == {q.source_image}
        assert strict <= sentence
    # agricultural images share one caption set: a sentence query is relevant to all of them
    agri = [i for i, q in enumerate(data.queries) if q.source_image.startswith("agricultural")]
    assert len(data.relevance["sentence"][agri[0]]) == sum(1 for im in data.images if im.image_id.startswith("agricultural"))


def test_sentence_relevance_normalises_case_and_punctuation(tmp_path, demo_dir):
    image = next((demo_dir / "images").iterdir())
    (tmp_path / "a.jpg").write_bytes(image.read_bytes())
    (tmp_path / "b.jpg").write_bytes(image.read_bytes())
    lines = [{"image": "a.jpg", "captions": ["A red roof ."], "split": "val"},
             {"image": "b.jpg", "captions": ["a  red roof", "something else"], "split": "val"}]
    (tmp_path / "captions.jsonl").write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    data = read_captions_jsonl(tmp_path, split="val")
    assert normalize_sentence("A red roof .") == normalize_sentence("a  red roof") == "a red roof"
    assert data.relevance["sentence"][0] == {"a", "b"}
    assert data.relevance["sentence"][2] == {"b"}
    assert data.image_to_text_relevance("strict") == [[0], [1, 2]]


@pytest.mark.parametrize("line, message", [
    ('{"image": "x.jpg", "captions": ["a"], "split": "val"', "invalid JSON"),
    ('{"captions": ["a"], "split": "val"}', "missing field 'image'"),
    ('{"image": "x.jpg", "captions": "a", "split": "val"}', "field 'captions' must be list"),
    ('{"image": "x.jpg", "captions": [""], "split": "val"}', "non-empty list"),
    ('[1, 2]', "expected a JSON object"),
    ('{"image": "x.jpg", "captions": ["a \\ud800 river"], "split": "val"}', "field 'captions' holds a lone surrogate"),
    ('{"image": "x\\udfff.jpg", "captions": ["a river"], "split": "val"}', "field 'image' holds a lone surrogate"),
])
def test_bad_jsonl_line_names_file_line_and_field(tmp_path, line, message):
    good = json.dumps({"image": "missing.jpg", "captions": ["a"], "split": "train"})
    path = tmp_path / "captions.jsonl"
    path.write_text(good + "\n" + line + "\n")
    with pytest.raises(DataError) as err:
        read_captions_jsonl(path, check_files=False)
    assert f"{path}:2" in str(err.value) and message in str(err.value)


def test_missing_image_is_named(tmp_path):
    (tmp_path / "captions.jsonl").write_text(json.dumps({"image": "images/nope.jpg", "captions": ["a"], "split": "val"}) + "\n")
    with pytest.raises(DataError, match=r"captions.jsonl:1: field 'image': image file not found: .*nope.jpg"):
        read_captions_jsonl(tmp_path)


def test_empty_split_is_an_error(ucm_dir):
    with pytest.raises(DataError, match="no images in split 'test'"):
        read_captions_jsonl(ucm_dir, split="test")


def _geotext(tmp_path: Path, demo_dir: Path) -> Path:
    image = next((demo_dir / "images").iterdir())
    records = []
    for building, n in (("0839", 2), ("0840", 1)):
        (tmp_path / building).mkdir()
        for i in range(n):
            rel = f"{building}/image-{i}.jpeg"
            (tmp_path / rel).write_bytes(image.read_bytes())
            records.append({"image_id": rel, "image": rel, "caption": [f"building {building} view {i}", "another text"]})
    path = tmp_path / "test_951_version.json"
    path.write_text(json.dumps(records))
    return path


def test_geotext_building_level_relevance(tmp_path, demo_dir):
    data = read_geotext_json(_geotext(tmp_path, demo_dir))
    assert len(data.images) == 3 and len(data.queries) == 6
    assert data.protocols == ["building"]
    assert data.relevance["building"][0] == {"0839/image-0.jpeg", "0839/image-1.jpeg"}
    assert data.relevance["building"][4] == {"0840/image-0.jpeg"}
    assert building_id("0839/image-43.jpeg") == "0839"


def test_geotext_bad_record(tmp_path):
    path = tmp_path / "t.json"
    path.write_text(json.dumps([{"image_id": "0001/a.jpeg", "caption": ["x"]}]))
    with pytest.raises(DataError, match=r"t.json: record 0: missing field 'image'"):
        read_geotext_json(path)
    path.write_text("{not json")
    with pytest.raises(DataError, match="invalid JSON"):
        read_geotext_json(path)


def test_image_folder_and_queries(tmp_path, demo_dir):
    image = next((demo_dir / "images").iterdir())
    for name in ("image_00ab.jpeg", "image_00cd.jpeg"):
        (tmp_path / name).write_bytes(image.read_bytes())
    queries = tmp_path / "queries.txt"
    queries.write_text("q_00001\ta building with a red roof\nq_00002\ta park\n")
    data = read_image_folder(tmp_path, queries)
    assert [i.image_id for i in data.images] == ["image_00ab", "image_00cd"]
    assert [q.query_id for q in data.queries] == ["q_00001", "q_00002"]
    assert data.protocols == []
    queries.write_text("q_00001 no tab here\n")
    with pytest.raises(DataError, match=r"queries.txt:1: expected '<query id><TAB><text>'"):
        read_queries_file(queries)


def test_open_dataset_dispatch_and_registry(tmp_path, demo_dir):
    assert len(open_dataset(demo_dir, "val").images) == 210
    with pytest.raises(DataError, match="dataset not found"):
        open_dataset(tmp_path / "nothing.jsonl2")
    assert set(READERS.names()) == {"captions-jsonl", "geotext", "folder"}
    assert len(READERS.create("captions-jsonl", path=demo_dir, split="val").images) == 210


def test_geotext_official_off_by_one_labels(tmp_path, demo_dir):
    from cgrs.data.readers import building_labels

    ids = ["0001/a", "0001/b", "0001/c", "0002/a", "0002/b", "0003/a", "0001/d", "0004/a", "0004/b"]
    official = building_labels(ids, off_by_one=True)
    # the first image of each later building joins the run before it; runs follow the file order
    assert official == ["run-0"] * 4 + ["run-1"] * 2 + ["run-2", "run-3", "run-4"]
    assert building_labels(ids) == [i[:4] for i in ids]
    data = read_geotext_json(_geotext(tmp_path, demo_dir), off_by_one=True)
    # 0839 x2 then 0840 x1: with the quirk, 0840's only image joins 0839's group
    assert data.relevance["building"][0] == {"0839/image-0.jpeg", "0839/image-1.jpeg", "0840/image-0.jpeg"}


def test_a_non_utf8_byte_names_file_line_and_column(tmp_path, demo_dir):
    image = next((demo_dir / "images").iterdir())
    (tmp_path / "a.jpg").write_bytes(image.read_bytes())
    good = json.dumps({"image": "a.jpg", "captions": ["a red roof"], "split": "val"}).encode()
    (tmp_path / "captions.jsonl").write_bytes(b"\xef\xbb\xbf" + good + b"\n" + b'{"image": "b\xe9.jpg"}\n')
    with pytest.raises(DataError) as info:
        read_captions_jsonl(tmp_path)
    assert str(info.value) == f"{tmp_path / 'captions.jsonl'}:2: not UTF-8 (byte 0xe9 at column 13); save the file as UTF-8"


def _geotext_file(tmp_path, demo_dir, records) -> Path:
    image = next((demo_dir / "images").iterdir())
    (tmp_path / "a.jpg").write_bytes(image.read_bytes())
    file = tmp_path / "test.json"
    file.write_text(json.dumps(records))
    return file


def test_geotext_without_records_or_with_a_repeated_image_id_is_refused(tmp_path, demo_dir):
    with pytest.raises(DataError, match=r"test.json: no records"):
        read_geotext_json(_geotext_file(tmp_path, demo_dir, []))
    record = {"image_id": "0001/a.jpg", "image": "a.jpg", "caption": ["a roof"]}
    with pytest.raises(DataError, match=r"test.json: record 2: field 'image_id': duplicate '0001/a.jpg' \(first in record 0\)"):
        read_geotext_json(_geotext_file(tmp_path, demo_dir, [record, record | {"image_id": "0002/a.jpg"}, record]))


def test_a_lone_surrogate_in_a_geotext_record_or_a_queries_file_is_named(tmp_path, demo_dir):
    record = {"image_id": "0001/a.jpg", "image": "a.jpg", "caption": ["a roof"]}
    file = _geotext_file(tmp_path, demo_dir, [record, record | {"image_id": "0002/a.jpg", "caption": ["x \ud800"]}])
    assert "\\ud800" in file.read_text()                      # json.dumps escapes it; json.loads gives it back
    with pytest.raises(DataError, match=r"test.json: record 1: field 'caption' holds a lone surrogate"):
        read_geotext_json(file)
    queries = tmp_path / "q.txt"
    queries.write_bytes(b"q_1\ta river \xed\xa0\x80 bridge\n")  # a surrogate encoded as UTF-8 bytes is not UTF-8
    with pytest.raises(DataError, match="q.txt"):
        read_queries_file(queries)


def test_a_file_name_that_is_not_utf8_gets_an_escaped_id_and_keeps_its_path(tmp_path, demo_dir):
    import os

    from cgrs.data import content_hash, load_image
    from cgrs.errors import ImageLoadError

    image = next((demo_dir / "images").iterdir())
    name = os.fsdecode(b"caf\xe9.jpg")                          # os.listdir's surrogate-escaped str
    (tmp_path / name).write_bytes(image.read_bytes())
    (tmp_path / os.fsdecode(b"bad\xff.jpg")).write_bytes(b"not a jpeg")
    data = read_image_folder(tmp_path)
    assert [i.image_id for i in data.images] == ["bad\\xff", "caf\\xe9"]
    for item in data.images:
        item.image_id.encode("utf-8")                           # valid text for stores, JSON and the server
    assert data.images[1].path == tmp_path / name and content_hash(data.images[1].path) == content_hash(image)
    assert load_image(data.images[1].path).size == load_image(image).size
    with pytest.raises(ImageLoadError) as info:
        load_image(data.images[0].path)
    assert "bad\\xff.jpg" in str(info.value) and str(info.value).encode("utf-8")


def test_gif_is_read_and_skipped_entries_are_counted_once(tmp_path, demo_dir, caplog):
    import logging

    from PIL import Image

    Image.new("P", (8, 8), 3).save(tmp_path / "anim.gif")
    (tmp_path / "still.jpg").write_bytes(next((demo_dir / "images").iterdir()).read_bytes())
    (tmp_path / "album.jpg").mkdir()
    (tmp_path / "old.png").symlink_to(tmp_path / "gone.png")
    with caplog.at_level(logging.WARNING, logger="cgrs.data.readers"):
        data = read_image_folder(tmp_path)
    assert [i.image_id for i in data.images] == ["anim", "still"]
    assert data.root == tmp_path and read_captions_jsonl(demo_dir, "val").root == demo_dir
    [line] = [r.getMessage() for r in caplog.records]
    assert f"skipped 2 entries of {tmp_path}" in line and "1 folder(s)" in line and "1 broken link(s)" in line
