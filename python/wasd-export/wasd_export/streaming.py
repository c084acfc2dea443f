"""Exporting a graph without holding its weights: trace on placeholders, then stream the
checkpoint's tensors into the ONNX file one at a time.

The classic export (``contract.export_onnx``) traces the module with its float32 weights and
lets ``torch.onnx.export`` serialize them, which keeps the weights, the constant-folded copies
(every ``Linear`` weight transposed for its ``MatMul``) and the in-memory protobuf alive at once
(about 4.4x the float32 weights, measured). Here instead:

1. every checkpoint tensor becomes a **placeholder** of its shape that costs almost no memory: an
   ``as_strided`` view with strides ``(rank, ..., 2, 1)`` on a small NaN buffer (so any value
   computed *from* a weight during constant folding shows as NaN and is refused, while a folded
   transpose stays a view whose strides say which permutation it is);
2. the module is exported with ``export_params=False``; the exporter's final parameter table
   (after constant folding, captured where its initializer de-duplication would run, which is
   skipped: placeholders have no values to compare) says, per graph input that stands for a
   constant, which checkpoint tensor and which permutation it is, or that it is a small constant
   computed from real buffers (kept as is);
3. those inputs become initializers and the file is written tensor by tensor from the shards
   (read, converted to float32 or to ``weights_dtype``, permuted, written, freed): into
   ``<file>.data`` with external data, or as one protobuf assembled by hand (the message's
   length-delimited fields are written in order, so the full message never exists in memory).

Two more things keep the peak down: torch's per-node ONNX shape inference is off during the
export (it keeps a full-size contiguous copy of every constant input it meets, placeholders
included; the graphs written here are the same without it), and ``release_large_frees``.

The graph is the classic export's (same nodes and names); only the de-duplication of equal
initializers is not done, so a checkpoint with identical tensors (say, LayerNorm weights still at
their initial ones) gets one initializer per tensor where the classic export shares one. With
``weights_dtype`` bfloat16 / float16 each stored weight is followed by a ``Cast`` to float32.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import torch


class StreamingError(RuntimeError):
    """The traced graph computes something from a weight that streaming cannot reproduce."""


@dataclass
class Placeholders:
    """Placeholder tensors for checkpoint keys, recognised again after export by their storage."""

    by_storage: dict[int, tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=dict)
    _keep: list = field(default_factory=list, repr=False)

    def make(self, key: str, shape) -> torch.Tensor:
        shape = tuple(int(d) for d in shape)
        strides = tuple(range(len(shape), 0, -1))
        size = 1 + sum((d - 1) * s for d, s in zip(shape, strides)) if all(shape) else 1
        base = torch.full((size,), float("nan"), dtype=torch.float32)
        self._keep.append(base)
        self.by_storage[base.untyped_storage().data_ptr()] = (key, shape, strides)
        return torch.as_strided(base, shape, strides)

    def source(self, t: torch.Tensor) -> tuple[str, list[int]] | None:
        """``(checkpoint key, permutation)`` when ``t`` is a placeholder or a permuted view of
        one; None when it is not built on a placeholder."""
        hit = self.by_storage.get(t.untyped_storage().data_ptr())
        if hit is None:
            return None
        key, shape, strides = hit
        if t.storage_offset() != 0 or t.dim() != len(shape):
            raise StreamingError(f"a folded constant is a non-permutation view of {key}; export without "
                                 "streaming (--no-stream)")
        perm, free = [], list(range(len(shape)))
        for d, s in zip(t.shape, t.stride()):
            j = next((j for j in free if shape[j] == d and (strides[j] == s or d == 1)), None)
            if j is None:
                raise StreamingError(f"a folded constant of shape {tuple(t.shape)} is a non-permutation view of "
                                     f"{key}; export without streaming (--no-stream)")
            perm.append(j)
            free.remove(j)
        return key, perm


def release_large_frees() -> None:
    """Serve every allocation of 1 MiB or more with its own mapping (glibc ``mallopt``), so that
    memory freed after each traced op or written tensor goes back to the system at once: glibc's
    adaptive threshold otherwise keeps the tracer's transient weight-sized copies in the heap,
    which measured as +0.7 GB of peak RSS on a 305M-parameter checkpoint. No-op elsewhere."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


