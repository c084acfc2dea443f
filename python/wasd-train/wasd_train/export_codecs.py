"""Seeded codebook action decoders for the `univla_codebook` and `actioncodec_chunk` codecs.

    python -m wasd_train.export_codecs --out fixtures/codecs --seed 0

Builds two small, randomly initialized (seeded) PyTorch decoders, exports them to ONNX and
writes, per codec, `action_decoder.onnx`, `manifest.json` (format `wasd-model/1`, kind
`action_codec`) and `reference.safetensors` (inputs and PyTorch outputs). The contract is
`docs/MODEL_CONTRACT.md` §10.

* `univla/`: UniVLA-style latent-action decoder. 4 tokens per action, each one of 16 codes
  (token id = token_offset + code; UniVLA's `<ACT_i>` = 32001 + i) -> code embeddings ->
  MLP -> Tanh -> a chunk [W = 12, 7] in [-1, 1].
* `actioncodec/`: ActionCodec-style chunk decoder. 16 tokens per chunk from a 2048-entry
  codebook -> code embeddings + learned positions -> one self-attention block over the 16
  tokens -> Perceiver-style cross-attention from 20 learned step queries -> Linear -> Tanh ->
  a chunk [20, 7] in [-1, 1].

ONNX input `codes` is int64 [batch, n_tokens] holding **codes** (token id minus token_offset,
in 0..codebook_size); output `actions` is float32 [batch, chunk, 7], normalized units.
The decoders are not trained: they stand in for the released heads with the same interface.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .export_fixtures import save_safetensors

DIMS = 7
N_REF = 8  # reference code sequences per codec

# Synthetic LIBERO-like statistics (the ActionCodec model card's LIBERO example).
LIBERO_Q01 = [-0.8786, -0.8759, -0.9375, -0.1511, -0.2068, -0.2796, 0.0]
LIBERO_Q99 = [0.9375, 0.9107, 0.9375, 0.2036, 0.2636, 0.375, 1.0]
LIBERO_MASK = [True, True, True, True, True, True, False]


class UniVlaDecoder(nn.Module):
    """codes [B, 4] -> embeddings [B, 4, E] -> flatten -> MLP -> tanh -> [B, W, 7]."""

    def __init__(self, codebook: int, n_tokens: int, chunk: int, emb: int = 32, hidden: int = 64):
        super().__init__()
        self.chunk = chunk
        self.embed = nn.Embedding(codebook, emb)
        nn.init.normal_(self.embed.weight, std=1.0)
        self.fc1 = nn.Linear(n_tokens * emb, hidden)
        self.fc2 = nn.Linear(hidden, chunk * DIMS)
        with torch.no_grad():
            self.fc2.weight.mul_(3.0)  # spread the outputs over (-1, 1)

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        x = self.embed(codes).flatten(1)
        x = torch.nn.functional.gelu(self.fc1(x))
        return torch.tanh(self.fc2(x)).reshape(codes.shape[0], self.chunk, DIMS)


class Attention(nn.Module):
    """Plain multi-head attention from primitives (exports cleanly with the legacy exporter)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads, self.hd = heads, dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.o = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        s = ctx.shape[1]
        q = self.q(x).reshape(b, t, self.heads, self.hd).transpose(1, 2)
        kv = self.kv(ctx).reshape(b, s, 2, self.heads, self.hd).permute(2, 0, 3, 1, 4)
        k, v = kv[0], kv[1]
        w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.hd), dim=-1)
        return self.o((w @ v).transpose(1, 2).reshape(b, t, d))


class ActionCodecDecoder(nn.Module):
    """codes [B, 16] -> embeddings + positions -> self-attention block -> cross-attention from
    `chunk` learned queries -> Linear(E, 7) -> tanh -> [B, chunk, 7]."""

    def __init__(self, codebook: int, n_tokens: int, chunk: int, emb: int = 32, heads: int = 4):
        super().__init__()
        self.embed = nn.Embedding(codebook, emb)
        self.pos = nn.Parameter(torch.randn(n_tokens, emb) * 0.5)
        self.queries = nn.Parameter(torch.randn(chunk, emb))
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(emb), nn.LayerNorm(emb), nn.LayerNorm(emb)
        self.self_attn = Attention(emb, heads)
        self.mlp = nn.Sequential(nn.Linear(emb, 2 * emb), nn.GELU(), nn.Linear(2 * emb, emb))
        self.cross = Attention(emb, heads)
        self.out = nn.Linear(emb, DIMS)
        with torch.no_grad():
            self.out.weight.mul_(1.5)

    def forward(self, codes: torch.Tensor) -> torch.Tensor:
        x = self.embed(codes) + self.pos
        h = self.ln1(x)
        x = x + self.self_attn(h, h)
        x = x + self.mlp(self.ln2(x))
        q = self.queries.unsqueeze(0).expand(codes.shape[0], -1, -1)
        y = q + self.cross(q, self.ln3(x))
        return torch.tanh(self.out(y))


CODECS = {
    "univla": dict(codec="univla_codebook", name="wasd-univla-codebook-tiny", token_offset=32001,
                   codebook_size=16, tokens_per_action=4, chunk=12, emb=32, cls=UniVlaDecoder,
                   default_unnorm_key=None),
    "actioncodec": dict(codec="actioncodec_chunk", name="wasd-actioncodec-chunk-tiny",
                        token_offset=257, codebook_size=2048, tokens_per_action=16, chunk=20,
                        emb=32, cls=ActionCodecDecoder, default_unnorm_key="libero_synthetic"),
}


