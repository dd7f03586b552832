"""Gallery corruptions on real demo images: shape and mode kept, severity monotone, deterministic, own keys."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cgrs.data import Dataset, GalleryImage, Query, content_hash, load_image
from cgrs.data.corrupt import (
    CORRUPTIONS,
    SEVERITIES,
    Corruption,
    corrupt_dataset,
    corrupt_image,
    parse_corruptions,
    plasma_fractal,
)
from cgrs.errors import DataError

# real demo images of several classes: textures, water, buildings, roads
NAMES = ("denseresidential88.jpg", "harbor89.jpg", "airplane80.jpg", "storagetanks80.jpg", "freeway88.jpg",
         "golfcourse88.jpg")


@pytest.fixture(scope="module")
def images(demo_dir) -> list[tuple[Image.Image, str]]:
    paths = [demo_dir / "images" / name for name in NAMES]
    return [(load_image(p), content_hash(p)) for p in paths]


def _psnr(a: Image.Image, b: Image.Image) -> float:
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return 10 * np.log10(255 ** 2 / max(((x - y) ** 2).mean(), 1e-12))


@pytest.mark.parametrize("name", CORRUPTIONS)
def test_each_corruption_keeps_size_and_mode_and_worsens_with_severity(images, name):
    psnr = np.zeros((len(images), len(SEVERITIES)))
    for i, (image, key) in enumerate(images):
        for j, severity in enumerate(SEVERITIES):
            out = corrupt_image(image, Corruption(name, severity), key)
            assert out.size == image.size and out.mode == "RGB"
            psnr[i, j] = _psnr(image, out)
    # a corruption changes the image, and on average over the images the PSNR falls with each severity
    assert psnr.max() < 60   # every output differs from its clean image
    assert np.all(np.diff(psnr.mean(axis=0)) < 0), psnr.mean(axis=0)
    assert np.all(psnr[:, -1] < psnr[:, 0])


@pytest.mark.parametrize("name", CORRUPTIONS)
def test_corruptions_are_deterministic_per_image_key(images, name):
    image, key = images[0]
    first = np.asarray(corrupt_image(image, Corruption(name, 3), key))
    again = np.asarray(corrupt_image(image, Corruption(name, 3), key))
    assert np.array_equal(first, again)
    if name not in ("jpeg", "contrast", "low_light", "downscale", "defocus_blur"):   # the random ones
        other = np.asarray(corrupt_image(image, Corruption(name, 3), "another-key"))
        assert not np.array_equal(first, other)


def test_gray_and_odd_sized_images_come_back_rgb_at_their_size():
    rng = np.random.default_rng(0)
    gray = Image.fromarray(rng.integers(0, 256, size=(97, 150), dtype=np.uint8), mode="L")
    for name in CORRUPTIONS:
        out = corrupt_image(gray, Corruption(name, 5), "k")
        assert out.size == (150, 97) and out.mode == "RGB"


def test_plasma_fractal_is_a_normalised_reproducible_map():
    a = plasma_fractal(64, 2.0, np.random.default_rng(1))
    b = plasma_fractal(64, 2.0, np.random.default_rng(1))
    assert a.shape == (64, 64) and a.min() == 0.0 and a.max() == 1.0 and np.array_equal(a, b)
    with pytest.raises(ValueError, match="power of two"):
        plasma_fractal(100, 2.0, np.random.default_rng(1))


def test_corrupt_dataset_writes_files_once_with_their_own_keys(demo_dir, tmp_path):
    paths = [demo_dir / "images" / name for name in NAMES[:3]]
    images = [GalleryImage(p.stem, p) for p in paths]
    queries = [Query(f"q{i}", f"text {i}", p.stem) for i, p in enumerate(paths)]
    data = Dataset("tiny", images, queries, {"strict": [frozenset([q.source_image]) for q in queries]}, "strict")
    for corruption, suffix in ((Corruption("fog", 2), ".png"), (Corruption("jpeg", 5), ".jpg")):
        out = corrupt_dataset(data, corruption, tmp_path)
        assert out.name == f"tiny+{corruption.label}"
        assert [i.image_id for i in out.images] == [i.image_id for i in data.images]
        assert out.queries is data.queries and out.relevance is data.relevance
        for clean, noisy in zip(data.images, out.images):
            assert noisy.path.suffix == suffix and noisy.path.is_file() and noisy.key != clean.key
            assert load_image(noisy.path).size == load_image(clean.path).size
        if suffix == ".jpg":   # the file written is the JPEG at ImageNet-C's quality for severity 5
            with Image.open(out.images[0].path) as written:
                assert written.format == "JPEG"
        else:   # the PNG holds exactly corrupt_image's pixels
            expected = corrupt_image(load_image(paths[0]), corruption, data.images[0].key)
            assert np.array_equal(np.asarray(load_image(out.images[0].path)), np.asarray(expected))
        stamps = [i.path.stat().st_mtime_ns for i in out.images]
        again = corrupt_dataset(data, corruption, tmp_path)   # reused, not rewritten
        assert [i.path for i in again.images] == [i.path for i in out.images]
        assert [i.path.stat().st_mtime_ns for i in again.images] == stamps
    assert not list(Path(tmp_path).rglob(".part-*"))


def test_spec_parser_names_the_flag_and_what_is_allowed():
    assert [c.label for c in parse_corruptions("fog:3, jpeg:1-2,fog:3")] == ["fog:3", "jpeg:1", "jpeg:2"]
    assert [c.severity for c in parse_corruptions("contrast")] == [1, 2, 3, 4, 5]
    assert [c.name for c in parse_corruptions("all:5")] == list(CORRUPTIONS)
    assert parse_corruptions("Motion-Blur:4") == [Corruption("motion_blur", 4)]
    for bad, message in (("snow:2", "unknown corruption 'snow'; allowed: gaussian_noise"),
                         ("fog:6", "bad severity in 'fog:6'"), ("fog:0-2", "bad severity"), ("fog:x", "bad severity"),
                         ("fog:", "bad severity"), ("fog:4-2", "bad severity"), (" , ", "empty")):
        with pytest.raises(DataError, match="^--corrupt: ") as info:
            parse_corruptions(bad)
        assert message in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(DataError, match="unknown corruption"):
        corrupt_image(Image.new("RGB", (8, 8)), Corruption("snow", 1), "k")
