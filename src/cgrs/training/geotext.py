"""Fine-tuning the GeoText-1652 baseline on a GeoText ``train.json`` (``cgrs train --model geotext``).

As the official ``re_bbox`` recipe: AdamW (betas 0.9/0.98, eps 1e-8, weight decay 0.01 except
biases and norms), lr 3e-5 with linear warm-up over the first 10% of the optimiser steps and
linear decay to 0, batch 24 per device, one epoch, usually from ``geotext_official_checkpoint.pth``.
Added: gradient accumulation, mixed precision (fp16 with loss scaling, or bf16), optional gradient
clipping, and checkpoints that resume exactly (weights, optimiser, schedule, scaler, RNG and the
position in the epoch) every ``save_every`` optimiser steps and at the end.

Multi-GPU uses an existing launcher: ``torchrun --nproc_per_node=N -m cgrs.cli train --model geotext ...``
or ``accelerate launch``; both set ``RANK``/``WORLD_SIZE``/``LOCAL_RANK``, and the loop then runs
DistributedDataParallel (NCCL on CUDA, gloo on CPU), gathers ITC features across ranks and lets
rank 0 write the checkpoints. The official script's per-parameter ``lr_mult`` has no effect there
(``Bench.__init__`` empties ``init_params``), so all parameters share one learning rate here too.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist
from torch import nn

from ..encoders.geotext.checkpoint import load_checkpoint, load_into, save_checkpoint
from ..encoders.geotext.config import GeoTextConfig
from ..encoders.geotext.encoder import load_tokenizer, resolve_config
from ..encoders.geotext.model import GeoTextModel
from ..errors import DataError, ModelLoadError
from .geotext_data import Collate, EpochSampler, GeoTextTrainDataset, read_train_json
from .losses import LossWeights, box_losses, itc_loss, matching_loss, spatial_loss, total_loss

Progress = Callable[[str, int, int], None]
LAST = "checkpoint_last.pth"
NO_DECAY = ("bias", "LayerNorm.weight", "norm.weight", "norm1.weight", "norm2.weight")   # substrings of the names


@dataclass
class GeoTextTrainConfig:
    """Everything ``train_geotext`` needs; ``data`` and ``output`` have no default on purpose."""

    data: str | Path | None = None              # GeoText train.json
    output: str | Path | None = None            # folder for checkpoints and the log
    image_root: str | Path | None = None        # default: images/ beside train.json, else its folder
    init_checkpoint: str | Path | None = None   # e.g. geotext_official_checkpoint.pth (None: random init)
    tokenizer: str = "bert-base-uncased"        # BERT vocab: local folder or hub id
    model_config: str | None = None             # official | tiny | JSON path (default: the checkpoint's, else official)
    epochs: int = 1
    batch_size: int = 24                        # per device
    lr: float = 3e-5
    weight_decay: float = 0.01
    warmup: float = 0.1                         # fraction of optimiser steps (< 1) or a step count
    grad_accum: int = 1
    mixed_precision: str = "auto"               # auto | no | fp16 | bf16 (auto: bf16/fp16 on CUDA, no on CPU)
    max_grad_norm: float | None = None          # the official recipe does not clip
    grounding_weight: float = 0.1
    spatial_weight: float = 0.1                 # the official script effectively uses 1.0
    augment: bool = True
    seed: int = 42
    num_workers: int = 2
    save_every: int = 1000                      # optimiser steps between checkpoints
    log_every: int = 50
    max_steps: int | None = None                # stop early (the schedule still spans all epochs)
    resume: bool = True                         # continue from output/checkpoint_last.pth when present
    device: str | None = None                   # default: cuda:<LOCAL_RANK> when available, else cpu
    trust_checkpoint: bool = False              # unpickle init_checkpoint with weights_only=False
    check_files: bool = True
    command: str | None = None                  # recorded in the log

    def to_dict(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(self).items()}


class TrainingModule(nn.Module):
    """Wraps the model so one ``forward`` computes every loss (what DDP needs to sync gradients)."""

    def __init__(self, model: GeoTextModel, weights: LossWeights) -> None:
        super().__init__()
        self.model = model
        self.weights = weights

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return compute_losses(self.model, batch, self.weights)


def compute_losses(model: GeoTextModel, batch: dict[str, torch.Tensor], weights: LossWeights,
                   generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """The four losses and their weighted ``total`` for one collated batch."""
    image_tokens = model.embed_image(batch["pixels"])
    text_embeds = model.embed_text(batch["input_ids"], batch["attention_mask"])
    image_feat, text_feat = model.image_feat(image_tokens), model.text_feat(text_embeds)
    idx = batch["idx"]
    parts = {"itc": itc_loss(image_feat, text_feat, model.temp, idx),
             "itm": matching_loss(model, image_tokens, image_feat, text_embeds, batch["attention_mask"], text_feat,
                                  idx, generator)}
    if "region_image" in batch:
        rows = batch["region_image"]
        sentence = model.embed_text(batch["region_ids"], batch["region_mask"])
        pred = model.predict_bbox(image_tokens[rows], sentence, batch["region_mask"])
        l1, giou = box_losses(pred, batch["region_boxes"])
        parts["grounding"] = l1 + giou
        spatial = spatial_loss(model, model.feature_map(image_tokens), rows, batch["region_boxes"])
        if spatial is not None:
            parts["spatial"] = spatial
    parts["total"] = total_loss(parts, weights)
    return parts


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            (no_decay if any(key in name for key in NO_DECAY) else decay).append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _dist_setup(requested: str | None) -> tuple[int, int, torch.device, bool]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(requested or (f"cuda:{local}" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        torch.cuda.set_device(device)
    created = world > 1 and not dist.is_initialized()
    if created:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return rank, world, device, created


def _precision(mode: str, device: torch.device) -> torch.dtype | None:
    if mode == "auto":
        return (torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16) if device.type == "cuda" else None
    choices = {"no": None, "fp32": None, "fp16": torch.float16, "bf16": torch.bfloat16}
    if mode not in choices:
        raise DataError(f"mixed_precision must be auto, no, fp16 or bf16, got {mode!r}")
    if choices[mode] is torch.float16 and device.type != "cuda":
        raise DataError("mixed_precision fp16 needs a CUDA device (use bf16 or no on CPU)")
    return choices[mode]


def _rng_state(device: torch.device) -> dict[str, Any]:
    state = {"torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _check_config(cfg: GeoTextTrainConfig) -> None:
    if cfg.data is None:
        raise DataError("train_geotext: no training file given (GeoTextTrainConfig.data, a GeoText train.json)")
    if cfg.output is None:
        raise DataError("train_geotext: no output folder given (GeoTextTrainConfig.output)")
    if cfg.grad_accum < 1 or cfg.batch_size < 1 or cfg.epochs < 1:
        raise DataError("train_geotext: epochs, batch_size and grad_accum must be >= 1")


class _Run:
    """One training run, in the parts ``train_geotext`` goes through: model, data, optimisation, resume,
    then epochs of optimiser steps. Built in that order (the random-number streams depend on it)."""

    def __init__(self, cfg: GeoTextTrainConfig) -> None:
        self.cfg = cfg
        self.rank, self.world, self.device, self.created_group = _dist_setup(cfg.device)
        self.out = Path(cfg.output)
        self.out.mkdir(parents=True, exist_ok=True)
        self.last = self.out / LAST
        torch.manual_seed(cfg.seed + self.rank)
        self._build_model()
        self._build_data()
        self._build_optimisation()
        self.step, self.epoch, self.consumed = 0, 0, 0   # optimiser steps done; current epoch; batches of it consumed
        self.last_losses: dict[str, float] = {}
        if cfg.resume and self.last.is_file():
            self._resume()

    def _build_model(self) -> None:
        """The model (from the init checkpoint, else random) on the device, and the BERT tokenizer."""
        cfg = self.cfg
        init = load_checkpoint(cfg.init_checkpoint, cfg.trust_checkpoint) if cfg.init_checkpoint else None
        self.model_config: GeoTextConfig = resolve_config(cfg.model_config, init.geotext_config if init else None)
        self.model = GeoTextModel(self.model_config)
        if init is not None:
            load_into(self.model, init.state_dict, f"init checkpoint {cfg.init_checkpoint}")
        self.model.to(self.device)
        self.tokenizer = load_tokenizer(cfg.tokenizer)

    def _build_data(self) -> None:
        """The augmented dataset, this rank's sampler and the schedule's length in optimiser steps."""
        cfg, mc = self.cfg, self.model_config
        records = read_train_json(cfg.data, cfg.image_root, cfg.check_files)
        self.dataset = GeoTextTrainDataset(records, mc.image_res, mc.image_mean, mc.image_std, mc.max_words_train,
                                           cfg.augment, cfg.seed)
        self.sampler = EpochSampler(len(self.dataset), cfg.seed, self.rank, self.world)
        batches_per_epoch = self.sampler.per_rank // cfg.batch_size
        if batches_per_epoch < cfg.grad_accum:
            raise DataError(f"{cfg.data}: {len(self.dataset)} records give {batches_per_epoch} batches of {cfg.batch_size} "
                            f"per device, fewer than grad_accum={cfg.grad_accum}")
        self.steps_per_epoch = batches_per_epoch // cfg.grad_accum
        self.total_steps = self.steps_per_epoch * cfg.epochs

    def _build_optimisation(self) -> None:
        """AdamW, linear warm-up and decay (transformers' schedule, the official ``linear``), AMP, DDP."""
        from transformers import get_linear_schedule_with_warmup

        cfg, device = self.cfg, self.device
        warmup = int(self.total_steps * cfg.warmup) if cfg.warmup < 1 else int(cfg.warmup)
        self.optimizer = torch.optim.AdamW(param_groups(self.model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.98),
                                           eps=1e-8)
        self.scheduler = get_linear_schedule_with_warmup(self.optimizer, warmup, self.total_steps)
        self.amp_dtype = _precision(cfg.mixed_precision, device)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype is torch.float16)
        module = TrainingModule(self.model, LossWeights(grounding=cfg.grounding_weight, spatial=cfg.spatial_weight))
        self.runner: nn.Module = module
        if self.world > 1:
            self.runner = nn.parallel.DistributedDataParallel(
                module, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)

    def _resume(self) -> None:
        """Continue from ``checkpoint_last.pth``: weights, optimiser, schedule, scaler, RNG, position."""
        state = torch.load(self.last, map_location="cpu", weights_only=True)
        if state.get("format_train") != "cgrs-geotext-train/1":
            raise ModelLoadError(f"{self.last} is not a resumable training checkpoint of this project")
        load_into(self.model, state["model"], f"checkpoint {self.last}")
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["lr_scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        saved_world = int(state.get("world_size", 1))
        if saved_world != self.world:
            raise DataError(f"{self.last} was written by {saved_world} process(es), this run has {self.world}: resume "
                            f"with the same number, or start a new output folder with init_checkpoint={self.last}")
        self.step, self.epoch, self.consumed = int(state["step"]), int(state["epoch"]), int(state["batches_in_epoch"])
        rng = state["rng"]
        _set_rng_state(rng[self.rank] if isinstance(rng, list) else rng, self.device)

    def save(self, path: Path) -> None:
        """A checkpoint that resumes exactly (every rank's RNG gathered; rank 0 writes)."""
        rngs: Any = _rng_state(self.device)
        if self.world > 1:
            gathered: list[Any] = [None] * self.world
            dist.all_gather_object(gathered, {k: v.cpu() for k, v in rngs.items()})
            rngs = gathered
        if self.rank == 0:
            save_checkpoint(path, self.model, self.model_config, optimizer=self.optimizer.state_dict(),
                            lr_scheduler=self.scheduler.state_dict(), scaler=self.scaler.state_dict(), step=self.step,
                            epoch=self.epoch, batches_in_epoch=self.consumed, rng=rngs, world_size=self.world,
                            train_config=self.cfg.to_dict(), format_train="cgrs-geotext-train/1")
        if self.world > 1:
            dist.barrier()

    def train(self, progress: Progress | None) -> None:
        """Epochs until the schedule or ``max_steps`` ends; a checkpoint every ``save_every`` steps and per epoch."""
        cfg = self.cfg
        stop = cfg.max_steps if cfg.max_steps is not None else self.total_steps
        self.runner.train()
        while self.epoch < cfg.epochs and self.step < stop:
            self._train_epoch(stop, progress)
            if self.consumed >= self.steps_per_epoch * cfg.grad_accum:
                self.epoch, self.consumed = self.epoch + 1, 0
                self.save(self.last)
                if self.rank == 0:
                    shutil.copyfile(self.last, self.out / f"checkpoint_epoch{self.epoch - 1}.pth")

    def _train_epoch(self, stop: int, progress: Progress | None) -> None:
        """The rest of the current epoch (from the batch a resumed run stopped at)."""
        cfg, device = self.cfg, self.device
        self.dataset.set_epoch(self.epoch)
        self.sampler.set_epoch(self.epoch, skip=self.consumed * cfg.batch_size)
        loader = torch.utils.data.DataLoader(
            self.dataset, batch_size=cfg.batch_size, sampler=self.sampler,
            collate_fn=Collate(self.tokenizer, self.model_config.max_tokens), num_workers=cfg.num_workers,
            drop_last=True, pin_memory=device.type == "cuda",
            generator=torch.Generator().manual_seed(cfg.seed + self.epoch))   # leaves the global RNG alone
        sums: dict[str, float] = {}
        for batch in loader:
            if self.consumed >= self.steps_per_epoch * cfg.grad_accum or self.step >= stop:
                break
            final_micro = (self.consumed + 1) % cfg.grad_accum == 0
            for name, value in self._backward({k: v.to(device, non_blocking=True) for k, v in batch.items()},
                                              final_micro).items():
                sums[name] = sums.get(name, 0.0) + float(value.detach())
            self.consumed += 1
            if not final_micro:
                continue
            self._optimizer_step()
            self.last_losses = {k: v / cfg.grad_accum for k, v in sums.items()}
            sums = {}
            if progress:
                progress("train", self.step, self.total_steps)
            self._log()
            if self.step % cfg.save_every == 0:
                self.save(self.last)

    def _backward(self, batch: dict[str, torch.Tensor], final_micro: bool) -> dict[str, torch.Tensor]:
        """Losses of one micro-batch, gradients accumulated (DDP syncs only on the last micro-batch)."""
        sync = self.runner.no_sync() if (self.world > 1 and not final_micro) else contextlib.nullcontext()
        autocast = (torch.autocast(self.device.type, dtype=self.amp_dtype) if self.amp_dtype is not None
                    else contextlib.nullcontext())
        with sync:
            with autocast:
                losses = self.runner(batch)
            self.scaler.scale(losses["total"] / self.cfg.grad_accum).backward()
        return losses

    def _optimizer_step(self) -> None:
        if self.cfg.max_grad_norm:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.max_grad_norm)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        self.scheduler.step()
        self.step += 1

    def _log(self) -> None:
        if self.rank == 0 and (self.step % self.cfg.log_every == 0 or self.step == 1):
            with open(self.out / "train_log.jsonl", "a", encoding="utf-8") as fh:
                fh.write(json.dumps({"step": self.step, "epoch": self.epoch, "lr": self.scheduler.get_last_lr()[0],
                                     **{k: round(v, 6) for k, v in self.last_losses.items()}}) + "\n")


def train_geotext(cfg: GeoTextTrainConfig, progress: Progress | None = None) -> dict[str, Any]:
    """Train (or resume) and return a summary: output folder, final checkpoint, steps, last losses.

    ``progress(stage, done, total)`` is called once per optimiser step ("train" stage).

        train_geotext(GeoTextTrainConfig(data="train.json", output="runs/a", init_checkpoint="official.pth"))
    """
    _check_config(cfg)
    run = _Run(cfg)
    started = time.perf_counter()
    run.train(progress)
    run.save(run.last)
    if run.created_group:
        dist.destroy_process_group()
    return {"output": str(run.out), "checkpoint": str(run.last), "steps": run.step, "total_steps": run.total_steps,
            "epochs_done": run.epoch, "losses": run.last_losses, "seconds": round(time.perf_counter() - started, 2),
            "world_size": run.world, "device": str(run.device),
            "mixed_precision": str(run.amp_dtype).replace("torch.", "") if run.amp_dtype else "no"}
