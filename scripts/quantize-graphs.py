#!/usr/bin/env python3
"""Int8 variants of a wasd model directory's graphs (docs/results/int8.md).

Copies MODEL_DIR to OUT_DIR and writes an int8 variant of each ONNX graph that has one of the
--ops (default MatMul,Gemm) with a constant weight; other graphs (embed_tokens: a single Gather)
are copied unchanged. Nested graphs (a target's drafter/ subdirectory) are included.
  * --mode dynamic (default): onnxruntime.quantization.quantize_dynamic, int8 weights,
    activations quantized per call at run time (MatMulInteger / DynamicQuantizeMatMul).
  * --mode qdq: quantize_static in QDQ format (int8 weights and activations), calibrated MinMax on
    seeded inputs at the contract's shapes and, first, the directory's recorded reference inputs
    where reference.safetensors has them (pixel_values/proprio, the decoder's prefill). Calibration on random inputs is crude; treat QDQ numbers as a lower bound.
Each written graph is checked and reported:
  * contract: input/output names, dtypes and shapes identical to the float graph
    (docs/MODEL_CONTRACT.md); a graph that changes them is an error (exit status 1);
  * node counts (file, and ONNX Runtime's EXTENDED-level graph, which is what a session runs),
    file size, quantized node count;
  * parity vs the float graph: max abs diff of every output on seeded random inputs at the
    prefill, decode, chain and batch-2 shapes (decoder: logits, hidden_states and present rows
    reported separately);
  * decoder only: greedy-token agreement of a prefill + decode steps (each graph with its own KV
    cache, argmax over the manifest's action token range), on the recorded reference prefill when
    present and on --greedy-cases seeded prompts of random token embeddings.
With --max-logit-diff X, exits 1 if a decoder's max |logits diff| exceeds X.

Needs: onnx, onnxruntime (same version as the runtime, 1.32.0), numpy, safetensors.
    .venv-train/bin/python scripts/quantize-graphs.py models/libero_object/ar_target /tmp/ar_int8
Refuses to write into MODEL_DIR, or into an existing non-empty OUT_DIR.
"""
import argparse
import json
import logging
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (CalibrationDataReader, QuantFormat, QuantType,
                                      quantize_dynamic, quantize_static)

sys.path.insert(0, str(Path(__file__).resolve().parent))
_opt = __import__("optimize-graphs")  # signature, random_feeds, ort_extended_nodes, session
PARITY_DIMS = _opt.PARITY_DIMS
QUANT_OPS = {"MatMulInteger", "DynamicQuantizeMatMul", "DynamicQuantizeLinear", "ConvInteger",
             "QuantizeLinear", "DequantizeLinear", "MatMulIntegerToFloat", "QLinearMatMul",
             "QLinearConv"}


def quantizable(model, ops):
    """Nodes of `ops` whose weight (input 1) is an initializer: what quantization can touch."""
    inits = {i.name for i in model.graph.initializer}
    return sum(1 for n in model.graph.node
               if n.op_type in ops and len(n.input) > 1 and n.input[1] in inits)


class Feeds(CalibrationDataReader):
    """Calibration reader over a list of feed dicts."""

    def __init__(self, feeds):
        self.it = iter(feeds)

    def get_next(self):
        return next(self.it, None)


def reference_tensors(model_dir):
    """reference.safetensors of the directory as a dict (empty when there is none)."""
    path = model_dir / "reference.safetensors"
    if not path.is_file():
        return {}
    from safetensors.numpy import load_file
    return load_file(str(path))


def reference(model_dir):
    """The decoder's recorded prefill feeds from reference.safetensors, or None."""
    ref = reference_tensors(model_dir)
    if "prefill.inputs_embeds" not in ref:
        return None
    return {k: ref[f"prefill.{k}"] for k in ("inputs_embeds", "attention_bias", "position_ids")}


def calibration_feeds(model, ref):
    """Seeded random feeds at the parity shapes, and first the recorded reference inputs when
    the directory's reference.safetensors has every input of this graph (`pixel_values`,
    `proprio` for the vision encoder; `prefill.*` for the decoder)."""
    feeds = [_opt.random_feeds(model, d, seed=10 + i) for i, d in enumerate(PARITY_DIMS)]
    names = [i.name for i in model.graph.input]
    for prefix in ("", "prefill."):
        if names and all(prefix + n in ref for n in names):
            feeds.insert(0, {n: ref[prefix + n] for n in names})
    prefill = ("inputs_embeds", "attention_bias", "position_ids")
    if any(n.startswith("past_key_values") for n in names) and \
            all(f"prefill.{k}" in ref and k in names for k in prefill):
        f = _opt.random_feeds(model, PARITY_DIMS[0], seed=20)  # past 0: empty caches
        f.update({k: ref[f"prefill.{k}"] for k in prefill})
        feeds.insert(0, f)
    return feeds


