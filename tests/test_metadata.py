"""Image metadata (EXIF GPS and time, GeoTIFF), its store, and the place / time / folder / platform filters."""

import json
import warnings
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, TiffImagePlugin
from PIL.TiffImagePlugin import IFDRational

import cgrs.data.metadata as metadata
from cgrs.data import GalleryMeta, ImageMeta, MetadataStore, Where, parse_where, read_geotext_json, read_image_folder
from cgrs.data.filters import haversine_km
from cgrs.data.metadata import read_meta
from cgrs.errors import DataError


def _dms(value: float) -> tuple[float, float, float]:
    degrees, rest = divmod(abs(value) * 3600, 3600)
    minutes, seconds = divmod(rest, 60)
    return degrees, minutes, round(seconds, 4)


def photo(path: Path, lat=None, lon=None, alt=None, taken=None, offset=None, make=None, shade=0) -> Path:
    """A small JPEG carrying the EXIF GPS position, altitude, capture time and maker given."""
    exif = Image.Exif()
    if lat is not None:
        exif.get_ifd(0x8825).update({1: "N" if lat >= 0 else "S", 2: _dms(lat), 3: "E" if lon >= 0 else "W", 4: _dms(lon)})
        if alt is not None:
            exif.get_ifd(0x8825).update({5: b"\x01" if alt < 0 else b"\x00", 6: abs(alt)})
    if taken is not None:
        exif.get_ifd(0x8769)[0x9003] = taken
        if offset is not None:
            exif.get_ifd(0x8769)[0x9011] = offset
    if make is not None:
        exif[0x010F] = make
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (16, 12), (shade % 256, 80, 120)).save(path, exif=exif)
    return path


def test_exif_gps_signs_altitude_and_time_are_read(tmp_path):
    sydney = read_meta(photo(tmp_path / "s.jpg", -33.8568, 151.2153, alt=-12.5, taken="2024:05:01 10:30:00",
                             offset="+10:00"))
    assert sydney.lat == pytest.approx(-33.8568, abs=1e-6) and sydney.lon == pytest.approx(151.2153, abs=1e-6)
    assert sydney.alt == pytest.approx(-12.5)                     # altitude reference 1: below sea level
    assert sydney.taken_at == datetime(2024, 5, 1, 0, 30, tzinfo=timezone.utc)   # the offset makes it UTC-aware
    nyc = read_meta(photo(tmp_path / "n.jpg", 40.7128, -74.006, alt=10.0, taken="2023:12:31 23:59:59"))
    assert nyc.lat == pytest.approx(40.7128, abs=1e-6) and nyc.lon == pytest.approx(-74.006, abs=1e-6)
    assert nyc.alt == pytest.approx(10.0)
    assert nyc.taken_at == datetime(2023, 12, 31, 23, 59, 59) and nyc.taken_at.tzinfo is None   # naive: local
    assert read_meta(photo(tmp_path / "d.jpg", make="DJI")).platform == "drone"
    assert read_meta(photo(tmp_path / "plain.jpg")) == ImageMeta()


def test_broken_or_missing_exif_is_no_metadata_not_a_crash(tmp_path):
    bad_gps = Image.Exif()
    bad_gps.get_ifd(0x8825).update({1: "N", 2: (IFDRational(48, 0), 0, 0), 3: "E", 4: (11, 0, 0)})   # 48/0 degrees
    bad_gps.get_ifd(0x8769)[0x9003] = "    :  :     :  :  "         # a blank camera clock
    Image.new("RGB", (8, 8)).save(tmp_path / "gps.jpg", exif=bad_gps)
    assert read_meta(tmp_path / "gps.jpg") == ImageMeta()
    Image.new("RGB", (8, 8)).save(tmp_path / "junk.jpg", exif=b"Exif\x00\x00MM\x00*\x00\x00\x00\x08\x00\x09\xff\xff")
    with warnings.catch_warnings():
        warnings.simplefilter("error")                  # and silently: no "Corrupt EXIF data" per image
        assert read_meta(tmp_path / "junk.jpg") == ImageMeta()
    out_of_range = photo(tmp_path / "far.jpg", 10.0, 20.0)
    exif = Image.open(out_of_range).getexif()
    exif.get_ifd(0x8825)[2] = (123.0, 0.0, 0.0)                     # latitude 123: not a place
    Image.new("RGB", (8, 8)).save(out_of_range, exif=exif)
    assert read_meta(out_of_range).lat is None
    (tmp_path / "text.jpg").write_text("not an image")
    assert read_meta(tmp_path / "text.jpg") == ImageMeta()


