"""Training the ``lite`` heads on a captions JSONL split, in minutes on 2 CPU cores.

The backbones are frozen, so their pooled features are extracted once and cached on disk, keyed by
image content hash (and text hash): a second run, with any hyper-parameters, extracts nothing. The
heads are trained with a symmetric multi-positive InfoNCE loss (ITC): a caption is a positive of
every image in the batch whose caption list holds the same normalised sentence, so the many
duplicate captions of UCM-Captions are never pushed apart from images they truly describe.
Training images are augmented with random dihedral views (rotations and flips).

``train_lite`` writes the heads, ``config.json`` and ``MODEL_CARD.md`` into the output folder and,
unless told not to, rebuilds the retrieval captioner's reference set from the same split.
"""

from __future__ import annotations

import math
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..assets import ASSETS
from ..data.readers import read_captions_jsonl
from ..encoders.lite import (
    DEFAULT_IMAGE_PARTS,
    IMAGE_SIZE,
    STORAGE_DTYPE,
    TEXT_PARTS,
    TEXT_SPEC,
    LiteEncoder,
    LiteHeadConfig,
    build_heads,
    part_slices,
    round_to_storage,
    save_heads,
)
from ..encoders.lite_features import DEFAULT_CACHE, FeatureCache, Progress, SplitData, load_split
from ..errors import DataError
from ..metrics import recall_from_scores, sampling_error
from ..metrics.ceiling import strict_ceiling

MODEL_CARD_TEMPLATE = ASSETS / "templates" / "lite_model_card.md.j2"

__all__ = ["FeatureCache", "LiteTrainConfig", "SplitData", "embed_split", "evaluate_embeddings", "load_split", "model_card",
           "train_heads", "train_lite"]


@dataclass
class LiteTrainConfig:
    """Everything ``train_lite`` needs; ``data`` and ``output`` have no default on purpose."""

    data: str | Path | None = None          # captions JSONL file or its folder, e.g. ../shared/data/ucm_captions
    output: str | Path | None = None        # model folder to write (heads, config.json, MODEL_CARD.md)
    train_split: str = "train"
    val_split: str | None = "val"           # None: no evaluation
    cache_dir: str | Path = DEFAULT_CACHE   # frozen-backbone feature cache (content-keyed)
    reference_output: str | Path | None = None   # rebuild the retrieval captioner's reference set here
    epochs: int = 12
    batch_size: int = 256                   # (image, caption) pairs per step
    lr: float = 5e-4
    weight_decay: float = 0.5
    warmup_steps: int = 50
    temperature: float = 0.05               # initial value
    learn_temperature: bool = True
    seed: int = 0
    dim: int = 256                          # per member
    hidden: int = 256                       # MLP branch width; 0: linear heads
    members: int = 4                        # independently trained head pairs (seeds seed, seed+1, ...)
    dropout: float = 0.5
    input_dropout: float = 0.5
    image_size: int = IMAGE_SIZE
    image_parts: list[str] = field(default_factory=lambda: list(DEFAULT_IMAGE_PARTS))
    text_parts: list[str] = field(default_factory=lambda: list(TEXT_PARTS))
    train_views: list[int] = field(default_factory=lambda: [0, 1, 2, 3])   # dihedral augmentation
    views: list[int] = field(default_factory=lambda: [0, 1, 2, 3])         # encoding-time views (TTA)
    max_images: int | None = None           # first N training images only (quick runs, tests)
    threads: int | None = None              # torch threads (None: leave as is)
    device: str = "cpu"
    command: str | None = None              # recorded in the model card

    def head_config(self) -> LiteHeadConfig:
        return LiteHeadConfig(image_size=self.image_size, image_parts=list(self.image_parts),
                              text_parts=list(self.text_parts), dim=self.dim, hidden=self.hidden,
                              members=self.members, input_dropout=self.input_dropout, dropout=self.dropout,
                              views=list(self.views))

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


def multi_positive_nce(logits, positives):
    """Mean over rows of -log(softmax mass on the row's positives): duplicates never act as negatives."""
    import torch

    log_prob = logits.log_softmax(dim=1)
    return -(torch.logsumexp(log_prob.masked_fill(~positives, -1e4), dim=1)).mean()


def evaluate_embeddings(image_emb: np.ndarray, text_emb: np.ndarray, dataset, ks=(1, 5, 10)) -> dict:
    """Recall@K, both directions, every protocol of the dataset (percent)."""
    scores = text_emb @ image_emb.T
    out = {}
    for protocol in dataset.protocols:
        t2i = recall_from_scores(scores, dataset.relevant_indices(protocol), ks)
        i2t = recall_from_scores(scores.T, dataset.image_to_text_relevance(protocol), ks)
        out[protocol] = {"t2i": t2i.as_dict(), "i2t": i2t.as_dict()}
    return out


