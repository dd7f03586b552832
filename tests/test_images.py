import numpy as np
import pytest

from cgrs.data import content_hash, load_image
from cgrs.errors import ImageLoadError


def test_corrupt_and_missing_images_are_named(tmp_path, demo_dir):
    bad = tmp_path / "corrupt.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with pytest.raises(ImageLoadError, match="cannot decode image .*corrupt.jpg"):
        load_image(bad)
    with pytest.raises(ImageLoadError, match="image file not found: .*absent.jpg"):
        load_image(tmp_path / "absent.jpg")
    with pytest.raises(ImageLoadError, match="absent.jpg"):
        content_hash(tmp_path / "absent.jpg")


def test_content_hash_follows_bytes_not_names(tmp_path, demo_dir):
    a, b = sorted((demo_dir / "images").iterdir())[:2]
    (tmp_path / "copy.jpg").write_bytes(a.read_bytes())
    assert content_hash(a) == content_hash(tmp_path / "copy.jpg") != content_hash(b)
    image = load_image(a)
    assert image.mode == "RGB" and image.size[0] > 0


# -- every PIL mode decodes to the 8-bit RGB a reference conversion gives ---------------------------
def _base(demo_dir):
    """A 24 x 16 crop of a real demo image: (RGB image, its 8-bit grey)."""
    from PIL import Image

    rgb = Image.open(sorted((demo_dir / "images").iterdir())[0]).convert("RGB").resize((24, 16))
    return rgb, rgb.convert("L")


def _grey_rgb(grey: np.ndarray) -> np.ndarray:
    return np.repeat(np.asarray(grey, dtype=np.uint8)[..., None], 3, axis=2)


def _mode_cases(demo_dir):
    """(mode, image in that mode, file suffix that keeps the mode, the expected RGB array)."""
    from PIL import Image

    rgb, grey = _base(demo_dir)
    g = np.asarray(grey)
    ramp16 = np.linspace(0, 65535, 24 * 16).round().astype(np.uint16).reshape(16, 24)
    cases = []
    for mode in ("1", "L", "LA", "P", "RGB", "RGBA"):
        image = rgb.convert(mode)
        cases.append((mode, image, ".png", np.asarray(image.convert("RGB"))))
    cmyk = rgb.convert("CMYK")
    cases.append(("CMYK", cmyk, ".tif", np.asarray(cmyk.convert("RGB"))))
    # deeper modes: the 8-bit grey scaled up; decoding must give the grey back, exactly
    cases.append(("I;16", Image.fromarray(g.astype(np.uint16) * 257), ".png", _grey_rgb(g)))
    cases.append(("I;16 ramp", Image.fromarray(ramp16), ".png", _grey_rgb(np.rint(ramp16 / 257.0))))
    cases.append(("I", Image.fromarray(g.astype(np.int32) * 257), ".tif", _grey_rgb(g)))
    cases.append(("F 0..1", Image.fromarray(g.astype(np.float32) / 255.0), ".tif", _grey_rgb(g)))
    cases.append(("F 0..255", Image.fromarray(g.astype(np.float32)), ".tif", _grey_rgb(g)))
    return cases


def test_every_mode_decodes_like_the_reference(tmp_path, demo_dir):
    from PIL import Image

    seen = set()
    for name, image, suffix, expected in _mode_cases(demo_dir):
        path = tmp_path / f"{name.replace(' ', '_').replace(';', '_').replace('.', '')}{suffix}"
        image.save(path)
        with Image.open(path) as stored:
            assert stored.mode == image.mode, (name, stored.mode)  # the file really holds that mode
        seen.add(image.mode)
        decoded = load_image(path)
        assert decoded.mode == "RGB" and decoded.size == image.size, name
        np.testing.assert_array_equal(np.asarray(decoded), expected, err_msg=name)
    assert seen == {"1", "L", "LA", "P", "RGB", "RGBA", "CMYK", "I;16", "I", "F"}


def test_sixteen_bit_grey_is_not_white(tmp_path, demo_dir):
    """The issue's case: Image.fromarray(uint16 array) saved as PNG used to decode as all white."""
    from PIL import Image

    _, grey = _base(demo_dir)
    path = tmp_path / "grey16.png"
    Image.fromarray(np.asarray(grey).astype(np.uint16) * 257).save(path)
    decoded = np.asarray(load_image(path))
    assert decoded.mean() < 200  # all white (255) before
    np.testing.assert_array_equal(decoded[..., 0], np.asarray(grey))