def quantize(src, dst, mode, ops, per_channel, ref):
    model = onnx.load(str(src))
    if mode == "dynamic":
        quantize_dynamic(str(src), str(dst), op_types_to_quantize=ops, per_channel=per_channel,
                         weight_type=QuantType.QInt8)
    else:
        quantize_static(str(src), str(dst), Feeds(calibration_feeds(model, ref)),
                        quant_format=QuantFormat.QDQ, op_types_to_quantize=ops,
                        per_channel=per_channel, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, extra_options={"ActivationSymmetric": False})


def parity(src, dst, model):
    """Max abs diff per output group over the PARITY_DIMS shapes."""
    diffs = {}
    for dims in PARITY_DIMS:
        feeds = _opt.random_feeds(model, dims, seed=1)
        a, b = _opt.run(str(src), feeds), _opt.run(str(dst), feeds)
        for k in a:
            group = "present" if k.startswith("present") else k
            if a[k].size:
                d = float(np.max(np.abs(a[k].astype(np.float64) - b[k])))
                diffs[group] = max(diffs.get(group, 0.0), d)
    return diffs


def greedy(sess, embed, prefill, steps, lo, hi):
    """Greedy tokens of a prefill + `steps` decode steps with the graph's own KV cache."""
    names = [o.name for o in sess.get_outputs()]
    feeds = dict(prefill)
    b = feeds["inputs_embeds"].shape[0]
    kv_in = [i for i in sess.get_inputs() if i.name.startswith("past_key_values")]
    for i in kv_in:
        shape = [b] + [d if isinstance(d, int) else 0 for d in i.shape[1:]]
        shape[2] = 0
        feeds[i.name] = np.zeros(shape, dtype=np.float32)
    tokens = []
    for _ in range(steps + 1):
        out = dict(zip(names, sess.run(names, feeds)))
        tok = int(np.argmax(out["logits"][0, -1, lo:hi + 1])) + lo
        tokens.append(tok)
        total = out["present.0.key"].shape[2]
        feeds = {"inputs_embeds": embed.run(None, {"input_ids": np.array([[tok]])})[0],
                 "attention_bias": np.zeros((1, 1, 1, total + 1), dtype=np.float32),
                 "position_ids": np.array([[total]], dtype=np.int64)}
        for i in kv_in:
            feeds[i.name] = out[i.name.replace("past_key_values", "present")]
    return tokens


def greedy_agreement(model_dir, src, dst, cases):
    """(agreeing tokens, total tokens, per-case [float, int8] token lists)."""
    man = json.loads((model_dir / "manifest.json").read_text())
    embed_file = model_dir / man.get("files", {}).get("embed_tokens", "embed_tokens.onnx")
    if not embed_file.is_file():
        return None
    lo, hi = man.get("action", {}).get("token_range", [0, man["decoder"]["vocab_size"] - 1])
    steps = man.get("action", {}).get("dims", 7) - 1
    embed = _opt.session(str(embed_file))
    vocab = man["decoder"]["vocab_size"]
    prompts = []
    ref = reference(model_dir)
    if ref is not None:
        prompts.append(ref)
    rng = np.random.default_rng(7)
    for _ in range(cases):
        n = 90
        ids = rng.integers(0, vocab, size=(1, n), dtype=np.int64)
        i, j = np.arange(n)[:, None], np.arange(n)[None]
        prompts.append({
            "inputs_embeds": embed.run(None, {"input_ids": ids})[0],
            "attention_bias": np.where(j <= i, 0.0, -3.4028235e38).astype(np.float32)[None, None],
            "position_ids": np.arange(n, dtype=np.int64)[None]})
    sa, sb = _opt.session(str(src)), _opt.session(str(dst))
    runs = [[greedy(s, embed, p, steps, lo, hi) for s in (sa, sb)] for p in prompts]
    same = sum(x == y for a, b in runs for x, y in zip(a, b))
    return same, sum(len(a) for a, _ in runs), runs


