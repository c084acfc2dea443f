#!/usr/bin/env python3
"""Offline graph fusion for a wasd model directory (docs/results/graph-fusion.md).

Copies MODEL_DIR to OUT_DIR and rewrites each of its ONNX graphs in two steps (the runtime still
applies ONNX Runtime's own `all` level when it loads the result):
  1. shape specialization (bit-exact): a Reshape/Expand/Slice shape operand that the exporter
     computes at run time from Shape/Gather/Concat chains is replaced by a constant when running
     the graph under two different assignments of the symbolic dims (batch/seq/past/total) shows
     each entry is either a constant or a copy of the input's own dim (Reshape 0 / -1, Expand 1);
     the then-dead shape subgraphs are pruned;
  2. with --fuse MODEL_TYPE, the `onnxruntime.transformers` optimizer (Python-side fusions only,
     opt_level 0): RMSNorm/LayerNorm + residual, GELU. Not bit-exact (~1e-4 on prefill logits).
A rewritten graph is kept only if
  * its inputs and outputs have the same names, dtypes and shapes (docs/MODEL_CONTRACT.md),
  * every output matches the original within --tol (max abs diff) on seeded random inputs of the
    declared shapes (prefill, decode, chain and batch-2 shapes), and
  * ONNX Runtime's EXTENDED-level graph of it has fewer nodes than that of the original;
otherwise the original file is copied unchanged. Prints node counts, fusions and parity per graph.

Needs: onnx, onnxruntime (same version as the runtime, 1.32.0), numpy, sympy.
    .venv-train/bin/python scripts/optimize-graphs.py models/libero_object/ar_target /tmp/ar_opt
Refuses to write into MODEL_DIR, or into an existing non-empty OUT_DIR.
"""
import argparse
import collections
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper
from onnxruntime.transformers.optimizer import optimize_model

# Symbolic dimension sizes for the random parity inputs: prefill, decode, chain, batch 2.
PARITY_DIMS = [
    {"batch": 1, "seq": 90, "past": 0, "total": 90},
    {"batch": 1, "seq": 1, "past": 90, "total": 91},
    {"batch": 1, "seq": 3, "past": 95, "total": 98},
    {"batch": 2, "seq": 10, "past": 4, "total": 14},
]
# Two assignments with every symbolic dim different, for shape specialization.
PROBE_DIMS = [{"batch": 1, "seq": 5, "past": 3, "total": 8},
              {"batch": 2, "seq": 7, "past": 11, "total": 18}]
DTYPES = {onnx.TensorProto.FLOAT: np.float32, onnx.TensorProto.INT64: np.int64}


def signature(model):
    def sig(values):
        out = []
        for v in values:
            t = v.type.tensor_type
            dims = [d.dim_param or d.dim_value for d in t.shape.dim]
            out.append((v.name, t.elem_type, tuple(dims)))
        return out

    return sig(model.graph.input), sig(model.graph.output)


def ort_extended_nodes(path):
    """Node count and op histogram of ONNX Runtime's EXTENDED-level rewrite of `path`."""
    with tempfile.TemporaryDirectory() as tmp:
        dst = str(Path(tmp) / "opt.onnx")
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
        so.optimized_model_filepath = dst
        so.intra_op_num_threads = 1
        ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        m = onnx.load(dst)
    return len(m.graph.node), collections.Counter(n.op_type for n in m.graph.node)


def random_feeds(model, dims, seed=0):
    """Seeded inputs: causal bias, positions P.., small embeddings, normal everything else."""
    rng = np.random.default_rng(seed)
    feeds = {}
    for v in model.graph.input:
        t = v.type.tensor_type
        shape = [d.dim_value if d.dim_value else dims.get(d.dim_param, 1) for d in t.shape.dim]
        dtype = DTYPES.get(t.elem_type)
        if dtype is None:
            raise SystemExit(f"{v.name}: unsupported input dtype {t.elem_type}")
        if dtype is np.int64 and "position" in v.name and len(shape) == 2:
            pos = dims["past"] + np.arange(shape[1], dtype=np.int64)
            feeds[v.name] = np.broadcast_to(pos, shape).copy()
        elif dtype is np.int64:
            feeds[v.name] = rng.integers(0, 4, size=shape, dtype=np.int64)
        elif "bias" in v.name and len(shape) == 4:
            i = np.arange(shape[2])[:, None]
            j = np.arange(shape[3])[None]
            causal = np.where(j <= dims["past"] + i, 0.0, -3.4028235e38).astype(np.float32)
            feeds[v.name] = np.broadcast_to(causal, shape).copy()
        else:
            scale = 0.02 if "embeds" in v.name else 1.0
            feeds[v.name] = (rng.standard_normal(shape) * scale).astype(np.float32)
    return feeds


