"""The ONNX side of the model contract (docs/MODEL_CONTRACT.md, ``wasd-model/1``) as this exporter
writes it: the export call, cache tensor names, the contracted I/O of each target file, stamping
those shapes on an exported graph and reading them back for the manifest, the additive attention
biases (causal, tree) and an ONNX Runtime session. Our own version of what
``wasd_train.onnx_contract`` does for the fixtures, kept free of the training package."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

FORMAT = "wasd-model/1"
NEG = float(torch.finfo(torch.float32).min)
F32, I64 = "float32", "int64"


def kv_names(prefix: str, n: int) -> list[str]:
    """``prefix.0.key, prefix.0.value, prefix.1.key, ...`` (the contract's cache order)."""
    return [f"{prefix}.{i}.{k}" for i in range(n) for k in ("key", "value")]


def export_onnx(module: torch.nn.Module, args: list, path: Path, inputs: list[str], outputs: list[str],
                dynamic_axes: dict, external_data: bool = False) -> None:
    """TorchScript-based export at opset 17 (the fixtures' toolchain). With ``external_data`` (or
    when torch had to switch to it: graphs past protobuf's 2 GB), the weights go to one
    ``<file>.data`` beside the graph, which ONNX Runtime reads from the graph's directory."""
    import onnx
    from onnx.external_data_helper import _get_all_tensors, uses_external_data

    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore")
        torch.onnx.export(module, tuple(args), str(path), input_names=inputs, output_names=outputs,
                          dynamic_axes=dynamic_axes, opset_version=17, dynamo=False, do_constant_folding=True)
    m = onnx.load(str(path), load_external_data=False)
    stray = {next(e.value for e in t.external_data if e.key == "location")
             for t in _get_all_tensors(m) if uses_external_data(t)}
    if not external_data and not stray:
        return
    m = onnx.load(str(path))  # with its data, wherever torch put it
    data = path.name + ".data"
    onnx.save_model(m, str(path), save_as_external_data=True, all_tensors_to_one_file=True, location=data,
                    size_threshold=1024)
    for name in stray - {data}:
        (path.parent / name).unlink(missing_ok=True)


def target_contract(image: int, patches: int, hidden: int, layers: int, kv_heads: int, head_dim: int,
                    vocab: int) -> dict:
    """(name, dtype, shape) per input/output of the three target graphs; strings are symbolic."""

    def kv(prefix, seq):
        return [(n, F32, ["batch", kv_heads, seq, head_dim]) for n in kv_names(prefix, layers)]

    return {
        "vision_encoder.onnx": {
            "inputs": [("pixel_values", F32, ["batch", 3, image, image])],
            "outputs": [("image_features", F32, ["batch", patches, hidden])]},
        "embed_tokens.onnx": {
            "inputs": [("input_ids", I64, ["batch", "seq"])],
            "outputs": [("inputs_embeds", F32, ["batch", "seq", hidden])]},
        "decoder_model_merged.onnx": {
            "inputs": [("inputs_embeds", F32, ["batch", "seq", hidden]),
                       ("attention_bias", F32, ["batch", 1, "seq", "total"]),
                       ("position_ids", I64, ["batch", "seq"])] + kv("past_key_values", "past"),
            "outputs": [("logits", F32, ["batch", "seq", vocab]),
                        ("hidden_states", F32, ["batch", "seq", hidden])] + kv("present", "total")},
    }


def stamp_contract(path: Path, spec: dict) -> None:
    """Check the exported graph's I/O names and dtypes against ``spec`` and write the contract's
    shapes on them (the exporter leaves generated names where a dimension is dynamic)."""
    import onnx

    m = onnx.load(str(path), load_external_data=False)  # external weights stay where they are
    stamp_model(m, spec, path.name)
    onnx.save(m, str(path))
    onnx.checker.check_model(str(path), full_check=True)


def stamp_model(m, spec: dict, name: str) -> None:
    """``stamp_contract`` on a ModelProto in memory (``name`` for the messages)."""
    import onnx

    path = Path(name)
    codes = {F32: onnx.TensorProto.FLOAT, I64: onnx.TensorProto.INT64}
    for vals, want in ((m.graph.input, spec["inputs"]), (m.graph.output, spec["outputs"])):
        got = [v.name for v in vals]
        if got != [w[0] for w in want]:
            raise RuntimeError(f"{path.name}: exported tensors {got}, the contract wants {[w[0] for w in want]}")
        for v, (name, dtype, shape) in zip(vals, want):
            tt = v.type.tensor_type
            if tt.elem_type != codes[dtype] or len(tt.shape.dim) != len(shape):
                raise RuntimeError(f"{path.name}: {name} is not {dtype} of rank {len(shape)}")
            for dim, want_dim in zip(tt.shape.dim, shape):
                if isinstance(want_dim, str):
                    dim.dim_param = want_dim
                else:
                    if dim.HasField("dim_value") and dim.dim_value != want_dim:
                        raise RuntimeError(f"{path.name}: {name} has {dim.dim_value} where the contract has {want_dim}")
                    dim.dim_value = want_dim


def onnx_tensors(path: Path) -> dict:
    """The graph's inputs and outputs as the manifest's ``tensors`` section lists them."""
    import onnx

    m = path if isinstance(path, onnx.ModelProto) else onnx.load(str(path), load_external_data=False)
    names = {onnx.TensorProto.FLOAT: F32, onnx.TensorProto.INT64: I64}

    def desc(v):
        tt = v.type.tensor_type
        shape = [d.dim_param if d.HasField("dim_param") else int(d.dim_value) for d in tt.shape.dim]
        return {"name": v.name, "dtype": names[tt.elem_type], "shape": shape}

    return {"inputs": [desc(v) for v in m.graph.input], "outputs": [desc(v) for v in m.graph.output]}


def causal_bias(t: int, past: int) -> torch.Tensor:
    """[1,1,T,P+T]: 0 where key j <= P + i, else NEG (chain and prefill)."""
    i = torch.arange(t)[:, None]
    j = torch.arange(past + t)[None, :]
    return torch.where(j <= past + i, 0.0, NEG).to(torch.float32)[None, None]


def tree_bias(parents: list[int], past: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ancestor-or-self bias [1,1,N,P+N] and depths [N] of a tree (parents before children)."""
    n = len(parents)
    bias = torch.full((n, past + n), NEG, dtype=torch.float32)
    bias[:, :past] = 0.0
    depth = torch.zeros(n, dtype=torch.long)
    for i, p in enumerate(parents):
        if p >= i:
            raise ValueError(f"tree parent {p} of node {i} must come before it")
        depth[i] = 0 if p < 0 else depth[p] + 1
        j = i
        while j >= 0:
            bias[i, past + j] = 0.0
            j = parents[j]
    return bias[None, None], depth


def ort_session(path: Path):
    """A single-threaded CPU ONNX Runtime session."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def as_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()