def one(model_dir, src, dst, args, ops):
    """Quantizes one graph (or copies it); returns (name, report dict, ok)."""
    model = onnx.load(str(src))
    rel = str(src.relative_to(model_dir))
    n_q = quantizable(model, ops)
    if n_q == 0:
        shutil.copyfile(src, dst)
        return rel, {"quantized": False, "reason": f"no {'/'.join(ops)} with constant weight"}, True
    is_decoder = any(i.name.startswith("past_key_values") for i in model.graph.input) and \
        any(o.name == "logits" for o in model.graph.output) and src.parent == model_dir
    quantize(src, dst, args.mode, ops, args.per_channel, reference_tensors(model_dir))
    new = onnx.load(str(dst))
    ok = _opt.signature(model) == _opt.signature(new)
    e0, _ = _opt.ort_extended_nodes(str(src))
    e1, hist = _opt.ort_extended_nodes(str(dst))
    rep = {"quantized": True, "contract_kept": ok, "weights_quantizable": n_q,
           "file_nodes": [len(model.graph.node), len(new.graph.node)], "ort_nodes": [e0, e1],
           "int8_ort_nodes": {k: v for k, v in sorted(hist.items()) if k in QUANT_OPS},
           "bytes": [src.stat().st_size, dst.stat().st_size]}
    if ok:
        rep["max_abs_diff"] = parity(src, dst, model)
        if is_decoder:
            g = greedy_agreement(model_dir, src, dst, args.greedy_cases)
            if g is not None:
                rep["greedy_agree"] = [g[0], g[1]]
                rep["greedy_tokens"] = g[2]
            lg = rep["max_abs_diff"].get("logits", 0.0)
            if args.max_logit_diff is not None and not lg <= args.max_logit_diff:
                rep["error"] = f"max|logits diff| {lg:.3g} > {args.max_logit_diff:g}"
                ok = False
    else:
        rep["error"] = "input/output names, dtypes or shapes changed"
    return rel, rep, ok


def describe(rel, r):
    if not r["quantized"]:
        return f"{rel}: copied unchanged ({r['reason']})"
    s = (f"{rel}: nodes {r['file_nodes'][0]} -> {r['file_nodes'][1]} (file), "
         f"{r['ort_nodes'][0]} -> {r['ort_nodes'][1]} (ORT extended; int8 ops {r['int8_ort_nodes']}); "
         f"size {r['bytes'][0] / 1e6:.2f} -> {r['bytes'][1] / 1e6:.2f} MB; contract "
         f"{'kept' if r['contract_kept'] else 'CHANGED'}")
    if "max_abs_diff" in r:
        s += "; max|diff| " + ", ".join(f"{k} {v:.3g}" for k, v in r["max_abs_diff"].items())
    if "greedy_agree" in r:
        a, n = r["greedy_agree"]
        s += f"; greedy tokens agree {a}/{n}"
    if "error" in r:
        s += f"; ERROR: {r['error']}"
    return s


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--mode", choices=["dynamic", "qdq"], default="dynamic")
    ap.add_argument("--ops", default="MatMul,Gemm",
                    help="comma-separated op types to quantize (e.g. MatMul,Gemm,Conv)")
    ap.add_argument("--per-channel", action="store_true", help="per-channel weight scales")
    ap.add_argument("--greedy-cases", type=int, default=4,
                    help="seeded random prompts for the decoder's greedy agreement")
    ap.add_argument("--max-logit-diff", type=float, default=None,
                    help="fail (exit 1) if a decoder's max |logits diff| exceeds this")
    ap.add_argument("--json", type=Path, default=None, help="write the per-graph report here")
    args = ap.parse_args()
    logging.getLogger().setLevel(logging.ERROR)  # quantize_*'s "consider pre-processing" notes
    src, out = args.model_dir.resolve(), args.out_dir.resolve()
    ops = [o for o in args.ops.split(",") if o]
    _opt.copy_model_dir(src, out)
    report, all_ok = {}, True
    for f in sorted(src.rglob("*.onnx")):  # nested ones too (fixtures/tiny/drafter/)
        rel, rep, ok = one(src, f, out / f.relative_to(src), args, ops)
        report[rel] = rep
        all_ok &= ok
        print(describe(rel, rep), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"mode": args.mode, "ops": ops,
                                         "per_channel": args.per_channel, "graphs": report},
                                        indent=1))
    sys.exit(0 if all_ok else 1)


if __name__ == "__main__":
    main()
