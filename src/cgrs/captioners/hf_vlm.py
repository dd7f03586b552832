"""The ``transformers`` captioner: local vision-language models through the standard API.

``transformers:<hub id or local folder>`` loads ``AutoProcessor`` + ``AutoModelForImageTextToText``
and captions in batches on CPU or GPU (bf16, else fp16, on GPU by default). Two families:

- chat-template models (Qwen2-VL / Qwen2.5-VL, SmolVLM / Idefics3, LLaVA, ...): the prompt is the
  user turn next to the image; only the newly generated tokens are the caption;
- classic captioners (BLIP, BLIP-2, GIT): they take no instruction. Without a prompt they caption
  unconditionally (the captioner's prompt is then the empty string, so the store key says so); a
  ``prefix`` (or an explicit prompt) is fed as the text the caption continues.

The model loads on the first batch, so ``id`` (model + resolved hub commit or folder content digest +
every generation setting) and a dry run need no weights. Device, dtype and batch size are not in the id:
they change numerics only, and a store filled on a GPU must serve evaluation on a CPU.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from ..data.images import load_image
from ..errors import DataError, ImageLoadError, ModelLoadError
from ..fingerprint import hub_revision, require_hub_copy, weights_fingerprint
from ..registry import Options
from .base import CAPTIONERS, Captioner, CaptionJob, CaptionOutcome, downscale, id_value
from .prompts import PAPER_MAX_TOKENS, PAPER_PROMPT
from .runner import CaptionAbort

log = logging.getLogger(__name__)

CLASSIC_MODEL_TYPES = {"blip", "blip-2", "git"}
NESTED_IMAGE_MODEL_TYPES = {"idefics", "idefics2", "idefics3", "smolvlm", "mllama"}  # images per sample as lists


class TransformersOptions(Options):
    """Options of the ``transformers`` captioner (``model`` comes from the spec; ``prompt``: the caption
    instruction, default the paper's)."""

    model: str | None = Field(None, min_length=1)   # transformers:<hub id or local folder>
    prompt: str | None = None
    revision: str | None = None
    device: str | None = None            # None: cuda when available, else cpu
    dtype: Literal["auto", "float32", "float16", "bfloat16"] = "auto"  # auto: bf16/fp16 on GPU, fp32 on CPU
    batch_size: int = Field(8, ge=1)
    max_new_tokens: int = Field(PAPER_MAX_TOKENS, ge=1)
    do_sample: bool = False              # False: greedy (or beam search with num_beams > 1)
    temperature: float = Field(1.0, gt=0)  # sampling only
    top_p: float = Field(1.0, gt=0, le=1)  # sampling only
    top_k: int | None = Field(None, ge=1)  # sampling only
    num_beams: int = Field(1, ge=1)
    repetition_penalty: float = Field(1.0, gt=0)
    seed: int = 0                        # sampling only (greedy decoding does not depend on it)
    longest_side: int | None = Field(None, ge=8)  # downscale images to this longest side before the processor
    prefix: str | None = None            # classic captioners: text the caption continues
    chat_template: str | None = None     # a Jinja template (or a file) for a processor without one
    trust_remote_code: bool = False
    attn_implementation: str | None = None


def _model_type(model: str, revision: str | None, trust_remote_code: bool) -> tuple[str, str | None]:
    """(model_type, hub commit or None) from the model's config, without loading weights."""
    folder = Path(model).expanduser()
    if folder.is_dir():
        config = folder / "config.json"
        try:
            return str(json.loads(config.read_text(encoding="utf-8")).get("model_type", "")), None
        except FileNotFoundError:
            raise ModelLoadError(f"model folder {folder} has no config.json (save it with save_pretrained)") from None
        except ValueError as exc:
            raise ModelLoadError(f"{config}: invalid JSON: {exc}") from exc
    if folder.suffix or model.startswith((".", "/", "~")):
        raise ModelLoadError(f"model folder not found: {folder}")
    require_hub_copy(model, "captioner transformers", revision)
    try:
        from transformers import AutoConfig

        config = AutoConfig.from_pretrained(model, revision=revision, trust_remote_code=trust_remote_code)
        return str(config.model_type), hub_revision(model, revision, config)
    except Exception as exc:
        raise ModelLoadError(f"cannot read the config of {model!r} (a hub id or a local folder): {exc}") from exc


class TransformersCaptioner(Captioner):
    """Batched local captioning with a transformers image-text-to-text model."""

    is_async = False

    def __init__(self, config: TransformersOptions) -> None:
        self.config = config
        self.batch_size = config.batch_size
        self.model_type, self._commit = _model_type(config.model, config.revision, config.trust_remote_code)
        self.classic = self.model_type in CLASSIC_MODEL_TYPES
        self.prompt = config.prompt or PAPER_PROMPT
        if self.classic:  # no instruction: the prompt (unless the paper's) is the text the caption continues
            own = bool(config.prompt) and config.prompt != PAPER_PROMPT
            if own and config.prefix is not None:
                log.warning("%s takes no instruction; using prefix=%r, not the prompt", self.model_type, config.prefix)
            self.prompt = config.prompt if own and config.prefix is None else config.prefix or ""
        self.id = self._make_id()
        self._model = self._processor = self._device = None

    # -- identity -------------------------------------------------------------------------------
    def _make_id(self) -> str:
        c = self.config
        folder = Path(c.model).expanduser()
        if folder.is_dir():
            name = f"{folder.resolve().name}#{weights_fingerprint(folder, length=10)}"
        else:  # the commit the hub resolved the revision to: new weights under the same name get a new id
            name = f"{c.model}@{self._commit or weights_fingerprint(c.model, c.revision)}"
        parts = [f"max_new_tokens={c.max_new_tokens}", f"do_sample={id_value(c.do_sample)}"]
        if c.do_sample:
            parts += [f"temperature={id_value(c.temperature)}", f"top_p={id_value(c.top_p)}", f"seed={c.seed}"]
            if c.top_k is not None:
                parts.append(f"top_k={c.top_k}")
        if c.num_beams != 1:
            parts.append(f"num_beams={c.num_beams}")
        if c.repetition_penalty != 1.0:
            parts.append(f"repetition_penalty={id_value(c.repetition_penalty)}")
        if c.longest_side:
            parts.append(f"longest_side={c.longest_side}")
        if c.chat_template:
            parts.append(f"chat_template={hashlib.sha256(self._chat_template_text().encode()).hexdigest()[:8]}")
        return f"transformers:{name}?" + "&".join(parts)

    def _chat_template_text(self) -> str:
        template = self.config.chat_template or ""
        path = Path(template[1:] if template.startswith("@") else template)
        if template.startswith("@") or (len(template) < 512 and "{" not in template and path.is_file()):
            try:
                return path.read_text(encoding="utf-8")
            except OSError as exc:
                raise DataError(f"chat template file not readable: {path}: {exc}") from exc
        return template

    # -- loading --------------------------------------------------------------------------------
    def _resolve_device_dtype(self):
        import torch

        device = self.config.device or ("cuda" if torch.cuda.is_available() else "cpu")
        if self.config.dtype != "auto":
            dtype = getattr(torch, self.config.dtype)
        elif device.startswith("cuda"):
            dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        else:
            dtype = torch.float32
        return device, dtype

    def load(self) -> None:
        """Load processor and model (done on the first batch)."""
        if self._model is not None:
            return
        from transformers import AutoProcessor

        from ..text.minilm import quiet_transformers

        transformers = quiet_transformers()

        c = self.config
        common = {"revision": c.revision, "trust_remote_code": c.trust_remote_code}
        try:
            processor = AutoProcessor.from_pretrained(c.model, **common)
        except (ImportError, AttributeError) as exc:
            raise ModelLoadError(
                f"cannot build the processor of {c.model!r} (model_type {self.model_type}): {exc}. In transformers 5 "
                f"processors with a video part (Qwen2-VL, Qwen2.5-VL, SmolVLM) need torchvision: pip install torchvision") from exc
        except Exception as exc:
            raise ModelLoadError(f"cannot load the processor of {c.model!r}: {exc}") from exc
        if not self.classic:
            if c.chat_template:
                processor.chat_template = self._chat_template_text()
            if not getattr(processor, "chat_template", None):
                raise ModelLoadError(f"{c.model!r} has no chat template; pass chat_template=<jinja or file>")
            tokenizer = getattr(processor, "tokenizer", None)
            if tokenizer is not None:
                tokenizer.padding_side = "left"  # decoder-only batches generate after the prompt
        device, dtype = self._resolve_device_dtype()
        major_minor = tuple(int(x) for x in transformers.__version__.split(".")[:2])
        dtype_key = "dtype" if major_minor >= (4, 56) else "torch_dtype"
        kwargs = dict(common, **{dtype_key: dtype})
        if c.attn_implementation:
            kwargs["attn_implementation"] = c.attn_implementation
        model, errors = None, []
        for class_name in ("AutoModelForImageTextToText", "AutoModelForVision2Seq", "AutoModelForCausalLM"):
            auto = getattr(transformers, class_name, None)
            if auto is None:
                continue
            try:
                model = auto.from_pretrained(c.model, **kwargs)
                break
            except ValueError as exc:  # this auto class does not map the config: try the next
                errors.append(f"{class_name}: {exc}")
            except Exception as exc:
                raise ModelLoadError(f"cannot load model {c.model!r}: {exc}") from exc
        if model is None:
            raise ModelLoadError(f"no transformers class captions with {c.model!r} (model_type {self.model_type}): "
                                 + "; ".join(errors)[:500])
        model = model.to(device).eval()
        generation = model.generation_config
        tokenizer = getattr(processor, "tokenizer", None)
        if generation.pad_token_id is None and tokenizer is not None:
            generation.pad_token_id = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
        self._model, self._processor, self._device = model, processor, device
        log.info("loaded %s (%s) on %s as %s", c.model, type(model).__name__, device, dtype)

    # -- captioning -----------------------------------------------------------------------------
    def _generation_kwargs(self) -> dict[str, Any]:
        c = self.config
        kwargs: dict[str, Any] = {"max_new_tokens": c.max_new_tokens, "do_sample": c.do_sample, "num_beams": c.num_beams}
        if c.repetition_penalty != 1.0:
            kwargs["repetition_penalty"] = c.repetition_penalty
        if c.do_sample:
            kwargs.update(temperature=c.temperature, top_p=c.top_p)
            if c.top_k is not None:
                kwargs["top_k"] = c.top_k
        return kwargs

    def _inputs(self, images: list) -> Any:
        processor = self._processor
        if self.classic:
            text = [self.prompt] * len(images) if self.prompt else None
            return processor(images=images, text=text, return_tensors="pt")  # one prefix: equal lengths, no padding
        conversation = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": self.prompt}]}]
        text = processor.apply_chat_template(conversation, add_generation_prompt=True, tokenize=False)
        batch_images = [[im] for im in images] if self.model_type in NESTED_IMAGE_MODEL_TYPES else images
        return processor(text=[text] * len(images), images=batch_images, padding=True, return_tensors="pt")

    def caption_batch(self, jobs: list[CaptionJob]) -> list[CaptionOutcome]:
        import torch

        try:
            self.load()
        except ModelLoadError as exc:  # every batch would fail the same way: stop the run
            raise CaptionAbort(str(exc)) from exc
        outcomes: dict[str, CaptionOutcome] = {}
        images, ready = [], []
        for job in jobs:
            try:
                images.append(downscale(load_image(job.path), self.config.longest_side))
                ready.append(job)
            except ImageLoadError as exc:
                outcomes[job.key] = CaptionOutcome(job.key, error=str(exc))
        if ready:
            inputs = self._inputs(images).to(self._device)
            dtype = next(self._model.parameters()).dtype
            for name, value in inputs.items():
                if torch.is_floating_point(value):
                    inputs[name] = value.to(dtype)
            if self.config.do_sample:
                torch.manual_seed(self.config.seed)
            with torch.inference_mode():
                output = self._model.generate(**inputs, **self._generation_kwargs())
            input_ids = inputs.get("input_ids")
            prompt_lengths = (inputs["attention_mask"].sum(dim=1).tolist() if "attention_mask" in inputs
                              else [0] * len(ready))
            if not self.classic and input_ids is not None:
                output = output[:, input_ids.shape[1]:]
            pad = self._model.generation_config.pad_token_id
            texts = self._processor.batch_decode(output, skip_special_tokens=True)
            for row, (job, text) in enumerate(zip(ready, texts)):
                text = text.strip()
                generated = int((output[row] != pad).sum()) if pad is not None else int(output.shape[1])
                if text:
                    outcomes[job.key] = CaptionOutcome(job.key, text=text, prompt_tokens=int(prompt_lengths[row]),
                                                       completion_tokens=generated)
                else:
                    outcomes[job.key] = CaptionOutcome(job.key, error="empty caption (the model generated no text)")
        return [outcomes[job.key] for job in jobs]

    def close(self) -> None:
        self._model = self._processor = None


@CAPTIONERS.register("transformers", "local VLM via transformers (Qwen2-VL, SmolVLM, LLaVA, BLIP, GIT): transformers:<hub id or folder>",
                     options=TransformersOptions, argument="hub id or local folder", required=True)
def transformers_captioner(model: str, options: TransformersOptions) -> TransformersCaptioner:
    """A local VLM captioner (``TransformersOptions``); the model loads on the first batch."""
    return TransformersCaptioner(options.model_copy(update={"model": model}))
