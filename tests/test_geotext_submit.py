"""RoboSense Track 4 submissions: the writer, the validator, the zip, and ``cgrs submit`` end to end."""

from __future__ import annotations

import zipfile

import pytest

from cgrs.errors import DataError
from cgrs.submit import make_submission, submission_query_id, validate_submission, write_submission, zip_submission
from test_geotext_helpers import make_robosense_folder, minilm_dir, one_thread, save_tiny_checkpoint  # noqa: F401

IDS = [f"image_{n:08x}" for n in range(12)]


def test_query_ids_map_as_the_official_script():
    assert [submission_query_id(q) for q in ("q_00001", "q_00120", "q_00000", "q7", "12", "other")] == \
        ["q1", "q120", "q0", "q7", "q12", "other"]


def test_writer_output_and_zip(tmp_path):
    rankings = {"q_00001": [f"{i}.jpeg" for i in IDS], "q_00002": list(reversed(IDS))}
    txt, archive = make_submission(rankings, tmp_path / "out", ["q_00001", "q_00002"], IDS)
    lines = txt.read_text().splitlines(keepends=True)
    assert lines == ["q1 " + " ".join(IDS[:10]) + "\n", "q2 " + " ".join(list(reversed(IDS))[:10]) + "\n"]
    with zipfile.ZipFile(archive) as z:
        assert z.namelist() == ["submission.txt"]
        assert z.read("submission.txt").decode() == txt.read_text()
    assert len(validate_submission(txt, ["q_00001", "q_00002"], IDS)) == 2


def test_writer_refuses_short_rankings(tmp_path):
    with pytest.raises(DataError, match="query 'q_00003': 9 distinct"):
        write_submission(tmp_path / "s.txt", {"q_00003": IDS[:9] + IDS[:3]})
    with pytest.raises(DataError, match="both map to submission id 'q1'"):
        write_submission(tmp_path / "s.txt", [("q_00001", IDS), ("q_0001", IDS)])


def test_validator_names_line_and_field(tmp_path):
    good = " ".join(IDS[:10])
    bad = tmp_path / "submission.txt"
    bad.write_text("\n".join([
        f"q1 {good}",
        f"q2 {' '.join(IDS[:9])}",                              # 10 fields
        f"q_00003 {good}",                                        # unmapped query id
        f"q4 {' '.join(IDS[:3])} {IDS[3]}.jpeg {' '.join(IDS[4:10])}",   # extension in field 5
        f"q5 {' '.join(IDS[:9])} {IDS[0]}",                       # repeated image
        f"q1 {good}",                                             # repeated query
    ]) + "\n")
    with pytest.raises(DataError) as info:
        validate_submission(bad)
    message = str(info.value)
    assert "5 problems" in message
    assert "line 2: 10 fields; expected 11 (query id + 10 image ids)" in message
    assert "line 3, field 1 (query id): 'q_00003' is not q<number>; write 'q3'" in message
    assert f"line 4, field 5 (image 4): '{IDS[3]}.jpeg' has a file extension; write '{IDS[3]}'" in message
    assert f"line 5, field 11 (image 10): '{IDS[0]}' repeats field 2" in message
    assert "line 6, field 1 (query id): 'q1' repeats line 1" in message


def test_validator_against_queries_and_gallery(tmp_path):
    file = tmp_path / "submission.txt"
    file.write_text(f"q1 {' '.join(IDS[:9])} image_deadbeef\n")
    with pytest.raises(DataError, match="field 11 .*'image_deadbeef' is not an image of the gallery"):
        validate_submission(file, gallery_ids=IDS)
    with pytest.raises(DataError, match=r"1 queries of the queries file have no line \(e.g. q2\)"):
        validate_submission(file, expected_queries=["q_00001", "q_00002"])
    file.write_text(f"q1 {' '.join(IDS[:10])}")
    with pytest.raises(DataError, match="line 1: the file must end with a newline"):
        zip_submission(file)
    file.write_text(f"q1 {' '.join(IDS[:9])} photo.png\n")
    with pytest.raises(DataError, match="field 11"):
        validate_submission(file)


def test_cgrs_submit_end_to_end(tmp_path):
    from typer.testing import CliRunner

    import cgrs.cli  # noqa: F401  (registers every command module)
    from cgrs.cli.app import app

    gallery, queries = make_robosense_folder(tmp_path, images=12, queries=3)
    ckpt = save_tiny_checkpoint(tmp_path)
    config = tmp_path / "cgrs.toml"
    config.write_text(f'encoder = "geotext:{ckpt}"\nrescorer = "geotext-itm:{ckpt}"\ndevice = "cpu"\n'
                      f'cache_dir = "{tmp_path / "cache"}"\nk_itm = 8\n'
                      f'[encoder_options]\ntokenizer = "{minilm_dir()}"\n[rescorer_options]\ntokenizer = "{minilm_dir()}"\n')
    runner = CliRunner()
    out = tmp_path / "sub"
    result = runner.invoke(app, ["submit", "--data", str(gallery), "--queries", str(queries), "--stage", "coarse",
                                 "--config", str(config), "--output", str(out)])
    assert result.exit_code == 0, result.output + repr(result.exception)
    lines = (out / "submission.txt").read_text().splitlines()
    names = sorted(p.stem for p in gallery.iterdir())
    assert [line.split()[0] for line in lines] == ["q1", "q2", "q3"]
    for line in lines:
        fields = line.split()
        assert len(fields) == 11 and len(set(fields[1:])) == 10 and set(fields[1:]) <= set(names)
    assert (out / "submission.zip").is_file()

    check = runner.invoke(app, ["validate-submission", str(out / "submission.txt"), "--queries", str(queries),
                                "--data", str(gallery)])
    assert check.exit_code == 0 and "valid (3 queries)" in check.output

    broken = tmp_path / "broken.txt"
    broken.write_text(lines[0] + "\n" + lines[1].replace("q2", "q_00002") + "\n")
    check = runner.invoke(app, ["validate-submission", str(broken), "--queries", str(queries)])
    assert isinstance(check.exception, DataError)
    assert "line 2, field 1 (query id): 'q_00002' is not q<number>; write 'q2'" in str(check.exception)
    assert "(e.g. q2, q3)" in str(check.exception)
