"""Inputs as the official GeoText-1652 eval prepares them: ``pre_caption`` text cleaning, bicubic
resize to the model resolution, CLIP mean/std normalisation; plus the training augmentation."""

from __future__ import annotations

import random
import re
from typing import Sequence

import numpy as np
import torch
from PIL import Image, ImageEnhance, ImageOps

from .config import CLIP_MEAN, CLIP_STD

_DROP = re.compile(r"[,.'!?\"()*#:;~]")
_SPACES = re.compile(r"\s{2,}")


def pre_caption(text: str, max_words: int = 50) -> str:
    """The official caption cleaning: lower-case; drop ``, . ' ! ? " ( ) * # : ; ~``; ``-`` and ``/``
    to spaces; ``<person>`` to ``person``; runs of whitespace to one space; at most ``max_words``
    space-separated words. Raises ValueError when nothing is left."""
    text = _DROP.sub("", text.lower()).replace("-", " ").replace("/", " ").replace("<person>", "person")
    text = _SPACES.sub(" ", text).rstrip("\n").strip(" ")
    words = text.split(" ")
    if len(words) > max_words:
        text = " ".join(words[:max_words])
    if not text:
        raise ValueError("pre_caption leaves no text")
    return text


class ImageTransform:
    """PIL image -> (3, R, R) float tensor: RGB, bicubic resize to R x R (no crop), /255, CLIP mean/std."""

    def __init__(self, image_res: int = 384, mean: Sequence[float] = CLIP_MEAN, std: Sequence[float] = CLIP_STD) -> None:
        self.image_res = image_res
        self.mean = torch.tensor(mean, dtype=torch.float32)[:, None, None]
        self.std = torch.tensor(std, dtype=torch.float32)[:, None, None]

    def resize(self, image: Image.Image) -> Image.Image:
        image = image.convert("RGB")
        if image.size != (self.image_res, self.image_res):
            image = image.resize((self.image_res, self.image_res), Image.BICUBIC)
        return image

    def to_tensor(self, image: Image.Image) -> torch.Tensor:
        tensor = torch.from_numpy(np.array(image, dtype=np.uint8)).permute(2, 0, 1).float().div_(255.0)
        return (tensor - self.mean) / self.std

    def __call__(self, image: Image.Image) -> torch.Tensor:
        return self.to_tensor(self.resize(image))

    def batch(self, images: Sequence[Image.Image]) -> torch.Tensor:
        return torch.stack([self(image) for image in images])


class RandomAugment:
    """The training augmentation of the official ``re_bbox`` dataset: ``n`` ops drawn (with
    replacement) from Identity, AutoContrast, Equalize, Brightness, Sharpness, each applied with
    probability 0.5; the enhance ops use the factor ``level / 10 * 1.8 + 0.1`` (1.36 at level 7).

    Pass a ``random.Random`` so a sample's augmentation depends only on its seed (resumable runs).
    """

    OPS = ("Identity", "AutoContrast", "Equalize", "Brightness", "Sharpness")

    def __init__(self, n: int = 2, level: int = 7) -> None:
        self.n = n
        self.factor = level / 10 * 1.8 + 0.1

    def __call__(self, image: Image.Image, rng: random.Random) -> Image.Image:
        for _ in range(self.n):
            op, apply = rng.choice(self.OPS), rng.random() <= 0.5
            if apply and op in ("AutoContrast", "Equalize"):
                image = getattr(ImageOps, op.lower())(image)            # autocontrast, equalize
            elif apply and op in ("Brightness", "Sharpness"):
                image = getattr(ImageEnhance, op)(image).enhance(self.factor)
        return image
