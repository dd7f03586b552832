"""GeoText-1652 ``train.json`` for training: records, the dataset, collation, a resumable sampler.

A record is one caption of one image: ``image_id`` ("0839/image-43.jpeg"), ``image`` (path under
the image root), ``caption``, and region texts ``sentences`` with ``bboxes`` (normalised
cx, cy, w, h; ``null`` when missing). As the official ``re_dataset_bbox``: captions and sentences
go through ``pre_caption`` (30 words), the image is resized bicubic to the model resolution and
augmented (no crop or flip, so boxes stay valid), a region counts when its box has ``cx > 0``
(the first 3 regions), a missing sentence reads "none", and records of one ``image_id`` share the
integer id that groups ITC positives.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import torch

from ..data.images import load_image
from ..encoders.geotext.preprocess import ImageTransform, RandomAugment, pre_caption
from ..errors import DataError

MAX_REGIONS = 3


@dataclass
class TrainRecord:
    image_id: str
    image: Path
    caption: str
    sentences: list[str | None]
    boxes: list[list[float] | None]


def read_train_json(path: str | Path, image_root: str | Path | None = None, check_files: bool = True) -> list[TrainRecord]:
    """Read and validate a GeoText-format training file; errors name the file, record and field."""
    file = Path(path)
    images = file.parent / "images"   # the default root: images/ beside the json (the dataset's layout), else its folder
    root = Path(image_root) if image_root else images if images.is_dir() else file.parent
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise DataError(f"training file not found: {file}") from exc
    except json.JSONDecodeError as exc:
        raise DataError(f"{file}: invalid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from exc
    if not isinstance(data, list) or not data:
        raise DataError(f"{file}: expected a non-empty JSON list of records")
    records = []
    for n, rec in enumerate(data):
        where = f"{file}: record {n}"
        if not isinstance(rec, dict):
            raise DataError(f"{where}: expected an object, got {type(rec).__name__}")
        for name in ("image_id", "image", "caption"):
            if not isinstance(rec.get(name), str) or not rec[name].strip():
                raise DataError(f"{where}: field {name!r} must be a non-empty string")
        sentences = rec.get("sentences") or []
        boxes = rec.get("bboxes") or []
        if not isinstance(sentences, list) or not isinstance(boxes, list):
            raise DataError(f"{where}: fields 'sentences' and 'bboxes' must be lists")
        if len(sentences) != len(boxes):
            raise DataError(f"{where}: {len(sentences)} 'sentences' but {len(boxes)} 'bboxes' (one box per sentence)")
        for j, box in enumerate(boxes):
            if box is not None and (not isinstance(box, list) or len(box) != 4
                                    or not all(isinstance(v, (int, float)) for v in box)):
                raise DataError(f"{where}: field 'bboxes'[{j}] must be [cx, cy, w, h] numbers or null")
        for j, sentence in enumerate(sentences):
            if sentence is not None and not isinstance(sentence, str):
                raise DataError(f"{where}: field 'sentences'[{j}] must be a string or null")
        image = root / rec["image"]
        if check_files and not image.is_file():
            raise DataError(f"{where}: field 'image': image file not found: {image}")
        records.append(TrainRecord(rec["image_id"], image, rec["caption"], list(sentences),
                                   [None if b is None else [float(v) for v in b] for b in boxes]))
    return records


class GeoTextTrainDataset(torch.utils.data.Dataset):
    """Samples ``{pixels, caption, idx, sentences, boxes}``; augmentation is seeded per (seed, epoch,
    index), so a resumed run sees the same images as an uninterrupted one."""

    def __init__(self, records: Sequence[TrainRecord], image_res: int, mean: Sequence[float], std: Sequence[float],
                 max_words: int = 30, augment: bool = True, seed: int = 42) -> None:
        self.records = list(records)
        self.transform = ImageTransform(image_res, mean, std)
        self.augment = RandomAugment(2, 7) if augment else None
        self.max_words = max_words
        self.seed = seed
        self.epoch = 0
        self.image_index = {image_id: n for n, image_id in enumerate(dict.fromkeys(r.image_id for r in self.records))}

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.records)

    def _clean(self, text: str, index: int, field: str) -> str:
        try:
            return pre_caption(text, self.max_words)
        except ValueError as exc:
            raise DataError(f"training record {index}: field {field!r} has no words after text cleaning") from exc

    def __getitem__(self, index: int) -> dict[str, Any]:
        rec = self.records[index]
        image = self.transform.resize(load_image(rec.image))
        if self.augment is not None:
            image = self.augment(image, random.Random(f"{self.seed}:{self.epoch}:{index}"))
        sentences, boxes = [], []
        for j, (sentence, box) in enumerate(zip(rec.sentences[:MAX_REGIONS], rec.boxes[:MAX_REGIONS])):
            if box is None or box[0] <= 0:
                continue
            sentences.append("none" if sentence is None else self._clean(sentence, index, f"sentences[{j}]"))
            boxes.append(box)
        return {"pixels": self.transform.to_tensor(image), "caption": self._clean(rec.caption, index, "caption"),
                "idx": self.image_index[rec.image_id], "sentences": sentences, "boxes": boxes}


class Collate:
    """Stack images, tokenize captions and region sentences (padding to the longest, at most
    ``max_tokens``), and flatten regions with the batch row they belong to."""

    def __init__(self, tokenizer, max_tokens: int = 50) -> None:
        self.tokenizer = tokenizer
        self.max_tokens = max_tokens

    def _tokens(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        batch = self.tokenizer(texts, padding="longest", truncation=True, max_length=self.max_tokens,
                               return_tensors="pt")
        return batch["input_ids"], batch["attention_mask"]

    def __call__(self, samples: list[dict[str, Any]]) -> dict[str, torch.Tensor]:
        ids, mask = self._tokens([s["caption"] for s in samples])
        batch = {"pixels": torch.stack([s["pixels"] for s in samples]), "input_ids": ids, "attention_mask": mask,
                 "idx": torch.tensor([s["idx"] for s in samples], dtype=torch.long)}
        rows = [row for row, s in enumerate(samples) for _ in s["boxes"]]
        if rows:
            r_ids, r_mask = self._tokens([t for s in samples for t in s["sentences"]])
            batch.update(region_image=torch.tensor(rows, dtype=torch.long), region_ids=r_ids, region_mask=r_mask,
                         region_boxes=torch.tensor([b for s in samples for b in s["boxes"]], dtype=torch.float32))
        return batch


class EpochSampler(torch.utils.data.Sampler[int]):
    """A seeded permutation per epoch, split across ranks like ``DistributedSampler`` (padded to a
    multiple of the world size), that can start ``skip`` samples into this rank's share."""

    def __init__(self, size: int, seed: int = 42, rank: int = 0, world: int = 1) -> None:
        self.size, self.seed, self.rank, self.world = size, seed, rank, world
        self.epoch = 0
        self.skip = 0
        self.per_rank = -(-size // world)

    def set_epoch(self, epoch: int, skip: int = 0) -> None:
        self.epoch, self.skip = epoch, skip

    def __iter__(self) -> Iterator[int]:
        order = torch.randperm(self.size, generator=torch.Generator().manual_seed(self.seed + self.epoch)).tolist()
        order += order[:self.per_rank * self.world - self.size]
        return iter(order[self.rank::self.world][self.skip:])

    def __len__(self) -> int:
        return max(self.per_rank - self.skip, 0)
