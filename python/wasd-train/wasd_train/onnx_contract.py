"""The ONNX model contract as the exporters write it (docs/MODEL_CONTRACT.md): the export call, the
key/value input names, the files of a target export, each file's contracted inputs and outputs
(``contract``, stamped on the exported graphs by ``apply_contract``, read back by
``onnx_tensors``), the ONNX Runtime session the parity checks use, the byte-deterministic
safetensors writer and the toolchain's versions. Shared by the tiny fixtures
(``export_fixtures``), the proprio fixture and the training pipeline."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .models import DecoderWrapper, EmbedWrapper, TinyDims, TinyVLA, causal_bias

FORMAT = "wasd-model/1"
# the image normalization every exported vision encoder expects (ImageNet mean / std)
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]

def export(module, args, path: Path, input_names, output_names, dynamic_axes):
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="You are using the legacy TorchScript-based ONNX export")
        torch.onnx.export(
            module, tuple(args), str(path), input_names=input_names, output_names=output_names,
            dynamic_axes=dynamic_axes, opset_version=17, dynamo=False, do_constant_folding=True,
        )


def kv_names(prefix: str, n: int):
    out = []
    for i in range(n):
        out += [f"{prefix}.{i}.key", f"{prefix}.{i}.value"]
    return out


class TargetFile(NamedTuple):
    """One ONNX file of a target export: its manifest role, file name, the module exported, example
    inputs, input / output names and dynamic axes."""

    role: str
    file: str
    module: torch.nn.Module
    args: list
    inputs: list[str]
    outputs: list[str]
    dynamic_axes: dict


def target_exports(model: TinyVLA, use_wab: bool, proprio: bool = True) -> list[TargetFile]:
    """The ONNX files of a pipeline target export (docs/MODEL_CONTRACT.md): ``pipeline.export_target``
    writes them (and its manifest's ``files`` roles) from this list and ``warm_start`` re-exports
    from it, so the two name their initializers alike. A model with a proprio encoder exports its
    vision encoder with the ``proprio`` input; ``proprio=False`` leaves the input out (for a model
    whose ``vision.proprio`` the caller has detached: the graph of an image-only export)."""
    d = model.d
    L = d.layers
    pv = torch.zeros(1, 3, d.image, d.image)
    bt = {0: "batch", 1: "seq"}
    t, p = 3, 5
    past = [torch.zeros(1, d.kv_heads, p, d.head_dim)] * (2 * L)
    if d.proprio_dim and proprio:
        vision = TargetFile("vision_encoder", "vision_encoder.onnx", model.vision, [pv, torch.zeros(1, d.proprio_dim)],
                            ["pixel_values", "proprio"], ["image_features"],
                            {"pixel_values": {0: "batch"}, "proprio": {0: "batch"}, "image_features": {0: "batch"}})
    else:
        vision = TargetFile("vision_encoder", "vision_encoder.onnx", model.vision, [pv], ["pixel_values"], ["image_features"],
                            {"pixel_values": {0: "batch"}, "image_features": {0: "batch"}})
    files = [
        vision,
        TargetFile("embed_tokens", "embed_tokens.onnx", EmbedWrapper(model.lm).eval(),
                   [torch.zeros(1, 3, dtype=torch.long)], ["input_ids"], ["inputs_embeds"],
                   {"input_ids": bt, "inputs_embeds": bt}),
        TargetFile("decoder", "decoder_model_merged.onnx", DecoderWrapper(model.lm).eval(),
                   [torch.zeros(1, t, d.hidden), causal_bias(t, p), torch.arange(p, p + t)[None]] + past,
                   ["inputs_embeds", "attention_bias", "position_ids"] + kv_names("past_key_values", L),
                   ["logits", "hidden_states"] + kv_names("present", L),
                   {"inputs_embeds": bt, "attention_bias": {0: "batch", 2: "seq", 3: "total"}, "position_ids": bt,
                    "logits": bt, "hidden_states": bt,
                    **{n: {0: "batch", 2: "past"} for n in kv_names("past_key_values", L)},
                    **{n: {0: "batch", 2: "total"} for n in kv_names("present", L)}}),
    ]
    if use_wab:
        files += [
            TargetFile("world_bias", "world_bias.onnx", model.wab, [pv], ["pixel_values"], ["world_bias"],
                       {"pixel_values": {0: "batch"}, "world_bias": {0: "batch"}}),
            TargetFile("vae_encoder", "vae_encoder.onnx", model.wab.vae, [pv], ["pixel_values"], ["latent"],
                       {"pixel_values": {0: "batch"}, "latent": {0: "batch"}}),
            TargetFile("wab_encoder", "wab_encoder.onnx", model.wab.encoder,
                       [torch.zeros(1, d.vae_channels, d.vae_grid, d.vae_grid)], ["latent"], ["world_tokens"],
                       {"latent": {0: "batch"}, "world_tokens": {0: "batch"}}),
            TargetFile("wab_head", "wab_head.onnx", model.wab.head, [torch.zeros(1, d.num_patches, d.wab_width)],
                       ["aligned_tokens"], ["world_bias"], {"aligned_tokens": {0: "batch"}, "world_bias": {0: "batch"}}),
        ]
    return files


def contract(d: TinyDims) -> dict:
    """The ONNX I/O contract per file: (name, dtype, shape); symbolic dims are strings
    ("batch", "seq" = T new tokens, "past" = P cached, "total" = P + T)."""
    f32, i64 = "float32", "int64"
    pv = ("pixel_values", f32, ["batch", 3, d.image, d.image])
    kvh, hd = d.kv_heads, d.head_dim

    def kv(prefix, n, seq):
        return [(f"{prefix}.{i}.{k}", f32, ["batch", kvh, seq, hd]) for i in range(n) for k in ("key", "value")]

    def dec(n, extra):
        ins = [("inputs_embeds", f32, ["batch", "seq", d.hidden])] + extra + [
            ("attention_bias", f32, ["batch", 1, "seq", "total"]), ("position_ids", i64, ["batch", "seq"])]
        return {"inputs": ins + kv("past_key_values", n, "past"),
                "outputs": [("logits", f32, ["batch", "seq", d.vocab]), ("hidden_states", f32, ["batch", "seq", d.hidden])]
                + kv("present", n, "total")}

    vision_in = [pv] + ([("proprio", f32, ["batch", d.proprio_dim])] if d.proprio_dim else [])
    return {
        "vision_encoder.onnx": {"inputs": vision_in, "outputs": [("image_features", f32, ["batch", d.num_patches, d.hidden])]},
        "embed_tokens.onnx": {"inputs": [("input_ids", i64, ["batch", "seq"])],
                              "outputs": [("inputs_embeds", f32, ["batch", "seq", d.hidden])]},
        "decoder_model_merged.onnx": dec(d.layers, []),
        "world_bias.onnx": {"inputs": [pv], "outputs": [("world_bias", f32, ["batch", d.num_patches, d.hidden])]},
        "vae_encoder.onnx": {"inputs": [pv],
                             "outputs": [("latent", f32, ["batch", d.vae_channels, d.vae_grid, d.vae_grid])]},
        "wab_encoder.onnx": {"inputs": [("latent", f32, ["batch", d.vae_channels, d.vae_grid, d.vae_grid])],
                             "outputs": [("world_tokens", f32, ["batch", d.vae_grid, d.vae_grid, d.wab_width])]},
        "wab_head.onnx": {"inputs": [("aligned_tokens", f32, ["batch", d.num_patches, d.wab_width])],
                          "outputs": [("world_bias", f32, ["batch", d.num_patches, d.hidden])]},
        "drafter/drafter.onnx": dec(1, [("target_hidden", f32, ["batch", "seq", d.hidden])]),
    }


def apply_contract(path: Path, spec: dict) -> None:
    """Check names/dtypes of the exported graph I/O and stamp the contract shapes on them (the
    exporter leaves auto-named symbolic dims where it could not infer a constant)."""
    import onnx

    m = onnx.load(str(path))
    codes = {"float32": 1, "int64": 7}
    for vals, want in ((m.graph.input, spec["inputs"]), (m.graph.output, spec["outputs"])):
        assert [v.name for v in vals] == [w[0] for w in want], (path, [v.name for v in vals], want)
        for v, (name, dtype, shape) in zip(vals, want):
            tt = v.type.tensor_type
            assert tt.elem_type == codes[dtype], (path, name, tt.elem_type)
            assert len(tt.shape.dim) == len(shape), (path, name)
            for dim, want_dim in zip(tt.shape.dim, shape):
                if isinstance(want_dim, str):
                    dim.dim_param = want_dim
                else:
                    if dim.HasField("dim_value"):
                        assert dim.dim_value == want_dim, (path, name, dim.dim_value, want_dim)
                    dim.dim_value = want_dim
    onnx.checker.check_model(m, full_check=True)
    onnx.save(m, str(path))


def onnx_tensors(path: Path) -> dict:
    import onnx

    m = onnx.load(str(path))
    dt = {1: "float32", 7: "int64", 2: "uint8", 6: "int32", 11: "float64", 10: "float16"}

    def desc(v):
        tt = v.type.tensor_type
        shape = [dd.dim_param if dd.HasField("dim_param") else int(dd.dim_value) for dd in tt.shape.dim]
        return {"name": v.name, "dtype": dt[tt.elem_type], "shape": shape}

    return {"inputs": [desc(v) for v in m.graph.input], "outputs": [desc(v) for v in m.graph.output]}


def ort_session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


_ST_DTYPES = {np.dtype("float32"): "F32", np.dtype("float64"): "F64", np.dtype("int64"): "I64",
              np.dtype("uint8"): "U8", np.dtype("int32"): "I32"}


def save_safetensors(path: Path, tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> None:
    """Byte-deterministic safetensors writer (sorted keys; the library's header order is not
    stable). Layout: u64 LE header size, JSON header (space-padded to 8 bytes), raw LE data."""
    header: dict = {"__metadata__": dict(sorted(metadata.items()))}
    blobs, off = [], 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name])
        raw = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": _ST_DTYPES[a.dtype], "shape": list(a.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    h = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little"))
        f.write(h)
        for raw in blobs:
            f.write(raw)


def versions() -> dict:
    import onnx
    import onnxruntime
    import safetensors
    import tokenizers
    import transformers

    return {"torch": torch.__version__, "transformers": transformers.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "tokenizers": tokenizers.__version__,
            "safetensors": safetensors.__version__, "numpy": np.__version__}
