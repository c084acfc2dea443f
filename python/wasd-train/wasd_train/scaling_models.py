"""Random-weight targets and drafters of a chosen width and depth, in the bundled models' contract,
for the cost-scaling study (`scripts/scaling-study.sh`, docs/results/scaling.md).

The weights are random (transformers' own initialization, seeded), so the models decode nothing
useful; what they preserve is everything that sets the run time: the prompt layout (BOS, 64 image
tokens, the instruction), the vision encoder of the bundled sets, the decoder's shape (width,
depth, grouped-query heads, MLP ratio 3), the EAGLE drafter head at the target's width with the
bundled 8-row prompt window, and the same graph rewrite the bundled graphs get
(`scripts/optimize-graphs.py`). Acceptance is imposed at benchmark time (`wasd bench
--agreement`), not learned.

Only the action tokens can win the argmax: the language-model head's rows for the text tokens are
zero, so a random target still emits a decodable 7-token action (as a trained one does).

    python -m wasd_train.scaling_models OUT --hidden 512 --layers 12 [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from .models import Drafter, TinyDims, TinyVLA
from .pipeline.export import export_drafter, export_target
from .tiny_tokenizer import TEXT_VOCAB, build_tokenizer

REPO = Path(__file__).resolve().parents[3]
# The bundled LIBERO sets' dimensions outside the decoder (models/libero_object/*/training_config.json).
BUNDLED = TinyDims(hidden=128, layers=6, heads=4, kv_heads=2, head_dim=32, intermediate=384, vocab=512,
                   max_positions=256, image=128, patch=16, vision_width=96)
HEAD_DIM = 32
INSTRUCTION = "pick up the alphabet soup and place it in the basket"
NORM_STATS = {"q01": [-1.0] * 7, "q99": [1.0] * 7, "mask": [True] * 6 + [False]}


def dims(hidden: int, layers: int) -> TinyDims:
    """The bundled dims with the decoder at ``hidden`` x ``layers`` (head width 32, KV heads half
    the query heads, MLP 3x)."""
    if hidden % (2 * HEAD_DIM):
        raise ValueError(f"--hidden must be a multiple of {2 * HEAD_DIM}, not {hidden}")
    heads = hidden // HEAD_DIM
    return replace(BUNDLED, hidden=hidden, layers=layers, heads=heads, kv_heads=heads // 2, intermediate=3 * hidden)


def decoder_parameters(d: TinyDims) -> int:
    """Parameters of the decoder (embeddings, layers, head), the size the study is plotted against."""
    attn = d.hidden * d.heads * d.head_dim * 2 + d.hidden * d.kv_heads * d.head_dim * 2
    mlp = 3 * d.hidden * d.intermediate
    return d.layers * (attn + mlp + 2 * d.hidden) + 2 * d.vocab * d.hidden + d.hidden


def random_model(d: TinyDims, seed: int) -> TinyVLA:
    torch.manual_seed(seed)
    model = TinyVLA(d).eval()
    with torch.no_grad():
        model.lm.lm_head.weight[:TEXT_VOCAB] = 0.0  # text tokens never win the argmax
    return model


def optimize(raw: Path, out: Path) -> None:
    """The bundled graphs' bit-exact rewrite (scripts/optimize-graphs.py) from ``raw`` into ``out``."""
    subprocess.run([sys.executable, str(REPO / "scripts" / "optimize-graphs.py"), str(raw), str(out)], check=True)


def build(out: Path, hidden: int, layers: int, seed: int = 0, log=print) -> dict:
    """Writes ``out/target`` and ``out/drafter`` and returns a summary (dims, parameters, parity)."""
    d = dims(hidden, layers)
    model = random_model(d, seed)
    tok = build_tokenizer()
    image = np.random.default_rng(seed).integers(0, 256, (d.image, d.image, 3), dtype=np.uint8)
    name = f"wasd-scaling-h{hidden}-l{layers}"
    with tempfile.TemporaryDirectory() as tmp:
        raw_t, raw_d = Path(tmp) / "target", Path(tmp) / "drafter"
        ref = export_target(model, False, raw_t, name, tok, NORM_STATS, "scaling", image, INSTRUCTION, log)
        ref["embed_table"] = model.lm.model.embed_tokens.weight.detach().numpy().copy()
        torch.manual_seed(seed + 1)
        drafter = Drafter(d, model.lm).eval()
        dpar = export_drafter(drafter, d, raw_d, f"{name}-drafter", name, ref, tok, log, window=8)
        out.mkdir(parents=True, exist_ok=True)
        optimize(raw_t, out / "target")
        optimize(raw_d, out / "drafter")
    summary = {"name": name, "seed": seed, "dims": asdict(d), "decoder_parameters": decoder_parameters(d),
               "target_parity": ref["parity"], "drafter_parity": dpar}
    (out / "scaling_model.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--hidden", type=int, required=True)
    ap.add_argument("--layers", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    s = build(a.out, a.hidden, a.layers, a.seed)
    print(f"{s['name']}: {s['decoder_parameters'] / 1e6:.1f}M decoder parameters -> {a.out}")


if __name__ == "__main__":
    main()
