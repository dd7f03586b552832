"""int8 for the lite image tower (issue 21, item 3): static quantisation recipes of the ONNX graph, each
measured by its worst cosine to fp32 over the UCM val images and UCM val strict text-to-image R@1/5/10
(stage 1 alone: the int8 image tower against the fp32 text tower), and a rough speed.

The bar for a ``precision`` option: worst cosine >= 0.995 and each strict R@K within 0.3 points of fp32.
``--diagnose RECIPE`` prints the per-tensor SQNR (dB) of that recipe's activations against fp32 (ORT's
``qdq_loss_debug``): where the error enters.

    .venv/bin/python bench/int8_lite.py                          # every recipe, writes bench/results/int8-lite.json
    .venv/bin/python bench/int8_lite.py --recipes minmax-all --val 32 --calib 16   # a smoke test
    .venv/bin/python bench/int8_lite.py --diagnose minmax-all --val 8
    .venv/bin/python bench/int8_lite.py --recipes minmax-keep-first-reduce-range --nncf   # needs openvino, nncf
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from onnxruntime.quantization import CalibrationDataReader

from cgrs import onnx_cache
from cgrs.data import read_captions_jsonl
from cgrs.data.loader import load_images
from cgrs.encoders.lite import LiteEncoder

UCM = Path(__file__).resolve().parents[2] / "shared" / "data" / "ucm_captions"
RESULTS = Path(__file__).resolve().parent / "results"
HEAD_OPS = ("ReduceMean", "ReduceMax", "MatMul", "Gemm", "Sub", "Div", "Erf", "Mul", "Concat", "Reshape", "Transpose")


def fp32_graph(encoder: LiteEncoder) -> Path:
    session = encoder.image_session
    return next(path for path, s in onnx_cache._SESSIONS.items() if s is session)


def backbone_nodes(model_path: Path) -> tuple[list[str], list[str]]:
    """(names of the nodes from the pooling on: the head and the reductions, names of every Conv)."""
    import onnx

    graph = onnx.load(str(model_path)).graph
    first_pool = next(i for i, n in enumerate(graph.node) if n.op_type in ("ReduceMean", "ReduceMax"))
    head = [n.name for n in graph.node[first_pool:] if n.op_type not in ("Conv", "Clip", "Add", "Pad")]
    convs = [n.name for n in graph.node if n.op_type == "Conv"]
    return head, convs


RECIPES = {
    # the obvious recipe (issue 21): everything quantised, MinMax, per-channel weights
    "minmax-all": dict(calibrate="MinMax", exclude="none"),
    "percentile-all": dict(calibrate="Percentile", exclude="none"),
    # the pooled features and the head in fp32 (their standardisation divides by small stds)
    "minmax-backbone": dict(calibrate="MinMax", exclude="head"),
    "percentile-backbone": dict(calibrate="Percentile", exclude="head"),
    "entropy-backbone": dict(calibrate="Entropy", exclude="head"),
    # and the first / last convolutions in fp32 too
    "minmax-backbone-ends": dict(calibrate="MinMax", exclude="head+ends"),
    "percentile-backbone-s8s8": dict(calibrate="Percentile", exclude="head", activation="QInt8"),
    # u8 x s8 products saturate their int16 pair sums on AVX2 without VNNI: 7-bit weights, or u8 weights
    "minmax-backbone-reduce-range": dict(calibrate="MinMax", exclude="head", reduce_range=True),
    "minmax-backbone-u8u8": dict(calibrate="MinMax", exclude="head", weight="QUInt8"),
    "minmax-all-reduce-range": dict(calibrate="MinMax", exclude="none", reduce_range=True),
    "percentile-backbone-reduce-range": dict(calibrate="Percentile", exclude="head", reduce_range=True),
    "minmax-backbone-r6-reduce-range": dict(calibrate="MinMax", exclude="head+r6", reduce_range=True),
    # the linear projections (the largest step losses) or the first blocks in fp32
    "minmax-keep-project-reduce-range": dict(calibrate="MinMax", exclude="head+project", reduce_range=True),
    "minmax-keep-first-reduce-range": dict(calibrate="MinMax", exclude="head+first3", reduce_range=True),
    "minmax-keep-first5-reduce-range": dict(calibrate="MinMax", exclude="head+first5", reduce_range=True),
    "minmax-keep-first8-reduce-range": dict(calibrate="MinMax", exclude="head+first8", reduce_range=True),
    "minmax-keep-first5-r6-reduce-range": dict(calibrate="MinMax", exclude="head+first5+r6", reduce_range=True),
}


class Reader(CalibrationDataReader):
    """Calibration batches for ORT (one image, all its views inside the graph, per call)."""

    def __init__(self, pixels: np.ndarray) -> None:
        super().__init__()
        self.batches = iter([{"pixels": pixels[i:i + 1]} for i in range(len(pixels))])

    def get_next(self):
        return next(self.batches, None)


def quantize(src: Path, out: Path, calib: np.ndarray, calibrate: str, exclude: str, activation: str = "QUInt8",
             weight: str = "QInt8", reduce_range: bool = False) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    pre = out.with_suffix(".pre.onnx")
    quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
    head, convs = backbone_nodes(pre)
    project = [c for c in convs if "_project_conv" in c]
    def first(n: int) -> list[str]:   # the stem and blocks 0 .. n-1
        return [c for c in convs if c.startswith(("/_conv_stem", *(f"/_blocks.{i}/" for i in range(n))))]

    nodes = {"none": [], "head": head, "head+ends": head + convs[:2] + convs[-1:], "head+r6": head + convs[-1:],
             "head+project": head + project, "head+first3": head + first(3), "head+first5": head + first(5),
             "head+first8": head + first(8), "head+first5+r6": head + first(5) + convs[-1:]}[exclude]
    quantize_static(str(pre), str(out), Reader(calib), quant_format=QuantFormat.QDQ, per_channel=True,
                    activation_type=getattr(QuantType, activation), weight_type=getattr(QuantType, weight), reduce_range=reduce_range,
                    calibrate_method=getattr(CalibrationMethod, calibrate), nodes_to_exclude=nodes,
                    extra_options={"CalibMovingAverage": False, "CalibPercentile": 99.99})


def nncf_accuracy_control(src: Path, calib: np.ndarray, check: np.ndarray, max_drop: float) -> tuple[object, dict]:
    """OpenVINO NNCF (``pip install openvino nncf``): int8 with accuracy control, the metric being the worst
    cosine to fp32 over ``check`` images (fp32: 1.0): layers go back to fp32 until it drops by <= ``max_drop``.
    Returns (the compiled OpenVINO model, what NNCF kept in fp32)."""
    import nncf
    import openvino as ov

    core = ov.Core()
    model = ov.convert_model(str(src))
    fp32 = core.compile_model(model, "CPU")
    ref = np.concatenate([fp32(check[i:i + 1])[0] for i in range(len(check))])
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)

    def worst_cosine(compiled, items) -> float:
        got = np.concatenate([compiled(x)[0] for x in items])
        got /= np.linalg.norm(got, axis=1, keepdims=True)
        return float((got * ref).sum(1).min())

    calibration = nncf.Dataset([calib[i:i + 1] for i in range(len(calib))])
    validation = nncf.Dataset([check[i:i + 1] for i in range(len(check))])
    quantized = nncf.quantize_with_accuracy_control(
        model, calibration, validation, validation_fn=worst_cosine, max_drop=max_drop, drop_type=nncf.DropType.ABSOLUTE,
        subset_size=len(calib), ignored_scope=nncf.IgnoredScope(types=["MatMul"]),   # the head stays fp32
        advanced_accuracy_restorer_parameters=nncf.AdvancedAccuracyRestorerParameters(max_num_iterations=60))
    kept = [op.get_friendly_name() for op in quantized.get_ops() if op.get_type_name() == "Convolution"
            and not any(i.get_node().get_type_name() == "FakeQuantize" for i in op.input_values())]
    return core.compile_model(quantized, "CPU"), {"convolutions_in_fp32": len(kept), "names": kept}


def embed(path, pixels: np.ndarray, batch: int = 4) -> tuple[np.ndarray, float]:
    """(normalised embeddings, images/s) of an ONNX file (ONNX Runtime) or a compiled OpenVINO model."""
    if isinstance(path, Path):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        run = lambda x: session.run(None, {"pixels": x})[0]  # noqa: E731
    else:
        run = lambda x: path(x)[0]  # noqa: E731
    run(pixels[:batch])
    start = time.perf_counter()
    out = np.concatenate([run(pixels[i:i + batch]) for i in range(0, len(pixels), batch)])
    rate = len(pixels) / (time.perf_counter() - start)
    return out / np.linalg.norm(out, axis=1, keepdims=True), rate


def strict_t2i(image_emb: np.ndarray, text_emb: np.ndarray, dataset) -> dict:
    from cgrs.metrics import recall_from_scores

    return recall_from_scores(text_emb @ image_emb.T, dataset.relevant_indices("strict"), (1, 5, 10)).as_dict()


def diagnose(fp32: Path, int8: Path, pixels: np.ndarray) -> list[tuple[str, float, float]]:
    """Per activation, in graph order: (name, SQNR (dB) of the int8 model's value against fp32's, SQNR of that
    tensor's own quantisation step)."""
    import onnx
    from onnxruntime.quantization.qdq_loss_debug import (
        collect_activations,
        compute_activation_error,
        create_activation_matching,
        modify_model_output_intermediate_tensors,
    )

    with tempfile.TemporaryDirectory() as tmp:
        a, b = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        modify_model_output_intermediate_tensors(str(fp32), str(a))
        modify_model_output_intermediate_tensors(str(int8), str(b))
        fp = collect_activations(str(a), Reader(pixels))
        q = collect_activations(str(b), Reader(pixels))
    errors = compute_activation_error(create_activation_matching(q, fp))
    nodes = onnx.load(str(fp32)).graph.node
    order = [out for node in nodes for out in node.output]
    rows = [(name, float(errors[name].get("xmodel_err", np.nan)), float(errors[name].get("qdq_err", np.nan)))
            for name in order if name in errors]
    for node in nodes:   # the pooled parts (fp32 reductions of int8 maps): not matched by ORT's helper
        if node.op_type in ("ReduceMean", "ReduceMax") and node.output[0] in q:
            ref, got = np.concatenate(fp[node.output[0]]), np.concatenate(q[node.output[0]])
            rows.append((node.output[0], float(10 * np.log10((ref ** 2).sum() / ((ref - got) ** 2).sum())), np.nan))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--recipes", default=",".join(RECIPES))
    parser.add_argument("--calib", type=int, default=64, help="UCM train images for calibration")
    parser.add_argument("--val", type=int, default=210, help="UCM val images measured (210: all)")
    parser.add_argument("--diagnose", default=None, help="print the per-tensor SQNR of one recipe")
    parser.add_argument("--nncf", action="store_true", help="also OpenVINO NNCF with accuracy control (worst cosine)")
    parser.add_argument("--check", type=int, default=64, help="UCM train images NNCF's accuracy control measures")
    parser.add_argument("--out", type=Path, default=RESULTS / "int8-lite.json")
    args = parser.parse_args()

    encoder = LiteEncoder(device="cpu", precision="fp32")
    src = fp32_graph(encoder)
    train = read_captions_jsonl(UCM, split="train")
    val = read_captions_jsonl(UCM, split="val")
    rng = np.random.default_rng(0)
    calib_images = [train.images[i] for i in rng.choice(len(train.images), args.calib, replace=False)]
    calib = encoder.prepare_images(load_images(calib_images))
    pixels = encoder.prepare_images(load_images(val.images[:args.val]))
    text_emb = encoder.encode_texts([q.text for q in val.queries])
    with tempfile.TemporaryDirectory(prefix="cgrs-int8-") as tmp:
        if args.diagnose:
            out = Path(tmp) / "int8.onnx"
            quantize(src, out, calib, **RECIPES[args.diagnose])
            errors = diagnose(src, out, pixels[:args.val])
            for name, cross, step in errors:
                print(f"{cross:8.2f} dB  {step:8.2f} dB  {name}")
            return
        ref, fp32_rate = embed(src, pixels)
        results = {"fp32": {"images_s": round(fp32_rate, 2), **({"recall": strict_t2i(ref, text_emb, val)} if args.val == len(val.images) else {})}}
        print("fp32", results["fp32"])
        for name in [r for r in args.recipes.split(",") if r]:
            out = Path(tmp) / f"{name}.onnx"
            started = time.perf_counter()
            quantize(src, out, calib, **RECIPES[name])
            emb, rate = embed(out, pixels)
            cos = (emb * ref).sum(1)
            row = {**RECIPES[name], "quantise_s": round(time.perf_counter() - started, 1), "images_s": round(rate, 2),
                   "x_fp32": round(rate / fp32_rate, 2), "cos_min": round(float(cos.min()), 5), "cos_mean": round(float(cos.mean()), 5)}
            if args.val == len(val.images):
                row["recall"] = strict_t2i(emb, text_emb, val)
            results[name] = row
            print(name, row, flush=True)
        if args.nncf:   # accuracy control on 64 train images not used for calibration, then measured on val
            check = encoder.prepare_images(load_images([train.images[i] for i in rng.choice(len(train.images), args.check, replace=False)]))
            started = time.perf_counter()
            compiled, kept = nncf_accuracy_control(src, calib, check, max_drop=0.005)
            emb, rate = embed(compiled, pixels)
            cos = (emb * ref).sum(1)
            row = {"quantise_s": round(time.perf_counter() - started, 1), "images_s": round(rate, 2),
                   "x_fp32": round(rate / fp32_rate, 2), "cos_min": round(float(cos.min()), 5),
                   "cos_mean": round(float(cos.mean()), 5), **kept}
            if args.val == len(val.images):
                row["recall"] = strict_t2i(emb, text_emb, val)
            results["nncf-accuracy-control"] = row
            print("nncf-accuracy-control", {k: v for k, v in row.items() if k != "names"}, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"calib_images": args.calib, "val_images": args.val, "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