def _to_tensors(split: SplitData, cfg: LiteTrainConfig):
    import torch

    text_cols = part_slices(list(TEXT_PARTS), cfg.text_parts)
    images = torch.from_numpy(np.ascontiguousarray(split.image_feats, dtype=np.float32))
    texts = torch.from_numpy(np.ascontiguousarray(split.text_feats[..., text_cols], dtype=np.float32))
    return images, texts


def train_heads(train: SplitData, cfg: LiteTrainConfig, progress: Progress | None = None,
                on_epoch: Callable[[int, object], None] | None = None):
    """The training loop proper, on cached features (all of ``train``'s views are augmentations).

    Each of ``cfg.members`` head pairs is trained on its own (seed ``cfg.seed + m``); returns (heads, log).
    """
    import torch

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    heads = build_heads(cfg.head_config())
    images, texts = _to_tensors(train, cfg)
    flat_images = images.reshape(-1, images.shape[-1])
    n_groups = int(train.caption_group.max()) + 1 if len(train.caption_group) else 0
    membership = np.zeros((len(train.image_groups), n_groups), dtype=bool)
    for i, groups_of_image in enumerate(train.image_groups):
        membership[i, list(groups_of_image)] = True
    n_pairs, n_views = len(train.caption_image), images.shape[1]
    steps_per_epoch = max(1, math.ceil(n_pairs / cfg.batch_size))
    total = steps_per_epoch * cfg.epochs * cfg.members
    log: list[dict] = []
    step = 0
    for member in range(cfg.members):
        torch.manual_seed(cfg.seed + member)
        rng = np.random.default_rng(cfg.seed + member)
        image_tower, text_tower = heads.image.towers[member], heads.text.towers[member]
        fresh = build_heads(cfg.head_config())   # re-initialise with this member's seed
        image_tower.load_state_dict(fresh.image.towers[0].state_dict())
        text_tower.load_state_dict(fresh.text.towers[0].state_dict())
        with torch.no_grad():
            image_tower.mean.copy_(flat_images.mean(0))
            image_tower.std.copy_(flat_images.std(0).clamp(min=1e-4))
            text_tower.mean.copy_(texts.mean(0))
            text_tower.std.copy_(texts.std(0).clamp(min=1e-4))
        scale = torch.nn.Parameter(torch.tensor(math.log(1.0 / cfg.temperature)), requires_grad=cfg.learn_temperature)
        params = list(image_tower.named_parameters()) + list(text_tower.named_parameters())
        groups_ = [{"params": [p for _, p in params if p.ndim > 1], "weight_decay": cfg.weight_decay},
                   {"params": [p for _, p in params if p.ndim <= 1], "weight_decay": 0.0}]
        if cfg.learn_temperature:
            groups_[1]["params"].append(scale)
        opt = torch.optim.AdamW(groups_, lr=cfg.lr)
        per_member = steps_per_epoch * cfg.epochs
        warmup = min(cfg.warmup_steps, max(1, per_member // 10))
        # not transformers.get_cosine_schedule_with_warmup: its warm-up is s / warmup (a first step at lr 0), this
        # one (s + 1) / warmup; the decay is the same. Switching would change the recipe of the shipped heads.
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: (s + 1) / warmup if s < warmup else
                                                  0.5 * (1 + math.cos(math.pi * (s - warmup) / max(1, per_member - warmup))))
        image_tower.train()
        text_tower.train()
        for epoch in range(cfg.epochs):
            order = rng.permutation(n_pairs)
            running = 0.0
            for start in range(0, n_pairs, cfg.batch_size):
                pairs = order[start:start + cfg.batch_size]
                rows = train.caption_image[pairs]
                views = rng.integers(0, n_views, size=len(pairs))
                img = image_tower(images[torch.from_numpy(rows), torch.from_numpy(views)])
                txt = text_tower(texts[torch.from_numpy(pairs)])
                pos = torch.from_numpy(membership[rows][:, train.caption_group[pairs]])
                logits = scale.exp().clamp(max=100) * img @ txt.T   # images x texts
                loss = 0.5 * (multi_positive_nce(logits, pos) + multi_positive_nce(logits.T, pos.T))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                step += 1
                running += float(loss.detach()) * len(pairs)
                if progress:
                    progress("training", step, total)
            log.append({"member": member, "epoch": epoch + 1, "loss": round(running / n_pairs, 4),
                        "temperature": round(float(1 / scale.detach().exp()), 4)})
            if on_epoch and member == cfg.members - 1:
                heads.eval()
                on_epoch(epoch + 1, heads)
                image_tower.train()
                text_tower.train()
        with torch.no_grad():
            heads.logit_scale[member] = scale.detach()
    heads.eval()
    return heads, log


def embed_split(heads, split: SplitData, cfg: LiteTrainConfig, views: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(image embeddings averaged over dihedral ``views`` (default ``cfg.views``), caption embeddings), normalised."""
    import torch

    images, texts = _to_tensors(split, cfg)
    cols = [split.views.index(v) for v in (cfg.views if views is None else views)]
    with torch.inference_mode():
        emb = heads.image(images[:, cols].reshape(-1, images.shape[-1])).reshape(len(images), len(cols), -1).mean(1)
        emb = torch.nn.functional.normalize(emb, dim=-1)
        temb = heads.text(texts)
    return emb.numpy().astype(np.float32), temb.numpy().astype(np.float32)


CARD_PARAMETERS = ("epochs", "batch_size", "lr", "weight_decay", "warmup_steps", "temperature", "seed", "dim", "hidden",
                   "members", "dropout", "input_dropout", "image_parts", "text_parts", "train_views", "views")


def model_card(cfg: LiteTrainConfig, result: dict, template: Path = MODEL_CARD_TEMPLATE) -> str:
    """``MODEL_CARD.md`` of a trained folder: the Jinja2 ``template`` filled from ``cfg`` and ``train_lite``'s
    summary ``result`` (recipe, data, hyper-parameters, val recall with its sampling error, the ceiling)."""
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(template.parent), undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True, autoescape=False)
    val = result.get("val")
    r1_error = sampling_error(val["recall"]["strict"]["t2i"]["R@1"], val["queries"]) if val else None
    return env.get_template(template.name).render(
        cfg=cfg, result=result, val=val, r1_error=r1_error, storage_dtype=STORAGE_DTYPE,
        hyper_parameters={key: getattr(cfg, key) for key in CARD_PARAMETERS})


def train_lite(cfg: LiteTrainConfig, progress: Progress | None = None) -> dict:
    """Train the lite heads on ``cfg.train_split``, evaluate on ``cfg.val_split``, write the model folder.

    Returns a summary: output folder, weights hash, times, val recall (both directions, both
    protocols) and the strict ceiling. ``progress(stage, done, total)`` is called during long work.
    """
    if cfg.data is None:
        raise DataError("train_lite: no training data given (LiteTrainConfig.data, e.g. ../shared/data/ucm_captions)")
    if cfg.output is None:
        raise DataError("train_lite: no output folder given (LiteTrainConfig.output)")
    bad = [v for v in list(cfg.train_views) + list(cfg.views) if not 0 <= int(v) < 8]
    if bad:
        raise DataError(f"train_lite: dihedral views must be in 0..7, got {bad}")
    data, output = Path(cfg.data), Path(cfg.output)
    cache = FeatureCache(cfg.cache_dir)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    t0 = time.time()
    all_views = sorted(set(cfg.train_views) | set(cfg.views))
    feature_args = dict(device=cfg.device, image_size=cfg.image_size, image_parts=cfg.image_parts)
    train = load_split(data, cfg.train_split, cache, all_views, progress, cfg.max_images, **feature_args)
    val = load_split(data, cfg.val_split, cache, cfg.views, progress, **feature_args) if cfg.val_split else None
    feature_seconds = round(time.time() - t0, 1)
    t1 = time.time()
    heads, log = train_heads(train.with_views(cfg.train_views), cfg, progress)
    train_seconds = round(time.time() - t1, 1)
    result = {
        "output": str(output), "image_spec": cfg.head_config().image_spec, "text_spec": TEXT_SPEC, "train_images": len(train.image_ids),
        "train_captions": int(len(train.caption_image)), "feature_seconds": feature_seconds,
        "train_seconds": train_seconds, "temperature": log[-1]["temperature"] if log else cfg.temperature,
        "log": log, "machine": f"{platform.machine()}, torch threads {_threads()}",
    }
    round_to_storage(heads)   # the val numbers below are those of the weights as stored
    if val is not None:
        dataset = read_captions_jsonl(data, split=cfg.val_split)
        image_emb, text_emb = embed_split(heads, val, cfg)
        result["val"] = {
            "images": len(dataset.images), "queries": len(dataset.queries),
            "recall": evaluate_embeddings(image_emb, text_emb, dataset),
            "strict_ceiling": {d: {f"R@{k}": round(v, 2) for k, v in strict_ceiling(dataset, (1, 5, 10), d).items()}
                               for d in ("t2i", "i2t")},
        }
    digest = save_heads(heads, cfg.head_config(), output,
                        extra={"trained_on": f"{data.name}:{cfg.train_split}", "train": cfg.to_dict(),
                               "val": result.get("val")})
    result["heads_sha256"] = digest
    if cfg.reference_output is not None:
        from ..captioners.retrieval import build_reference

        encoder = LiteEncoder(output, device=cfg.device)
        ref = build_reference(train, encoder, Path(cfg.reference_output), source=f"{data.name}:{cfg.train_split}")
        result["reference"] = ref
    (output / "MODEL_CARD.md").write_text(model_card(cfg, result), encoding="utf-8")
    return result


def _threads() -> int:
    import torch

    return torch.get_num_threads()
