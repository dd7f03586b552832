"""Embedding speed of the ``lite`` encoder: torch against ONNX Runtime, by precision (issues 12 and 21), with
agreement to torch fp32.

Image tower, images/s (all the model's dihedral views) on prepared pixels:

- ``torch fp32``: the folded, fused network (``FusedLite0``), one forward per view of 4 images (the CPU path
  before ONNX Runtime);
- ``onnx bN``: the ONNX graph (views and head inside), N images (times the views) per forward, one forward
  per core at a time, each on one thread (the default); ``one run, N threads``: one forward at a time on
  every core (ORT's intra-op threads), spinning or not;
- ``torch fp16`` / ``torch bf16``: the torch reduced precisions, where native; ``auto``: what
  ``precision="auto"`` picks here.

End to end (``cgrs index``: decode JPEGs in the prefetching loader, every view, write the embedding store),
images/s of ``Pipeline.embed_gallery`` into a fresh store per round, the torch and ONNX encoders. Text
tower, texts/s (MiniLM + head), and the ``minilm`` sentence encoder (ONNX against sentence-transformers).
All methods interleaved over rounds (``bench/harness.py``); ratios are medians of per-round ratios.
Agreement: the worst and mean cosine of every embedding with torch fp32 (the bar: 0.9999 for ONNX fp32,
0.999 for the reduced precisions).

    .venv/bin/python bench/bench_embed.py                       # writes bench/results/embed.md and .json
    .venv/bin/python bench/bench_embed.py --images 16 --texts 64 --rounds 1 --out /tmp/embed   # a smoke test
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cgrs import onnx_cache  # noqa: E402
from cgrs.assets import DEMO_GALLERY  # noqa: E402
from cgrs.cpu import native_reduced_precisions  # noqa: E402
from cgrs.data import read_captions_jsonl  # noqa: E402
from cgrs.data.loader import load_images  # noqa: E402
from cgrs.encoders.lite import LiteEncoder  # noqa: E402
from cgrs.pipeline import Pipeline, PipelineConfig  # noqa: E402
from cgrs.text import TEXT_ENCODERS  # noqa: E402
from cgrs.text.minilm import packaged_minilm_path  # noqa: E402
from harness import header_markdown, idle_verdict, interleaved, load_average, machine_info  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


class TorchLite(LiteEncoder):
    """The lite encoder with every tower on torch, whatever the device and precision (the reference)."""

    def _onnx(self, precision: str) -> bool:
        return False


def one_run_at_a_time(encoder: LiteEncoder, spinning: bool = True):
    """``encode_images`` of prepared pixels, one forward at a time on a session with every core as intra-op threads."""
    import onnxruntime as ort

    from cgrs import onnx_cache
    from cgrs.encoders.base import l2_normalize

    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.intra_op_num_threads = onnx_cache.cores()
    if not spinning:
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    image_session = encoder.image_session
    graph = next(path for path, s in onnx_cache._SESSIONS.items() if s is image_session)   # the cached file
    session = ort.InferenceSession(str(graph), opts, providers=["CPUExecutionProvider"])
    step = encoder.onnx_image_batch
    return lambda pixels: l2_normalize(np.concatenate([session.run(None, {"pixels": pixels[i:i + step]})[0]
                                                       for i in range(0, len(pixels), step)]))


def batched(encoder: LiteEncoder, batch: int) -> LiteEncoder:
    import copy

    variant = copy.copy(encoder)
    variant.onnx_image_batch = batch
    return variant


def index_rate(encoder: LiteEncoder, gallery) -> None:
    """One ``cgrs index`` of ``gallery`` into a fresh store: the prefetching loader, the encoder, the store."""
    with tempfile.TemporaryDirectory(prefix="cgrs-bench-embed-") as tmp:
        pipeline = Pipeline(PipelineConfig(cache_dir=tmp, device="cpu"))
        pipeline.__dict__["encoder"] = encoder
        pipeline.embed_gallery(gallery)


def agreement(ref: np.ndarray, got: np.ndarray) -> dict:
    cos = (ref * got).sum(1) / np.linalg.norm(ref, axis=1) / np.linalg.norm(got, axis=1)
    return {"cos_min": float(cos.min()), "cos_mean": float(cos.mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=64, help="demo images embedded per round")
    parser.add_argument("--texts", type=int, default=1024, help="demo captions embedded per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch-sizes", default="1,2,4,8", help="images per ONNX forward tried")
    parser.add_argument("--out", type=Path, default=RESULTS / "embed", help="writes OUT.md and OUT.json")
    args = parser.parse_args()

    import onnxruntime

    info, before = machine_info(), load_average()
    records = read_captions_jsonl(DEMO_GALLERY)
    gallery = list(records.images)[: args.images]
    texts = [q.text for q in records.queries][: args.texts]
    pil = load_images(gallery)
    native = sorted(native_reduced_precisions("cpu"))
    onnx, torch_fp32 = LiteEncoder(device="cpu", precision="fp32"), TorchLite(device="cpu", precision="fp32")
    encoders = {"torch fp32": torch_fp32, **{f"torch {p}": LiteEncoder(device="cpu", precision=p) for p in native},
                "auto": LiteEncoder(device="cpu", precision="auto")}
    pixels = onnx.prepare_images(pil)
    ref_img, ref_txt = torch_fp32.encode_images(pixels), torch_fp32.encode_texts(texts)

    image_methods = {"torch fp32": lambda: torch_fp32.encode_images(pixels)}
    variants = {f"onnx b{b}": batched(onnx, int(b)).encode_images for b in args.batch_sizes.split(",") if b}
    cores, b = onnx_cache.cores(), onnx.onnx_image_batch
    variants[f"onnx b{b}, one run, {cores} threads"] = one_run_at_a_time(onnx)
    variants[f"onnx b{b}, one run, {cores} threads, no spin"] = one_run_at_a_time(onnx, spinning=False)
    variants.update({n: e.encode_images for n, e in encoders.items() if n != "torch fp32"})
    image_methods.update({n: (lambda f=f: f(pixels)) for n, f in variants.items()})
    agree = {n: agreement(ref_img, f(pixels)) for n, f in variants.items()}
    image_timing = interleaved(image_methods, rounds=args.rounds, warmup=1)

    index_methods = {"index torch fp32": lambda: index_rate(torch_fp32, gallery), "index onnx": lambda: index_rate(onnx, gallery)}
    index_timing = interleaved(index_methods, rounds=args.rounds, warmup=1)

    st = TEXT_ENCODERS.create(f"st:{packaged_minilm_path()}", device="cpu")
    minilm = TEXT_ENCODERS.create("minilm", device="cpu")
    text_methods = {"torch fp32": lambda: torch_fp32.encode_texts(texts), "onnx fp32": lambda: onnx.encode_texts(texts),
                    **{n: (lambda e=e: e.encode_texts(texts)) for n, e in encoders.items() if n != "torch fp32"},
                    "minilm sentence-transformers": lambda: st.encode(texts), "minilm onnx": lambda: minilm.encode(texts)}
    text_agree = {"onnx fp32": agreement(ref_txt, onnx.encode_texts(texts)),
                  **{n: agreement(ref_txt, e.encode_texts(texts)) for n, e in encoders.items()},
                  "minilm onnx": agreement(st.encode(texts), minilm.encode(texts))}
    text_timing = interleaved(text_methods, rounds=args.rounds, warmup=1)
    after = load_average()

    resolved = encoders["auto"].precision
    lines = [f"## Embedding speed of the lite encoder, torch and ONNX Runtime (bench/bench_embed.py), {info['cpu']}", "",
             *header_markdown(info, before, after), f"ONNX Runtime {onnxruntime.__version__}.", "",
             f"{len(pil)} demo images ({len(onnx.config.views)} dihedral views each), {len(texts)} demo captions; "
             f"{args.rounds} interleaved rounds after a warm-up; `auto` here = image {resolved.image}, text {resolved.text} "
             f"(native reduced precisions: {', '.join(native) or 'none'}). Ratios: medians of per-round ratios against "
             "`torch fp32`.", "",
             "| image tower (prepared pixels) | images/s | x torch fp32 | cosine to torch fp32, min / mean |", "|---|---|---|---|"]
    for name in image_methods:
        a = agree.get(name, {"cos_min": 1.0, "cos_mean": 1.0})
        lines.append(f"| {name} | {len(pil) / image_timing['medians'][name]:.1f} | "
                     f"{image_timing['ratio'](name, 'torch fp32'):.2f} | {a['cos_min']:.6f} / {a['cos_mean']:.7f} |")
    lines += ["", "| `cgrs index` end to end (decode, views, store) | images/s | x torch fp32 |", "|---|---|---|"]
    for name in index_methods:
        lines.append(f"| {name} | {len(gallery) / index_timing['medians'][name]:.1f} | "
                     f"{index_timing['ratio'](name, 'index torch fp32'):.2f} |")
    lines += ["", "| text | texts/s | x torch fp32 | cosine to the reference, min / mean |", "|---|---|---|---|"]
    for name in text_methods:
        a = text_agree.get(name, {"cos_min": 1.0, "cos_mean": 1.0})
        base = "minilm sentence-transformers" if name.startswith("minilm") else "torch fp32"
        lines.append(f"| {name} | {len(texts) / text_timing['medians'][name]:.0f} | {text_timing['ratio'](name, base):.2f}"
                     f"{' (x sentence-transformers)' if base != 'torch fp32' else ''} | {a['cos_min']:.6f} / {a['cos_mean']:.7f} |")
    verdict = idle_verdict(before, after, info["cores"])
    lines += ["", f"Run verdict: **{verdict}**. Targets: `index onnx` >= 1.5x `index torch fp32`; ONNX fp32 within "
              f"cosine 0.9999 of torch fp32 (encoder id `{onnx.id}` unchanged)."]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text)
    payload = {"machine": info, "onnxruntime": onnxruntime.__version__, "load_before": before, "load_after": after,
               "verdict": verdict, "images": len(pil), "texts": len(texts), "rounds": args.rounds,
               "auto": {"image": resolved.image, "text": resolved.text}, "image_agreement": agree, "text_agreement": text_agree,
               "image_s": image_timing["times"], "index_s": index_timing["times"], "text_s": text_timing["times"]}
    args.out.with_suffix(".json").write_text(json.dumps(payload, indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