def _geotiff(path: Path, model_type: int) -> Path:
    tags = TiffImagePlugin.ImageFileDirectory_v2()
    tags[33922], tags.tagtype[33922] = (0.0, 0.0, 0.0, 11.5, 48.2, 0.0), 12      # pixel (0, 0) at lon 11.5, lat 48.2
    tags[33550], tags.tagtype[33550] = (0.001, 0.0005, 0.0), 12
    tags[34735], tags.tagtype[34735] = (1, 1, 0, 2, 1024, 0, 1, model_type, 2048, 0, 1, 4326), 3
    Image.new("RGB", (200, 100)).save(path, tiffinfo=tags)
    return path


def test_geotiff_of_a_geographic_model_gives_its_centre(tmp_path):
    meta = read_meta(_geotiff(tmp_path / "geo.tif", model_type=2))
    assert meta.lon == pytest.approx(11.5 + 100 * 0.001) and meta.lat == pytest.approx(48.2 - 50 * 0.0005)
    assert read_meta(_geotiff(tmp_path / "utm.tif", model_type=1)).lat is None    # projected: skipped


def test_the_store_reads_each_image_once_and_survives_a_cut_line(tmp_path, monkeypatch):
    for i in range(3):
        photo(tmp_path / "g" / f"p{i}.jpg", 48.0 + i, 11.0, taken="2024:01:02 03:04:05", shade=i)
    photo(tmp_path / "g" / "plain.jpg", shade=9)
    store_path = tmp_path / "cache" / metadata.METADATA_FILE
    opened = []
    real_open = metadata.Image.open
    monkeypatch.setattr(metadata.Image, "open", lambda *a, **k: opened.append(a[0]) or real_open(*a, **k))
    images = read_image_folder(tmp_path / "g").images
    assert MetadataStore(store_path).fill(images) == 4 and len(opened) == 4
    opened.clear()
    again = MetadataStore(store_path)                        # a second index run: new objects, same files
    fresh = read_image_folder(tmp_path / "g").images
    assert again.fill(fresh) == 0 and opened == []
    metas = again.get_many([image.key for image in fresh])
    assert [metas[image.key].lat for image in fresh] == [48.0, 49.0, 50.0, None]
    assert metas[fresh[0].key].taken_at == datetime(2024, 1, 2, 3, 4, 5)
    with open(store_path, "a") as handle:
        handle.write('{"key": "cut-by-a-cr')                # a crash in the middle of a line
    photo(tmp_path / "g" / "new.jpg", 1.0, 2.0, shade=20)
    after_crash = MetadataStore(store_path)
    assert len(after_crash) == 4 and after_crash.fill(read_image_folder(tmp_path / "g").images) == 1
    assert len(MetadataStore(store_path)) == 5               # the new line did not join the cut one
    (tmp_path / "file").write_text("x")
    unwritable = MetadataStore(tmp_path / "file" / metadata.METADATA_FILE)   # nowhere to write: kept in memory
    assert unwritable.fill(images) == 4 and len(unwritable) == 4


@pytest.fixture
def gallery(tmp_path):
    """Images with and without metadata in folders a, a/b, ab, c; and their GalleryMeta."""
    shots = {
        "a/munich1.jpg": dict(lat=48.1372, lon=11.5755, taken="2024:05:01 10:00:00", offset="+02:00"),  # 08:00Z
        "a/munich2.jpg": dict(lat=48.1450, lon=11.5800, taken="2024:05:01 23:30:00"),                  # naive
        "a/b/garching.jpg": dict(lat=48.2490, lon=11.6510, taken="2024:05:02 00:30:00", offset="+02:00"),
        "ab/nyc.jpg": dict(lat=40.7128, lon=-74.0060, taken="2024:04:30 12:00:00"),
        "c/fiji_east.jpg": dict(lat=-17.8, lon=178.0),
        "c/fiji_west.jpg": dict(lat=-17.0, lon=-179.5),
        "c/atlantic.jpg": dict(lat=-17.0, lon=0.0),
        "plain1.jpg": {}, "c/plain2.jpg": {},
    }
    for shade, (rel, kw) in enumerate(shots.items()):
        photo(tmp_path / "g" / rel, shade=shade * 20, **kw)
    data = read_image_folder(tmp_path / "g")
    store = MetadataStore(tmp_path / "meta.jsonl")
    store.fill(data.images)
    meta = GalleryMeta.build(data.images, store.get_many(i.key for i in data.images), data.root)
    return [image.image_id for image in data.images], meta


