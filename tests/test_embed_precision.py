"""Reduced-precision embedding of the ``lite`` encoder: which precision ``auto`` picks on which CPU, the
folded fused fp32 network against the packaged module, every natively supported precision (torch) against
fp32 (ONNX Runtime) on real images and texts (cosine >= 0.999 each), the precision in the id, and the
prefetching loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cgrs.cpu import CpuInfo, native_reduced_precisions
from cgrs.data import GalleryImage, load_image
from cgrs.data.loader import load_images, prefetch
from cgrs.encoders import ENCODERS
from cgrs.encoders.lite import LiteEncoder, TowerPrecision, module_maps, pool_parts, resolve_precision
from cgrs.errors import CgrsError, ImageLoadError, ModelLoadError

DEMO = Path(__file__).resolve().parent.parent / "src" / "cgrs" / "assets" / "demo" / "images"
NAMES = ["airplane80", "beach80", "forest80", "harbor80", "storagetanks80", "denseresidential80"]
TEXTS = ["there are many planes at the airport", "a sandy beach next to the blue sea",
         "a dense forest with many green trees", "many boats are docked in the harbor",
         "four white storage tanks", "a dense residential area with many houses and roads"]
SPR = CpuInfo("GenuineIntel", "Sapphire Rapids", frozenset({"avx512f", "avx512_bf16", "amx_bf16", "avx512_fp16"}))


def demo_images() -> list:
    paths = [DEMO / f"{n}.jpg" for n in NAMES]
    if not all(p.is_file() for p in paths):
        pytest.skip("demo images missing")
    return [load_image(p) for p in paths]


@pytest.fixture(scope="module")
def fp32() -> LiteEncoder:
    return LiteEncoder(device="cpu", precision="fp32")


def test_auto_picks_per_tower_by_cpu_flags():
    assert resolve_precision("auto", "cpu", SPR) == TowerPrecision("fp16", "fp32")
    assert resolve_precision("auto", "cpu", CpuInfo("GenuineIntel", "", frozenset({"avx512f", "avx512_bf16"}))) == TowerPrecision()
    assert resolve_precision("auto", "cpu", CpuInfo("AuthenticAMD", "", frozenset({"avx2"}))) == TowerPrecision()
    assert resolve_precision("auto", "cuda:0") == TowerPrecision("fp16", "fp16")
    assert resolve_precision("bf16", "cpu", CpuInfo("", "", frozenset())) == TowerPrecision("bf16", "bf16")
    assert native_reduced_precisions("cpu", SPR) == {"bf16", "fp16"}
    assert TowerPrecision().tag == "" and TowerPrecision("fp16", "bf16").tag == "+image-fp16+text-bf16"
    with pytest.raises(ModelLoadError, match="precision"):
        resolve_precision("int4", "cpu")


def test_precision_option_reaches_the_encoder_and_its_id(fp32):
    assert fp32.id.startswith("lite:default@") and fp32.precision == TowerPrecision()
    forced = ENCODERS.create("lite", device="cpu", precision="fp16")
    assert forced.id.startswith("lite:default+image-fp16+text-fp16@")
    assert forced.id.rpartition("@")[2] == fp32.id.rpartition("@")[2]       # same weights hash
    assert forced.model_id == fp32.id == fp32.model_id
    with pytest.raises(CgrsError, match="precision"):
        ENCODERS.create("lite", device="cpu", precision="half")


def test_fused_fp32_network_matches_the_module(fp32):
    """Folding the batch norms and fusing ReLU6 / residual adds is the same function (to rounding)."""
    import torch

    backbone = fp32.image_backbone
    x = torch.from_numpy(fp32.prepare_images(demo_images()[:3]))
    with torch.inference_mode():
        ref = pool_parts(module_maps(backbone.model, x, {"r3", "r4", "r5", "r6"}), backbone.parts)
        got = backbone._pooled(x)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=1e-4, atol=1e-4 * float(ref.abs().max()))


@pytest.mark.parametrize("precision", ["fp16", "bf16", "auto"])
def test_reduced_precision_agrees_with_fp32(fp32, precision):
    """Every image and text embedding within cosine 0.999 of fp32 (``bf16`` images: 0.998, see
    bench/results/embed.md; ``auto`` never picks it for images). fp32 on the CPU is ONNX Runtime, the
    reduced precisions torch."""
    native = native_reduced_precisions("cpu")
    if precision != "auto" and precision not in native:
        pytest.skip(f"{precision} is not native on this CPU")
    encoder = LiteEncoder(device="cpu", precision=precision)
    images = demo_images()
    ref, got = fp32.encode_images(images), encoder.encode_images(images)
    floor = 0.998 if encoder.precision.image == "bf16" else 0.999
    assert (ref * got).sum(1).min() >= floor
    assert (fp32.encode_texts(TEXTS) * encoder.encode_texts(TEXTS)).sum(1).min() >= 0.999
    prepared = encoder.encode_images(encoder.prepare_images(images))     # what the prefetching loader feeds
    np.testing.assert_array_equal(prepared, got)


def test_prefetch_keeps_order_and_names_a_bad_file(tmp_path):
    paths = [DEMO / f"{n}.jpg" for n in NAMES]
    gallery = [GalleryImage(p.stem, p) for p in paths]
    chunks = [gallery[0:4], gallery[4:6]]
    got = list(prefetch(chunks, lambda ims: [im.size for im in ims], workers=2))
    assert got == [[im.size for im in load_images(c)] for c in chunks]
    plain = list(prefetch(chunks, workers=1, depth=2))
    assert [len(b) for b in plain] == [4, 2]
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not a jpeg")
    with pytest.raises(ImageLoadError, match="broken.jpg"):
        list(prefetch([gallery[:2], [GalleryImage("broken", bad)]]))
    stopped = prefetch([gallery[:2]] * 5)
    next(stopped)
    stopped.close()                                                     # stops the background work