@pytest.mark.parametrize("values, fragment", [
    (np.array([[-5, 70000]], dtype=np.int32), "outside 0..65535"),
    (np.array([[0.5, np.nan]], dtype=np.float32), "NaN or infinite"),
    (np.array([[-3.0, 900.0]], dtype=np.float32), "fit neither 0..1 nor 0..255"),
])
def test_deep_images_with_no_8_bit_scale_are_refused_naming_the_file(tmp_path, values, fragment):
    from PIL import Image

    path = tmp_path / "odd.tif"
    Image.fromarray(values).save(path)
    with pytest.raises(ImageLoadError, match=fragment) as info:
        load_image(path)
    assert "odd.tif" in str(info.value) and "\n" not in str(info.value)


# -- decompression bombs --------------------------------------------------------------------------
def _png_header(path, width: int, height: int) -> None:
    """A PNG that claims width x height (8-bit grey) but holds one row of data: opening it is enough."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * (width + 1)))
                     + chunk(b"IEND", b""))


def test_a_196_megapixel_image_is_refused_naming_the_file_and_the_override(tmp_path):
    path = tmp_path / "huge.png"
    _png_header(path, 14_000, 14_000)
    with pytest.raises(ImageLoadError) as info:
        load_image(path)
    message = str(info.value)
    assert "huge.png" in message and "CGRS_MAX_IMAGE_PIXELS=196000000" in message and "\n" not in message


def test_the_pixel_limit_can_be_moved(tmp_path, demo_dir, monkeypatch):
    from PIL import Image

    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", Image.MAX_IMAGE_PIXELS)  # restored after the test
    image = sorted((demo_dir / "images").iterdir())[0]      # 256 x 256 = 65,536 pixels
    monkeypatch.setenv("CGRS_MAX_IMAGE_PIXELS", "1000")
    with pytest.raises(ImageLoadError, match="CGRS_MAX_IMAGE_PIXELS=65536"):
        load_image(image)
    monkeypatch.setenv("CGRS_MAX_IMAGE_PIXELS", "0")
    assert load_image(image).size == (256, 256)
    monkeypatch.setenv("CGRS_MAX_IMAGE_PIXELS", "lots")
    with pytest.raises(ImageLoadError, match="CGRS_MAX_IMAGE_PIXELS='lots': expected a whole number"):
        load_image(image)


def test_the_16_bit_twin_of_a_demo_image_ranks_where_its_8_bit_twin_ranks(tmp_path, demo_dir):
    """The issue's case end to end: forest80 saved as 16-bit grey used to decode all white and drop out
    of the top results for a forest query. Through ``cgrs search --json`` on two galleries that differ
    only in the twin's bit depth, the twin gets the same scores and ranks."""
    import json
    import shutil

    from PIL import Image

    from conftest import run_cli

    grey = np.asarray(Image.open(demo_dir / "images" / "forest80.jpg").convert("L"))
    answers = {}
    for depth, image in (("8", Image.fromarray(grey)), ("16", Image.fromarray(grey.astype(np.uint16) * 257))):
        folder = tmp_path / f"gallery{depth}"
        folder.mkdir()
        for name in ("forest81", "beach80", "harbor80", "river80", "golfcourse80", "parkinglot80"):
            shutil.copy(demo_dir / "images" / f"{name}.jpg", folder)
        image.save(folder / "twin.png")
        assert Image.open(folder / "twin.png").mode == ("L" if depth == "8" else "I;16")
        result = run_cli(["search", "many green trees in a dense forest", "--data", str(folder),
                          "--cache-dir", str(tmp_path / "cache"), "--json", "-k", "7"])
        assert result.code == 0, result.output
        answers[depth] = {hit["image_id"]: hit for hit in json.loads(result.stdout)["hits"]}
    eight, sixteen = answers["8"]["twin"], answers["16"]["twin"]
    assert eight["final_rank"] <= 2  # a forest image, even in grey
    for field in ("final_rank", "coarse_rank"):
        assert sixteen[field] == eight[field]
    for field in ("coarse_score", "final_score"):
        assert sixteen[field] == pytest.approx(eight[field], abs=1e-5)