def _hits(gallery, **strings) -> tuple[set[str], int]:
    ids, meta = gallery
    mask, without = parse_where(**strings).mask(meta)
    return {i for i, keep in zip(ids, mask) if keep}, without


def test_near_within_km(gallery):
    assert haversine_km(np.array([48.1372]), np.array([11.5755]), 48.2490, 11.6510)[0] == pytest.approx(13.5, abs=0.2)
    assert _hits(gallery, near="48.14,11.58", within="2") == ({"a/munich1", "a/munich2"}, 2)   # 2 without GPS
    assert _hits(gallery, **{"--near": "48.14,11.58", "--within": "20"})[0] == {"a/munich1", "a/munich2", "a/b/garching"}


def test_bbox_across_the_antimeridian(gallery):
    assert _hits(gallery, bbox="170,-20,-170,-10") == ({"c/fiji_east", "c/fiji_west"}, 2)
    assert _hits(gallery, bbox="-10,-20,10,-10")[0] == {"c/atlantic"}


def test_after_and_before_with_dates_and_times(gallery):
    day, without = _hits(gallery, after="2024-05-01", before="2024-05-01")   # the whole day, in UTC
    assert day == {"a/munich1", "a/munich2", "a/b/garching"} and without == 5          # 5 images carry no time
    assert _hits(gallery, after="2024-05-01T23:00")[0] == {"a/munich2"}               # naive taken as UTC
    assert _hits(gallery, before="2024-05-01T09:00:00+01:00")[0] == {"a/munich1", "ab/nyc"}
    assert _hits(gallery, before="2024-04-30")[0] == {"ab/nyc"}


def test_folder_and_sub_folders(gallery):
    assert _hits(gallery, folder="a")[0] == {"a/munich1", "a/munich2", "a/b/garching"}   # not "ab"
    assert _hits(gallery, folder="./a/b/")[0] == {"a/b/garching"}
    assert _hits(gallery, folder="c", bbox="170,-20,-170,-10")[0] == {"c/fiji_east", "c/fiji_west"}
    ids, meta = gallery
    assert Where().mask(meta) == (None, 0) and Where(min_score=0.2).mask(meta) == (None, 0)


def test_platform_from_geotext_paths(tmp_path):
    records = []
    for rel in ("drone/0839/image-01.jpeg", "0839/image-02.jpeg", "0839/0839.jpg", "street/0839/x1.jpg", "0839/other.jpg"):
        photo(tmp_path / rel, shade=len(records) * 30)
        records.append({"image_id": rel, "image": rel, "caption": ["a building"]})
    (tmp_path / "test.json").write_text(json.dumps(records))
    data = read_geotext_json(tmp_path / "test.json")
    assert [i.platform for i in data.images] == ["drone", "drone", "satellite", "ground", None]
    meta = GalleryMeta.build(data.images, {}, data.root)
    mask, without = parse_where(platform="drone").mask(meta)
    assert mask.tolist() == [True, True, False, False, False] and without == 1
    assert meta.folders == ("drone/0839", "0839", "street/0839")


def test_bad_filters_name_the_parameter():
    for strings, name in [({"near": "48.1"}, "near"), ({"--bbox": "1,2,3,x"}, "--bbox"), ({"within": "0", "near": "1,2"}, "within"),
                          ({"near": "1,2"}, "near"), ({"after": "yesterday"}, "after"), ({"platform": "uav"}, "platform"),
                          ({"before": "2024-01-01", "after": "2024-02-01"}, "before"), ({"folder": "../up"}, "folder"),
                          ({"min-score": "inf"}, "min-score"), ({"colour": "red"}, "colour"),
                          ({"bbox": "1,20,3,10"}, "bbox"), ({"near": "91,0", "within": "1"}, "near")]:
        with pytest.raises(DataError) as info:
            parse_where(**strings)
        assert str(info.value).startswith(name) or repr(name) in str(info.value), (strings, str(info.value))
    with pytest.raises(ValueError, match="within_km"):
        Where(within_km=3)
    assert parse_where(after="2024-05-01", near="", platform=None) == Where(after=datetime(2024, 5, 1).date())
    assert parse_where(after="2024-05-01T12:00Z").after == datetime(2024, 5, 1, 12, tzinfo=timezone.utc)