def export_onnx(module: nn.Module, example: torch.Tensor, path: Path) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="You are using the legacy TorchScript-based ONNX export")
        torch.onnx.export(
            module, (example,), str(path), input_names=["codes"], output_names=["actions"],
            dynamic_axes={"codes": {0: "batch"}, "actions": {0: "batch"}}, opset_version=17,
            dynamo=False, do_constant_folding=True,
        )


def unnormalize(a: np.ndarray, q01, q99, mask) -> np.ndarray:
    q01, q99, mask = np.asarray(q01), np.asarray(q99), np.asarray(mask)
    return np.where(mask, 0.5 * (a + 1.0) * (q99 - q01) + q01, a)


def build(key: str, out: Path, seed: int, token_offset: int | None = None) -> dict:
    import onnx
    import onnxruntime as ort

    cfg = dict(CODECS[key])
    if token_offset is not None:
        cfg["token_offset"] = token_offset
    torch.manual_seed(seed)
    n, k, chunk = cfg["tokens_per_action"], cfg["codebook_size"], cfg["chunk"]
    model = cfg["cls"](k, n, chunk, emb=cfg["emb"]).eval()
    model.requires_grad_(False)
    d = out / key
    d.mkdir(parents=True, exist_ok=True)
    onnx_path = d / "action_decoder.onnx"
    export_onnx(model, torch.zeros(2, n, dtype=torch.int64), onnx_path)
    onnx.checker.check_model(str(onnx_path))

    g = torch.Generator().manual_seed(seed + 1)
    codes = torch.randint(0, k, (N_REF, n), generator=g, dtype=torch.int64)
    codes[1] = codes[0]
    codes[1, -1] = (codes[0, -1] + 1) % k  # a neighbour of row 0 (last token differs)
    codes[2] = 0  # all-zero codes
    codes[3] = k - 1  # the last code everywhere
    with torch.no_grad():
        actions = model(codes).numpy().astype(np.float32)
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(["actions"], {"codes": codes.numpy()})[0]
    parity = float(np.abs(got - actions).max())
    assert parity <= 1e-5, f"{key}: ORT vs PyTorch {parity}"

    first_unnorm = unnormalize(actions[:, 0, :].astype(np.float64), LIBERO_Q01, LIBERO_Q99, LIBERO_MASK)
    tokens = codes.numpy() + cfg["token_offset"]
    tensors = {
        "codes": codes.numpy(),
        "tokens": tokens.astype(np.int64),
        "actions": actions,
        "first_action": actions[:, 0, :].astype(np.float64),
        "first_action_unnorm.libero_synthetic": first_unnorm,
    }
    meta = {
        "format": "wasd-reference/1", "model": cfg["name"], "codec": cfg["codec"], "seed": str(seed),
        "token_offset": str(cfg["token_offset"]), "onnx_vs_torch_max_abs": f"{parity:.3e}",
        "torch": torch.__version__, "onnxruntime": ort.__version__, "onnx": onnx.__version__,
    }
    save_safetensors(d / "reference.safetensors", tensors, meta)

    action = {
        "codec": cfg["codec"],
        "token_offset": cfg["token_offset"],
        "codebook_size": k,
        "tokens_per_action": n,
        "token_range": [cfg["token_offset"], cfg["token_offset"] + k - 1],
        "dims": DIMS,
        "chunk": chunk,
        "decoder": "action_decoder.onnx",
        "decoder_input": "codes = token - token_offset",
        "executes": "first action of the chunk",
        "norm_stats": {"libero_synthetic": {"q01": LIBERO_Q01, "q99": LIBERO_Q99, "mask": LIBERO_MASK}},
    }
    if cfg["default_unnorm_key"]:
        action["default_unnorm_key"] = cfg["default_unnorm_key"]
    manifest = {
        "format": "wasd-model/1",
        "kind": "action_codec",
        "name": cfg["name"],
        "files": {"action_decoder": "action_decoder.onnx"},
        "hidden_size": cfg["emb"],
        "seed": seed,
        "action": action,
        "tensors": {
            "action_decoder.onnx": {
                "inputs": [{"name": "codes", "dtype": "int64", "shape": ["batch", n]}],
                "outputs": [{"name": "actions", "dtype": "float32", "shape": ["batch", chunk, DIMS]}],
            }
        },
    }
    (d / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    size = sum(f.stat().st_size for f in d.iterdir())
    print(f"{key}: {d} ({size} bytes), ORT vs PyTorch max abs {parity:.2e}")
    return manifest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("fixtures/codecs"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--univla-offset", type=int, default=None,
                    help="token id of code 0 for the UniVLA codec (default 32001, UniVLA's <ACT_0>)")
    ap.add_argument("--actioncodec-offset", type=int, default=None,
                    help="token id of code 0 for the ActionCodec codec (default 257)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    build("univla", args.out, args.seed, args.univla_offset)
    build("actioncodec", args.out, args.seed, args.actioncodec_offset)


if __name__ == "__main__":
    main()