def session(model_or_path, level=ort.GraphOptimizationLevel.ORT_ENABLE_ALL):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.graph_optimization_level = level
    return ort.InferenceSession(model_or_path, so, providers=["CPUExecutionProvider"])


def run(path, feeds):
    sess = session(path)
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, feeds)))


def _values(model, names, dims):
    """Values of the intermediate tensors `names` (name -> elem type) on random inputs."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    have = {o.name for o in m.graph.output}
    for n, et in names.items():
        if n not in have:
            m.graph.output.append(onnx.helper.make_tensor_value_info(n, et, None))
    sess = session(m.SerializeToString(), ort.GraphOptimizationLevel.ORT_DISABLE_ALL)
    return dict(zip(names, sess.run(list(names), random_feeds(model, dims))))


def _entries(s, ins, kind):
    """Constant shape operand from its values `s` under both probes, or None."""
    if s[0].ndim != 1 or s[0].shape != s[1].shape:
        return None
    new, infer = [], False
    for j in range(len(s[0])):
        a, b = int(s[0][j]), int(s[1][j])
        off = j - (len(s[0]) - len(ins[0])) if kind == "expand" else j
        if a == b and not (kind == "reshape" and a == 0):
            new.append(a)
        elif 0 <= off < len(ins[0]) and a == ins[0][off] and b == ins[1][off]:
            new.append(0 if kind == "reshape" else 1)
        elif kind == "reshape" and not infer:
            new.append(-1)
            infer = True
        else:
            return None
    return np.array(new, dtype=np.int64)


def specialize_shapes(model):
    """Step 1 (see the module doc). Returns how many shape operands became constants."""
    g = model.graph
    prod = {o: n for n in g.node for o in n.output}

    def computed(t):
        return t in prod and prod[t].op_type != "Constant"

    jobs = []
    for n in g.node:
        allowzero = any(a.name == "allowzero" and a.i for a in n.attribute)
        if n.op_type == "Reshape" and computed(n.input[1]) and not allowzero:
            jobs.append((n, 1, "reshape"))
        elif n.op_type == "Expand" and computed(n.input[1]):
            jobs.append((n, 1, "expand"))
        elif n.op_type == "Slice":
            jobs += [(n, k, "const") for k in range(1, len(n.input)) if computed(n.input[k])]
    if not jobs:
        return 0
    names = {}
    for n, k, kind in jobs:
        names[n.input[k]] = onnx.TensorProto.INT64
        if kind != "const":
            names[n.input[0]] = onnx.TensorProto.FLOAT
    vals = [_values(model, names, d) for d in PROBE_DIMS]
    done = 0
    for idx, (n, k, kind) in enumerate(jobs):
        s = [np.asarray(v[n.input[k]]) for v in vals]
        if kind == "const":
            same = s[0].shape == s[1].shape and np.array_equal(s[0], s[1])
            new = s[0] if same else None
        else:
            new = _entries(s, [v[n.input[0]].shape for v in vals], kind)
        if new is None:
            continue
        name = f"{n.input[k]}__specialized_{idx}"
        g.initializer.append(numpy_helper.from_array(np.asarray(new, dtype=s[0].dtype), name))
        n.input[k] = name
        done += 1
    prune(model)
    return done


def prune(model):
    """Removes nodes whose outputs nothing uses, then unused initializers."""
    g = model.graph
    while True:
        used = {o.name for o in g.output} | {i for n in g.node for i in n.input}
        dead = [n for n in g.node if not any(o in used for o in n.output)]
        if not dead:
            break
        for n in dead:
            g.node.remove(n)
    used = {i for n in g.node for i in n.input}
    for init in [i for i in g.initializer if i.name not in used]:
        g.initializer.remove(init)


def rewrite(src, model_type):
    """The rewritten graph and the fusions the transformers optimizer reported."""
    fused = {}
    if model_type:
        om = optimize_model(str(src), model_type=model_type, num_heads=0, hidden_size=0,
                            opt_level=0, use_gpu=False)
        fused = {k: v for k, v in om.get_fused_operator_statistics().items() if v}
        new = om.model
    else:
        new = onnx.load(str(src))
    return new, fused, specialize_shapes(new)


def check(src, dst, orig, new, tol):
    """Reasons to reject `dst` (empty: keep it), max abs diff, ORT node counts before/after."""
    e0, _ = ort_extended_nodes(str(src))
    e1, _ = ort_extended_nodes(str(dst))
    diff, reasons = 0.0, []
    if signature(orig) != signature(new):
        reasons.append("input/output signature changed")
    for dims in PARITY_DIMS:
        feeds = random_feeds(orig, dims, seed=1)
        a, b = run(str(src), feeds), run(str(dst), feeds)
        if set(a) != set(b):
            reasons.append("output names changed")
            break
        diff = max([diff] + [float(np.max(np.abs(a[k] - b[k]))) for k in a if a[k].size])
    if not diff <= tol:
        reasons.append(f"max|diff| {diff:.3g} > {tol:g}")
    if e1 >= e0:
        reasons.append("no fewer nodes after ONNX Runtime's own fusions")
    return reasons, diff, e0, e1


def optimize_one(src, dst, model_type, tol):
    """Writes the first passing candidate (fused + specialized, then specialized only) or a copy
    of the original to `dst`; prints what happened."""
    orig = onnx.load(str(src))
    for mt in dict.fromkeys([model_type, None]):
        new, fused, shapes = rewrite(src, mt)
        onnx.save(new, str(dst))
        reasons, diff, e0, e1 = check(src, dst, orig, new, tol)
        print(f"{src.name} [{'fuse ' + mt + ' + ' if mt else ''}shapes]: nodes "
              f"{len(orig.graph.node)} -> {len(new.graph.node)} (file), {e0} -> {e1} (after ORT "
              f"extended); fusions {fused or 'none'}; shape operands made constant {shapes}; "
              f"max|diff| {diff:.3g}; {'KEPT' if not reasons else 'rejected: ' + '; '.join(reasons)}")
        if not reasons:
            return True
    shutil.copyfile(src, dst)
    print(f"{src.name}: original kept")
    return False


def copy_model_dir(src: Path, out: Path) -> None:
    """Copies the model directory ``src`` to ``out`` without its ONNX graphs (the caller writes
    those), refusing a non-model ``src``, an ``out`` inside, around or equal to it, or a non-empty
    ``out``."""
    if not (src / "manifest.json").is_file():
        sys.exit(f"{src}: no manifest.json, not a model directory")
    if out == src or src in out.parents or out in src.parents:
        sys.exit(f"refusing: {out} overlaps the input directory {src}")
    if out.exists() and any(out.iterdir()):
        sys.exit(f"refusing: {out} exists and is not empty")
    shutil.copytree(src, out, dirs_exist_ok=True, ignore=shutil.ignore_patterns("*.onnx"))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model_dir", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--fuse", metavar="MODEL_TYPE", default=None,
                    help="also run the onnxruntime.transformers optimizer with this model_type "
                         "(gpt2 fuses the decoder's RMSNorms; not bit-exact)")
    ap.add_argument("--tol", type=float, default=1e-4)
    args = ap.parse_args()
    src, out = args.model_dir.resolve(), args.out_dir.resolve()
    copy_model_dir(src, out)
    for f in sorted(src.rglob("*.onnx")):  # nested ones too (fixtures/tiny/drafter/)
        optimize_one(f, out / f.relative_to(src), args.fuse, args.tol)


if __name__ == "__main__":
    main()
