"""Helpers shared by the fixture tests (numpy / onnxruntime / safetensors only; no torch)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[3]
FIXTURES = Path(os.environ.get("WASD_TINY_FIXTURES", REPO / "fixtures" / "tiny"))
TOL = 1e-4


def load_manifest(path: Path = FIXTURES) -> dict:
    return json.loads((path / "manifest.json").read_text())


def load_drafter_manifest(path: Path = FIXTURES) -> dict:
    return json.loads((path / "drafter" / "manifest.json").read_text())


def load_reference(path: Path = FIXTURES):
    from safetensors import safe_open
    from safetensors.numpy import load_file

    with safe_open(str(path / "reference.safetensors"), "np") as f:
        meta = f.metadata()
    return load_file(str(path / "reference.safetensors")), meta


def session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def max_abs(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.max(np.abs(a - b))) if a.size else 0.0


NEG = np.finfo(np.float32).min


def causal_bias(t: int, past: int) -> np.ndarray:
    i = np.arange(t)[:, None]
    j = np.arange(past + t)[None, :]
    return np.where(j <= past + i, 0.0, NEG).astype(np.float32)[None, None]


def tree_bias(parents, past: int) -> np.ndarray:
    n = len(parents)
    b = np.full((n, past + n), NEG, np.float32)
    b[:, :past] = 0.0
    for i in range(n):
        j = i
        while j >= 0:
            b[i, past + j] = 0.0
            j = parents[j]
    return b[None, None]


def bilinear_align_corners_false(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """[B,C,H,W] -> [B,C,out_h,out_w], PyTorch ``interpolate(mode="bilinear",
    align_corners=False)``: src = (dst + 0.5) * in/out - 0.5, clamped at 0, edge-clamped."""
    b, c, h, w = x.shape

    def axis(n_out, n_in):
        src = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
        src = np.maximum(src, 0.0)
        i0 = np.minimum(np.floor(src).astype(int), n_in - 1)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, (src - i0).astype(np.float32)

    y0, y1, wy = axis(out_h, h)
    x0, x1, wx = axis(out_w, w)
    top = x[:, :, y0][:, :, :, x0] * (1 - wx) + x[:, :, y0][:, :, :, x1] * wx
    bot = x[:, :, y1][:, :, :, x0] * (1 - wx) + x[:, :, y1][:, :, :, x1] * wx
    return (top * (1 - wy)[:, None] + bot * wy[:, None]).astype(np.float32)


def spatial_align(world_tokens: np.ndarray, grid_h: int, grid_w: int) -> np.ndarray:
    """[B,Hz,Wz,C] -> [B,C,Hz,Wz] -> bilinear -> [B,C,gh,gw] -> [B,gh*gw,C] (row-major)."""
    x = world_tokens.transpose(0, 3, 1, 2)
    y = bilinear_align_corners_false(x, grid_h, grid_w)
    b, c = y.shape[:2]
    return np.ascontiguousarray(y.reshape(b, c, grid_h * grid_w).transpose(0, 2, 1))


def openvla_decode(tokens, vocab_base: int) -> np.ndarray:
    edges = np.linspace(-1.0, 1.0, 256)
    centers = (edges[:-1] + edges[1:]) / 2.0
    d = vocab_base - np.asarray(tokens, np.int64)
    return centers[np.clip(d - 1, 0, 254)]


def openvla_encode(actions, vocab_base: int) -> np.ndarray:
    a = np.clip(np.asarray(actions, np.float64), -1.0, 1.0)
    return (vocab_base - np.digitize(a, np.linspace(-1.0, 1.0, 256))).astype(np.int64)
