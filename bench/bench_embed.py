"""Embedding speed of the ``lite`` encoder by precision (issue 12, item 2), with agreement to fp32.

Image tower: images/s (all the model's dihedral views) of

- ``before``: the packaged EfficientNet module run eagerly in fp32, NCHW, 16 images a batch (the code
  before this change: batch norms and ReLU6 as separate passes, "same" padding copied for every conv);
- ``fp32``: the folded, fused network (``FusedLite0``) in fp32, channels-last;
- ``fp16`` / ``bf16``: the same in fp16 / the module under bf16 autocast, channels-last (where native);
- ``auto``: what ``precision="auto"`` picks here;

and, end to end from JPEG files, decoding in line with the forward passes (as before) against the
prefetching loader (``cgrs.data.loader.prefetch``: batch i+1 decoded in threads while batch i runs).
Text tower: texts/s (MiniLM + head) by precision. All methods are interleaved over rounds
(``bench/harness.py``); the ratios are medians of per-round ratios. Agreement: cosine of every image and
text embedding with fp32's (the bar is 0.999 each).

    .venv/bin/python bench/bench_embed.py                       # writes bench/results/embed.md and .json
    .venv/bin/python bench/bench_embed.py --images 16 --rounds 1 --out /tmp/embed   # a smoke test
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cgrs.assets import DEMO_GALLERY  # noqa: E402
from cgrs.data import GalleryImage, read_captions_jsonl  # noqa: E402
from cgrs.data.loader import load_images, prefetch  # noqa: E402
from cgrs.encoders.lite import _STAGE_ENDS, LiteEncoder, dihedral, native_reduced_precisions, prepare_image  # noqa: E402
from harness import header_markdown, idle_verdict, interleaved, load_average, machine_info  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def before_features(encoder: LiteEncoder, images, batch_size: int = 16) -> np.ndarray:
    """The pre-change image path: the eager fp32 module, NCHW, one forward per view of 16 images."""
    import torch

    backbone = encoder.image_backbone
    model, views = backbone.model, encoder.config.views
    out = np.zeros((len(images), len(views), backbone.dim), dtype=np.float32)
    with torch.inference_mode():
        for start in range(0, len(images), batch_size):
            batch = torch.from_numpy(np.stack([prepare_image(im, backbone.image_size)
                                               for im in images[start:start + batch_size]]))
            for j, view in enumerate(views):
                x = dihedral(batch, view)
                x = model._swish(model._bn0(model._conv_stem(x)))
                maps = {}
                for idx, block in enumerate(model._blocks):
                    x = block(x)
                    if idx in _STAGE_ENDS:
                        maps[_STAGE_ENDS[idx]] = x
                maps["r6"] = model._swish(model._bn1(model._conv_head(x)))
                pooled = [maps[p.partition("_")[0]].mean(dim=(2, 3)) if p.endswith("_mean")
                          else maps[p.partition("_")[0]].amax(dim=(2, 3)) for p in backbone.parts]
                out[start:start + len(batch), j] = torch.cat(pooled, 1).numpy()
    return encoder.embed_image_features(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--images", type=int, default=64, help="demo images embedded per round")
    parser.add_argument("--texts", type=int, default=1024, help="demo captions embedded per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch-sizes", default="4,8,16,32", help="images per forward tried for the auto precision")
    parser.add_argument("--out", type=Path, default=RESULTS / "embed", help="writes OUT.md and OUT.json")
    args = parser.parse_args()

    info, before = machine_info(), load_average()
    records = read_captions_jsonl(DEMO_GALLERY)
    gallery = [GalleryImage(image.image_id, image.path) for image in records.images][: args.images]
    texts = [q.text for q in records.queries][: args.texts]
    pil = load_images(gallery)
    native = native_reduced_precisions("cpu")
    precisions = ["fp32"] + [p for p in ("fp16", "bf16") if p in native] + ["auto"]
    encoders = {p: LiteEncoder(device="cpu", precision=p) for p in precisions}
    resolved = encoders["auto"].precision
    ref_img, ref_txt = encoders["fp32"].encode_images(pil), encoders["fp32"].encode_texts(texts)

    agreement = {}
    for p, enc in encoders.items():
        img, txt = (enc.encode_images(pil), enc.encode_texts(texts)) if p != "fp32" else (ref_img, ref_txt)
        ci, ct = (ref_img * img).sum(1), (ref_txt * txt).sum(1)
        agreement[p] = {"image_cos_min": float(ci.min()), "image_cos_mean": float(ci.mean()),
                        "text_cos_min": float(ct.min()), "text_cos_mean": float(ct.mean()), "id": enc.id}
    old = before_features(encoders["fp32"], pil)
    ci = (ref_img * old).sum(1)
    agreement["before"] = {"image_cos_min": float(ci.min()), "image_cos_mean": float(ci.mean()),
                           "text_cos_min": 1.0, "text_cos_mean": 1.0, "id": encoders["fp32"].id}

    image_methods = {"before": lambda: before_features(encoders["fp32"], pil)}
    image_methods.update({p: (lambda e=e: e.encode_images(pil)) for p, e in encoders.items()})
    auto_backbone = encoders["auto"].image_backbone
    sizes = [int(b) for b in args.batch_sizes.split(",") if b]
    for b in sizes:
        image_methods[f"auto b{b}"] = (lambda b=b: encoders["auto"].embed_image_features(
            auto_backbone.features(pil, encoders["auto"].config.views, batch_size=b)))
    chunks = [gallery[s:s + 32] for s in range(0, len(gallery), 32)]
    auto = encoders["auto"]
    image_methods["auto files, decode in line"] = lambda: [auto.encode_images(load_images(c)) for c in chunks]
    image_methods["auto files, prefetched"] = lambda: [auto.encode_images(x) for x in prefetch(chunks, auto.prepare_images)]
    image_timing = interleaved(image_methods, rounds=args.rounds, warmup=1)
    text_methods = {p: (lambda e=e: e.encode_texts(texts)) for p, e in encoders.items()}
    text_timing = interleaved(text_methods, rounds=args.rounds, warmup=1)
    after = load_average()

    def rate(timing, name, n):
        return n / timing["medians"][name]

    def vs(timing, name, base):
        return statistics.median(tb / ta for ta, tb in zip(timing["times"][name], timing["times"][base]))

    views = len(encoders["fp32"].config.views)
    lines = [f"## Embedding speed of the lite encoder by precision (bench/bench_embed.py), {info['cpu']}", "",
             *header_markdown(info, before, after), "",
             f"{len(pil)} demo images ({views} dihedral views each), {len(texts)} demo captions; {args.rounds} "
             f"interleaved rounds after a warm-up; `auto` here = image {resolved.image}, text {resolved.text} "
             f"(native reduced precisions: {', '.join(sorted(native)) or 'none'}). Speed-ups are medians of per-round "
             "ratios against `before` (images) or `fp32` (texts).", "",
             "| image tower | images/s | x before | cosine to fp32, min / mean | id |", "|---|---|---|---|---|"]
    for name in image_methods:
        prec = name.split(" ")[0]
        agree = agreement.get(prec, agreement["auto"])
        lines.append(f"| {name} | {rate(image_timing, name, len(pil)):.1f} | {vs(image_timing, name, 'before'):.2f} | "
                     f"{agree['image_cos_min']:.5f} / {agree['image_cos_mean']:.6f} | `{agree['id']}` |")
    lines += ["", "| text tower | texts/s | x fp32 | cosine to fp32, min / mean |", "|---|---|---|---|"]
    for name in text_methods:
        agree = agreement[name]
        lines.append(f"| {name} | {rate(text_timing, name, len(texts)):.0f} | {vs(text_timing, name, 'fp32'):.2f} | "
                     f"{agree['text_cos_min']:.6f} / {agree['text_cos_mean']:.6f} |")
    verdict = idle_verdict(before, after, info["cores"])
    lines += ["", f"Run verdict: **{verdict}**. The bar: every embedding within cosine 0.999 of fp32; the image "
              "target: `auto` >= 4x `before`."]
    text = "\n".join(lines) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".md").write_text(text)
    payload = {"machine": info, "load_before": before, "load_after": after, "verdict": verdict,
               "images": len(pil), "views": views, "texts": len(texts), "rounds": args.rounds,
               "auto": {"image": resolved.image, "text": resolved.text}, "agreement": agreement,
               "image_s": image_timing["times"], "text_s": text_timing["times"]}
    args.out.with_suffix(".json").write_text(json.dumps(payload, indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