WEIGHT_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def export_streamed(module: torch.nn.Module, args: list, path: Path, inputs: list[str], outputs: list[str],
                    dynamic_axes: dict, ph: Placeholders, read, external_data: bool, stamp=None,
                    weights_dtype: str = "float32"):
    """Export ``module`` (whose checkpoint weights are ``ph`` placeholders) to ``path``, reading
    each weight with ``read(key, dtype) -> tensor`` while writing. ``stamp(model)`` may edit the
    weightless ModelProto first (the contract's shapes). With ``weights_dtype`` bfloat16 or
    float16 the checkpoint's tensors are stored in that dtype, each followed by a ``Cast`` to
    float32 (everything else in the graph, and its inputs and outputs, stay float32). Returns the
    weightless ModelProto."""
    import onnx

    path.parent.mkdir(parents=True, exist_ok=True)
    captured: dict = {}
    dedup = torch._C._jit_pass_onnx_deduplicate_initializers

    def capture(graph, params, training):  # the final parameter table; de-duplication skipped
        captured.update(params)
        return params

    from torch.onnx._internal.torchscript_exporter import utils as ts_utils

    torch._C._jit_pass_onnx_deduplicate_initializers = capture
    # torch's per-node ONNX shape inference keeps a contiguous copy of every constant input it
    # sees (here: each placeholder, at full size) until the export ends; on the graphs exported
    # here it changes nothing in the output (tests/test_openvla_export.py compares the graphs),
    # and ONNX's own full check runs on the result below.
    shape_inference = ts_utils.GLOBALS.onnx_shape_inference
    ts_utils.GLOBALS.onnx_shape_inference = False
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore")
            torch.onnx.export(module, tuple(args), str(path), input_names=inputs, output_names=outputs,
                              dynamic_axes=dynamic_axes, opset_version=17, dynamo=False, do_constant_folding=True,
                              export_params=False)
    finally:
        torch._C._jit_pass_onnx_deduplicate_initializers = dedup
        ts_utils.GLOBALS.onnx_shape_inference = shape_inference
    m = onnx.load(str(path))
    dtype = WEIGHT_DTYPES[weights_dtype]
    plan = []  # (name, shape, key, perm, dtype) or (name, shape, tensor, None, None)
    casts = []
    for name, t in captured.items():
        src = ph.source(t)
        if src is not None:
            stored = name if dtype == torch.float32 else f"{name}.{weights_dtype}"
            plan.append((stored, list(t.shape), src[0], src[1], dtype))
            if stored != name:
                casts.append(onnx.helper.make_node("Cast", [stored], [name], to=onnx.TensorProto.FLOAT,
                                                   name=f"/cast_weights/{name}"))
        else:
            if t.is_floating_point() and bool(torch.isnan(t).any()):
                raise StreamingError(f"{path.name}: constant {name} is computed from weights during export "
                                     "(not a permutation); export without streaming (--no-stream)")
            plan.append((name, list(t.shape), t.detach().contiguous(), None, None))
    names = set(captured)
    kept = [i for i in m.graph.input if i.name not in names]
    del m.graph.input[:]
    m.graph.input.extend(kept)
    if stamp is not None:
        stamp(m)
    for c in reversed(casts):
        m.graph.node.insert(0, c)
    _write(m, plan, path, read, external_data)
    return m


def _tensor_header(name: str, shape: list[int], dtype: int):
    import onnx

    t = onnx.TensorProto()
    t.name = name
    t.dims.extend(shape)
    t.data_type = dtype
    return t


def _values(entry, read) -> torch.Tensor:
    name, shape, src, perm, dtype = entry
    if perm is None:
        return src
    t = read(src, dtype)
    if perm != list(range(t.dim())):
        t = t.permute(perm)
    t = t.contiguous()
    if list(t.shape) != shape:
        raise StreamingError(f"{name}: checkpoint tensor {src} has shape {list(t.shape)}, the graph wants {shape}")
    return t


