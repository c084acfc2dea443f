"""The tiny proprio fixture: fixtures/tiny's target with a robot-state input (docs/MODEL_CONTRACT.md).

    python -m wasd_train.export_proprio_fixture --tiny fixtures/tiny --out fixtures/tiny-proprio

Loads fixtures/tiny's target weights back from its ONNX files (``warm_start.load_target_weights``,
checked against its own reference), adds a ``ProprioEncoder`` for the gripper's two finger
positions with seeded non-zero weights (so the state visibly moves the image tokens and the
action), and writes only what differs from fixtures/tiny:

* ``vision_encoder.onnx``: inputs ``pixel_values`` [B,3,64,64] and ``proprio`` [B,2];
* ``manifest.json``: fixtures/tiny's AR target manifest (no world bias) with the ``proprio`` key;
  its other files point at ``../tiny/``;
* ``reference.safetensors`` + ``reference.json``: for fixtures/tiny's reference image and prompt
  under two gripper states (``open`` and ``closed``), the proprio, image features and the greedy
  AR action tokens (no world bias), the image features checked against ONNX Runtime. The two
  states decode the same tokens: fixtures/tiny's decoder was trained on data whose actions follow
  the prompt alone (any image, even noise, decodes them), so the state shows in the image features
  and the first token's logits (``<state>.prefill.last_logits``), not in the action.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from . import codec
from .export_fixtures import (ACTION_DIMS, apply_contract, contract, export, onnx_tensors, ort_session, save_safetensors,
                              versions)
from .models import TinyDims, TinyVLA, prefill_and_greedy
from .tiny_tokenizer import VOCAB_BASE
from .warm_start import load_target_weights

# the two states the reference covers: fingers open (as LIBERO resets them) and closed on nothing
STATES = {"open": [0.0390, -0.0390], "closed": [0.0005, -0.0005]}
PARITY_TOL = 1e-4
FC2_STD = 2.0  # the output layer's scale: the state moves the image tokens by about their own size


def build(tiny: Path, out: Path, seed: int = 0, log=print) -> dict:
    torch.manual_seed(seed)
    torch.set_num_threads(1)
    d = TinyDims(proprio_dim=2)
    model = TinyVLA(d)
    with tempfile.TemporaryDirectory() as tmp:  # fixtures/tiny has no training_config.json: give it its dims
        src = Path(tmp) / "tiny"
        shutil.copytree(tiny, src)
        (src / "training_config.json").write_text(json.dumps({"dims": asdict(TinyDims())}))
        report = load_target_weights(model, src, log=log, world_bias=True)
    gen = torch.Generator().manual_seed(seed + 100)
    enc = model.vision.proprio
    enc.set_stats([0.02, -0.02], [0.015, 0.015])
    with torch.no_grad():
        for p in (enc.fc1.weight, enc.fc1.bias, enc.fc2.weight, enc.fc2.bias):
            p.copy_(torch.randn(p.shape, generator=gen) * (FC2_STD if p is enc.fc2.weight else 0.5))
    model.eval()

    out.mkdir(parents=True, exist_ok=True)
    pv_dummy = torch.zeros(1, 3, d.image, d.image)
    export(model.vision, [pv_dummy, torch.zeros(1, 2)], out / "vision_encoder.onnx", ["pixel_values", "proprio"],
           ["image_features"], {"pixel_values": {0: "batch"}, "proprio": {0: "batch"}, "image_features": {0: "batch"}})
    apply_contract(out / "vision_encoder.onnx", contract(d)["vision_encoder.onnx"])

    from safetensors.numpy import load_file

    R0 = load_file(str(tiny / "reference.safetensors"))
    pv, ids = torch.from_numpy(R0["pixel_values"]), torch.from_numpy(R0["input_ids"])
    man = json.loads((tiny / "manifest.json").read_text())
    st = man["action"]["norm_stats"][man["action"]["default_unnorm_key"]]
    R, tokens, parity = {"pixel_values": R0["pixel_values"], "input_ids": R0["input_ids"]}, {}, {}
    sess = ort_session(out / "vision_encoder.onnx")
    with torch.no_grad():
        for name, state in STATES.items():
            pr = torch.tensor([state], dtype=torch.float32)
            feats = model.vision(pv, pr)
            o, toks, _ = prefill_and_greedy(model, model.prefill_embeds(pv, ids, use_wab=False, proprio=pr), ACTION_DIMS)
            a_norm = codec.decode(np.array(toks), VOCAB_BASE)
            R[f"{name}.proprio"] = pr.numpy()
            R[f"{name}.image_features"] = feats.numpy()
            R[f"{name}.prefill.last_logits"] = o[0][:, -1].numpy()
            R[f"{name}.ar.tokens"] = np.array(toks, np.int64)
            R[f"{name}.ar.actions"] = codec.unnormalize(a_norm, st["q01"], st["q99"], st["mask"]).astype(np.float64)
            tokens[name] = toks
            got = sess.run(None, {"pixel_values": R0["pixel_values"], "proprio": pr.numpy()})[0]
            parity[f"max_abs.{name}.image_features"] = float(np.max(np.abs(got - feats.numpy())))
    moved = float(np.max(np.abs(R["open.image_features"] - R["closed.image_features"])))
    if moved < 0.1:
        raise RuntimeError(f"the two states move the image features by {moved:.3g} only")
    worst = max(parity.values())
    if worst > PARITY_TOL:
        raise RuntimeError(f"ONNX Runtime parity failed: {parity}")

    m = {k: v for k, v in man.items() if k not in ("world_bias", "tensors")}
    m["name"] = "wasd-tiny-proprio-target"
    m["files"] = {"vision_encoder": "vision_encoder.onnx", "embed_tokens": "../tiny/embed_tokens.onnx",
                  "decoder": "../tiny/decoder_model_merged.onnx", "tokenizer": "../tiny/tokenizer.json"}
    m["proprio"] = {"dim": 2, "name": "gripper_qpos",
                    "source": "robosuite robot0_gripper_qpos (LIBERO obs/gripper_states), raw; standardized inside vision_encoder.onnx"}
    m["requires"] = ["proprio"]
    m["tensors"] = {"vision_encoder.onnx": onnx_tensors(out / "vision_encoder.onnx"),
                    **{k: v for k, v in man["tensors"].items() if k in ("embed_tokens.onnx", "decoder_model_merged.onnx")}}
    (out / "manifest.json").write_text(json.dumps(m, indent=2) + "\n")
    meta = {"format": "wasd-reference/1", "model": m["name"], "seed": str(seed), "from": "fixtures/tiny (weights read back from its ONNX files)",
            "prompt": str(json.loads((tiny / "reference.json").read_text())["metadata"]["prompt"])}
    save_safetensors(out / "reference.safetensors", R, meta)
    (out / "reference.json").write_text(json.dumps({
        "format": "wasd-reference/1", "file": "reference.safetensors", "metadata": meta, "states": STATES,
        "ar_tokens": tokens, "parity": parity, "parity_tolerance": PARITY_TOL, "warm_start": report,
        "tensors": {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in R.items()},
        "note": "pixel_values / input_ids are fixtures/tiny's reference inputs; <state>.prefill.last_logits: the decoder's "
                "prefill logits at the last row (the first action token's) without the world bias; <state>.ar.tokens: greedy AR decoding "
                "without the world bias; <state>.ar.actions: those tokens decoded and un-normalized with the manifest's "
                "default norm_stats (the gripper as the codec leaves it, before any LIBERO post-processing)",
        "versions": versions()}, indent=2) + "\n")
    log(f"wrote {out}: tokens {tokens}, parity {parity}")
    return {"tokens": tokens, "parity": parity}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", type=Path, default=Path("fixtures/tiny"))
    ap.add_argument("--out", type=Path, default=Path("fixtures/tiny-proprio"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    build(args.tiny, args.out, args.seed)


if __name__ == "__main__":
    main()
