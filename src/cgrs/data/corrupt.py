"""Image corruptions for robustness evaluation: ImageNet-C style, severities 1-5, deterministic.

The corruptions and their severity tables follow ImageNet-C (Hendrycks & Dietterich, ICLR 2019;
github.com/hendrycks/robustness, ``imagenet_c/corruptions.py``) where it defines one, re-implemented
here with numpy, scipy and PIL:

=============== ============================================== ==========================================
name            severity 1 .. 5                                 what
=============== ============================================== ==========================================
gaussian_noise  sigma .08 .12 .18 .26 .38                       additive noise on [0, 1] pixels
defocus_blur    disk radius 3 4 6 8 10 (anti-alias .1 .5 ...)   circular (out-of-focus) kernel
motion_blur     radius 10 15 15 15 20, sigma 3 5 8 12 15        one-sided Gaussian line at a random angle
                                                                in [-45, 45] degrees (ImageMagick's)
jpeg            quality 25 18 15 10 7                           the file written *is* that JPEG
fog             strength 1.5 2 2.5 2.5 3, decay 2 2 1.7 1.5 1.4 plasma fractal (diamond-square) haze
contrast        factor .4 .3 .2 .1 .05                          pixels pulled to the per-channel mean
low_light       value -.1 -.2 -.3 -.4 -.5                       ImageNet-C's brightness, mirrored: the HSV
                                                                value lowered, hue and saturation kept
occlusion       1 2 3 4 5 black squares of 1/4 the short side   cutout-style patches (not in ImageNet-C)
downscale       scale .6 .5 .4 .3 .25                           ImageNet-C pixelate's factors: box down,
                                                                bicubic back up (a coarser sensor)
=============== ============================================== ==========================================

ImageNet-C's pixel sizes are for 224-pixel images; here they scale with the short side / 224, so a
severity degrades a 256- or 1024-pixel image alike. Randomness (noise, angle, fog, patch places)
comes from a seed derived from the image's content key and the corruption name, the same for every
severity: a corrupted image is reproducible, and severity s+1 is severity s made worse (the same
noise field scaled up, the same patches plus one), so recall under a corruption is comparable
across severities.

A spec (``cgrs evaluate --corrupt``) is ``NAME[:SEVERITY],...``: ``fog:3`` is fog at severity 3,
``fog:2-4`` severities 2 to 4, a bare ``fog`` all five (the ImageNet-C protocol), and ``all`` /
``all:3`` every corruption.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from PIL import Image

from ..errors import DataError
from ..io import atomic_write
from .dataset import Dataset, GalleryImage
from .images import load_image

SEVERITIES = (1, 2, 3, 4, 5)
# bump when a corruption's output changes: corrupted files of an older version are not reused
CORRUPTION_VERSION = 1
_BASE = 224.0   # the image size ImageNet-C's pixel parameters are defined for


@dataclass(frozen=True, order=True)
class Corruption:
    """One corruption at one severity (1-5)."""

    name: str
    severity: int

    def __post_init__(self) -> None:
        if self.name not in CORRUPTIONS:
            raise DataError(f"unknown corruption {self.name!r}; allowed: {', '.join(CORRUPTIONS)}")
        if self.severity not in SEVERITIES:
            raise DataError(f"corruption {self.name!r}: severity {self.severity!r} is not one of 1-5")

    @property
    def label(self) -> str:
        return f"{self.name}:{self.severity}"


# --- the corruptions: float32 HxWx3 in [0, 1] -> same; rng and scale (short side / 224) given ---

def _gaussian_noise(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    c = (0.08, 0.12, 0.18, 0.26, 0.38)[s - 1]
    return x + c * rng.standard_normal(x.shape, dtype=np.float32)


def _disk(radius: float, alias_blur: float) -> np.ndarray:
    """A normalised disk kernel, anti-aliased by a small Gaussian (ImageNet-C's 3x3 / 5x5 blur)."""
    half = max(8, int(np.ceil(radius)))
    grid = np.arange(-half, half + 1)
    xx, yy = np.meshgrid(grid, grid)
    disk = (xx ** 2 + yy ** 2 <= radius ** 2).astype(np.float64)
    reach = 1 if radius <= 8 else 2
    from scipy import ndimage  # imported here: scipy is only needed when corrupting

    disk = ndimage.gaussian_filter(disk, alias_blur, truncate=reach / alias_blur, mode="mirror")
    return disk / disk.sum()


def _convolve(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Each channel convolved with ``kernel``, borders mirrored (OpenCV's default), same size out."""
    ph, pw = kernel.shape[0] // 2, kernel.shape[1] // 2
    padded = np.pad(x, ((ph, ph), (pw, pw), (0, 0)), mode="reflect")
    from scipy import signal

    return signal.fftconvolve(padded, kernel[:, :, None], mode="valid", axes=(0, 1)).astype(np.float32)


def _defocus_blur(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    radius, alias = ((3, 0.1), (4, 0.5), (6, 0.5), (8, 0.5), (10, 0.5))[s - 1]
    return _convolve(x, _disk(radius * scale, alias))


def _motion_blur(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    radius, sigma = (v * scale for v in ((10, 3), (15, 5), (15, 8), (15, 12), (20, 15))[s - 1])
    angle = np.deg2rad(rng.uniform(-45, 45))
    width = 2 * int(np.ceil(radius)) + 1                    # ImageMagick's kernel width for a radius
    steps = np.arange(width)
    weights = np.exp(-(steps ** 2) / (2 * sigma ** 2))
    weights /= weights.sum()
    dy = np.round(steps * np.sin(angle)).astype(int)       # the blur trails one way along the angle
    dx = np.round(steps * np.cos(angle)).astype(int)
    pad = width
    padded = np.pad(x, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    h, w = x.shape[:2]
    out = np.zeros_like(x)
    for weight, oy, ox in zip(weights, dy, dx):
        out += weight * padded[pad + oy:pad + oy + h, pad + ox:pad + ox + w]
    return out


def plasma_fractal(size: int, decay: float, rng: np.random.Generator) -> np.ndarray:
    """A ``size`` x ``size`` (power of two) diamond-square height map in [0, 1], wrapping at the edges.

    As in ImageNet-C the random offset of a level spans +-wibble**2, wibble starting at 100 and
    divided by ``decay`` at each finer level.
    """
    if size & (size - 1):
        raise ValueError(f"plasma size must be a power of two, got {size}")
    height = np.zeros((size, size))
    step, wibble = size, 100.0
    while step >= 2:
        half = step // 2
        corners = height[0::step, 0::step]
        right, down = np.roll(corners, -1, axis=1), np.roll(corners, -1, axis=0)
        centres = (corners + right + down + np.roll(down, -1, axis=1)) / 4
        height[half::step, half::step] = centres + rng.uniform(-wibble, wibble, centres.shape) * wibble
        top = (corners + right + centres + np.roll(centres, 1, axis=0)) / 4
        height[0::step, half::step] = top + rng.uniform(-wibble, wibble, top.shape) * wibble
        left = (corners + down + centres + np.roll(centres, 1, axis=1)) / 4
        height[half::step, 0::step] = left + rng.uniform(-wibble, wibble, left.shape) * wibble
        step, wibble = half, wibble / decay
    height -= height.min()
    return height / height.max()


def _fog(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    strength, decay = ((1.5, 2.0), (2.0, 2.0), (2.5, 1.7), (2.5, 1.5), (3.0, 1.4))[s - 1]
    h, w = x.shape[:2]
    haze = plasma_fractal(256, decay, rng)
    if (h, w) != haze.shape:
        from scipy import ndimage

        haze = ndimage.zoom(haze, (h / 256, w / 256), order=1)[:h, :w]
    top = x.max()
    return (x + strength * haze[:, :, None].astype(np.float32)) * top / (top + strength)


def _contrast(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    c = (0.4, 0.3, 0.2, 0.1, 0.05)[s - 1]
    mean = x.mean(axis=(0, 1), keepdims=True)
    return (x - mean) * c + mean


def _low_light(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    c = (0.1, 0.2, 0.3, 0.4, 0.5)[s - 1]
    value = x.max(axis=2, keepdims=True)        # HSV value; scaling RGB by V'/V keeps hue and saturation
    factor = np.divide(np.clip(value - c, 0, 1), value, out=np.zeros_like(value), where=value > 0)
    return x * factor


def _occlusion(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    h, w = x.shape[:2]
    side = max(1, round(min(h, w) / 4))
    tops = rng.integers(0, h - side + 1, size=5)        # five places drawn always: severity s uses s of them
    lefts = rng.integers(0, w - side + 1, size=5)
    out = x.copy()
    for top, left in zip(tops[:s], lefts[:s]):
        out[top:top + side, left:left + side] = 0.0
    return out


def _downscale(x: np.ndarray, s: int, rng: np.random.Generator, scale: float) -> np.ndarray:
    c = (0.6, 0.5, 0.4, 0.3, 0.25)[s - 1]
    h, w = x.shape[:2]
    image = Image.fromarray(_to_uint8(x))
    small = image.resize((max(1, int(w * c)), max(1, int(h * c))), Image.Resampling.BOX)
    return np.asarray(small.resize((w, h), Image.Resampling.BICUBIC), dtype=np.float32) / 255.0


def _jpeg_bytes(image: Image.Image, severity: int) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=(25, 18, 15, 10, 7)[severity - 1])
    return buffer.getvalue()


# every corruption, in the order of ``all``; jpeg is no pixel function (the file written is the JPEG)
_PIXEL: dict[str, Callable[[np.ndarray, int, np.random.Generator, float], np.ndarray] | None] = {
    "gaussian_noise": _gaussian_noise, "defocus_blur": _defocus_blur, "motion_blur": _motion_blur, "jpeg": None,
    "low_light": _low_light, "fog": _fog, "contrast": _contrast, "occlusion": _occlusion, "downscale": _downscale,
}
CORRUPTIONS: tuple[str, ...] = tuple(_PIXEL)


def _to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


def corruption_rng(key: str, name: str, seed: int = 0) -> np.random.Generator:
    """The generator of one image's corruption: from its content key and the corruption name (not the severity)."""
    digest = hashlib.sha256(f"cgrs-corrupt:{seed}:{name}:{key}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def corrupt_image(image: Image.Image, corruption: Corruption, key: str, seed: int = 0) -> Image.Image:
    """The corrupted copy of ``image`` (RGB, same size), reproducible from ``key`` and ``seed``.

    Args:
        image: the clean image (converted to RGB).
        corruption: which corruption and severity.
        key: the image's content key (``GalleryImage.key``): the seed of its randomness.
        seed: a further seed, for a second draw of the same corruptions.

    Returns:
        A new RGB image of the same size.

    Example:
        >>> corrupt_image(load_image(path), Corruption("fog", 3), key=content_hash(path))
    """
    image = image.convert("RGB")
    if corruption.name == "jpeg":
        with Image.open(io.BytesIO(_jpeg_bytes(image, corruption.severity))) as decoded:
            return decoded.convert("RGB")
    x = np.asarray(image, dtype=np.float32) / 255.0
    scale = min(x.shape[:2]) / _BASE
    y = _PIXEL[corruption.name](x, corruption.severity, corruption_rng(key, corruption.name, seed), scale)
    return Image.fromarray(_to_uint8(y))


def corrupt_dataset(dataset: Dataset, corruption: Corruption, out_dir: str | Path, seed: int = 0,
                    progress: Callable[[int], None] | None = None) -> Dataset:
    """The dataset with every gallery image corrupted: the files are written once, then reused.

    Each corrupted image is written under ``out_dir/v<version>-seed<seed>/<name>/<severity>`` as
    ``<clean key>.png`` (``.jpg`` for ``jpeg``, the compressed file itself), atomically, so an
    interrupted run resumes. The gallery entries point at those files, so their content keys (and the
    embedding and caption store entries) are their own; image ids, queries and relevance are unchanged.

    Args:
        dataset: the clean dataset.
        corruption: which corruption and severity.
        out_dir: the root folder of corrupted images (e.g. ``<cache dir>/corrupted``).
        seed: a further seed (0 by default).
        progress: called with the number of images done since the last call.

    Returns:
        A new Dataset named ``<name>+<corruption>:<severity>``.

    Example:
        >>> foggy = corrupt_dataset(open_dataset(folder, "val"), Corruption("fog", 3), ".cgrs-cache/corrupted")
    """
    folder = Path(out_dir) / f"v{CORRUPTION_VERSION}-seed{seed}" / corruption.name / str(corruption.severity)
    suffix = ".jpg" if corruption.name == "jpeg" else ".png"
    images = []
    for image in dataset.images:
        key = image.key
        path = folder / f"{key}{suffix}"
        if not path.is_file():
            clean = load_image(image.path)
            atomic_write(path, _jpeg_bytes(clean, corruption.severity) if corruption.name == "jpeg"
                         else lambda handle: corrupt_image(clean, corruption, key, seed).save(handle, format="PNG"))
        images.append(GalleryImage(image.image_id, path, image.platform))
        if progress:
            progress(1)
    return Dataset(f"{dataset.name}+{corruption.label}", images, dataset.queries, dataset.relevance,
                   dataset.default_protocol)


def _severities(text: str, item: str, flag: str) -> list[int]:
    bounds = text.split("-")
    try:
        low, high = (int(bounds[0]), int(bounds[-1])) if len(bounds) <= 2 else (0, 0)
    except ValueError:
        low = high = 0
    if not (1 <= low <= high <= 5):
        raise DataError(f"{flag}: bad severity in {item!r}; a severity is 1-5 or a range such as 2-4")
    return list(range(low, high + 1))


def parse_corruptions(spec: str, flag: str = "--corrupt") -> list[Corruption]:
    """Parse ``NAME[:SEVERITY],...`` into corruptions, in the order given, without duplicates.

    Args:
        spec: e.g. ``"fog:3,jpeg:1-2,contrast"`` (a bare name: severities 1-5; ``all``: every corruption).
        flag: the option named in error messages.

    Returns:
        The list of ``Corruption`` to run.

    Raises:
        DataError: an unknown name or severity, naming ``flag`` and what is allowed.

    Example:
        >>> [c.label for c in parse_corruptions("fog:3,jpeg:1-2")]
        ['fog:3', 'jpeg:1', 'jpeg:2']
    """
    out: list[Corruption] = []
    items = [item.strip() for item in spec.split(",") if item.strip()]
    if not items:
        raise DataError(f"{flag}: empty; give NAME[:SEVERITY],... with NAME one of {', '.join(CORRUPTIONS)} or all")
    for item in items:
        name, colon, severity = item.partition(":")
        name = name.strip().lower().replace("-", "_")
        names = list(CORRUPTIONS) if name == "all" else [name]
        if name != "all" and name not in CORRUPTIONS:
            raise DataError(f"{flag}: unknown corruption {name!r}; allowed: {', '.join(CORRUPTIONS)} (or all), "
                            "each as NAME or NAME:SEVERITY with SEVERITY 1-5 or a range such as 2-4")
        levels = _severities(severity.strip(), item, flag) if colon else list(SEVERITIES)
        out.extend(Corruption(n, level) for n in names for level in levels)
    return list(dict.fromkeys(out))