def _dtype(t: torch.Tensor) -> int:
    import onnx

    codes = {torch.float32: onnx.TensorProto.FLOAT, torch.int64: onnx.TensorProto.INT64,
             torch.int32: onnx.TensorProto.INT32, torch.bool: onnx.TensorProto.BOOL,
             torch.float64: onnx.TensorProto.DOUBLE, torch.bfloat16: onnx.TensorProto.BFLOAT16,
             torch.float16: onnx.TensorProto.FLOAT16}
    if t.dtype not in codes:
        raise StreamingError(f"constant of dtype {t.dtype} not supported by the streamed writer")
    return codes[t.dtype]


def _write(m, plan, path: Path, read, external_data: bool) -> None:
    import onnx

    weights = sum(_nbytes(e) for e in plan)
    if weights + m.ByteSize() >= 2 ** 31 - 2 ** 24:
        external_data = True  # past protobuf's 2 GB (as torch.onnx.export switches too)
    if external_data:
        data = path.name + ".data"
        offset = 0
        with open(path.parent / data, "wb") as fh:
            for entry in plan:
                t = _values(entry, read)
                raw = _raw(t)
                tp = _tensor_header(entry[0], entry[1], _dtype(t))
                tp.data_location = onnx.TensorProto.EXTERNAL
                for k, v in (("location", data), ("offset", str(offset)), ("length", str(len(raw)))):
                    e = tp.external_data.add()
                    e.key, e.value = k, v
                fh.write(raw)
                offset += len(raw)
                m.graph.initializer.append(tp)
                del t, raw
        onnx.save(m, str(path))
        onnx.checker.check_model(str(path), full_check=True)
        return
    # One protobuf, written field by field: ModelProto's other fields, then `graph` (field 7) as a
    # length-delimited message whose initializers (GraphProto field 5, each a TensorProto with
    # raw_data = field 9) are appended one at a time. Sizes are known before any data is read.
    (path.parent / (path.name + ".data")).unlink(missing_ok=True)
    heads = []
    for e in plan:
        name, shape, src, perm, dtype = e
        nbytes = _nbytes(e)
        h = _tensor_header(name, shape, _dtype(src if perm is None else torch.empty(0, dtype=dtype))
                           ).SerializeToString() + _key(9) + _varint(nbytes)
        heads.append((h, nbytes))
    graph = m.graph.SerializeToString()
    glen = len(graph) + sum(len(_key(5)) + len(_varint(len(h) + n)) + len(h) + n for h, n in heads)
    rest = type(m)()
    rest.CopyFrom(m)
    rest.ClearField("graph")
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(rest.SerializeToString() + _key(7) + _varint(glen) + graph)
        for entry, (h, n) in zip(plan, heads):
            t = _values(entry, read)
            raw = _raw(t)
            if len(raw) != n:
                raise StreamingError(f"{entry[0]}: {len(raw)} bytes, expected {n}")
            fh.write(_key(5) + _varint(len(h) + n) + h)
            fh.write(raw)
            del t, raw
    os.replace(tmp, path)
    # ONNX's full check (shape inference included) on the graph with the initializers declared as
    # typed graph inputs: re-reading the file would hold all of its weights at once
    c = type(m)()
    c.CopyFrom(m)
    for name, shape, src, perm, dtype in plan:
        code = _dtype(src if perm is None else torch.empty(0, dtype=dtype))
        c.graph.input.append(onnx.helper.make_tensor_value_info(name, code, shape))
    onnx.checker.check_model(c, full_check=True)


def _nbytes(entry) -> int:
    name, shape, src, perm, dtype = entry
    if perm is None:
        return src.numel() * src.element_size()
    return _numel(shape) * torch.empty(0, dtype=dtype).element_size()


def _raw(t: torch.Tensor) -> memoryview:
    """The tensor's bytes (little-endian, row-major), without a copy."""
    return memoryview(t.reshape(-1).view(torch.uint8).numpy())


def _numel(shape) -> int:
    n = 1
    for d in shape:
        n *= int(d)
    return n


def _key(field_no: int) -> bytes:
    return _varint((field_no << 3) | 2)


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)
