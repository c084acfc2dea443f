"""One-off cross-check against upstream's own modeling code (not in CI).

    python -m wasd_export.upstream_check --upstream PATH [--checkpoint DIR] [--export DIR]
        [--wasd-bin PATH] [--json OUT]

``PATH`` is a checkout of ``openvla/openvla`` (or its ``prismatic/extern/hf`` folder); nothing of
it is copied into this repository, it is imported from where the user put it. On the checkpoint
(default: a fresh tiny one from ``wasd_export.tiny_checkpoint``), this builds upstream's
``OpenVLAForActionPrediction`` from ``config.json`` (weights loaded **strictly** from the shards,
so every key name must be upstream's), preprocesses a seeded image with upstream's
``PrismaticImageProcessor`` and runs upstream's ``predict_action``; then it compares with the
export (``wasd-export openvla``): the first-step logits through ONNX Runtime, the 7 greedy
tokens, and the action from ``wasd act`` (the Rust runtime) when a binary is given or found.

Upstream pins timm 0.9.x and transformers 4.40; to run it under this toolchain (timm 1.0,
transformers 5) the script applies small shims, each only to make upstream's code load, none
changing what it computes: ``timm.__version__`` reported as 0.9.16 (upstream refuses other
versions), ``transformers.tokenization_utils`` names re-exported, eager attention chosen before
init, ``tie_weights`` accepting transformers 5's keyword (Llama-2 ties nothing), and
the backbones' ``forward`` unpacking the list that timm 1.0's ``get_intermediate_layers``
returns (0.9 returned a tuple, which upstream unpacks), and ``generate`` as a plain greedy loop over upstream's own ``forward`` (upstream's class no longer
inherits ``GenerationMixin`` under transformers 5); ``predict_action`` itself (the 29871 rule,
decoding, un-normalization) is upstream's.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import torch

INSTRUCTION = "Put the bowl on the stove"


def load_upstream(path: Path):
    """Import upstream's ``prismatic/extern/hf`` modules from ``path`` under a private package."""
    import timm
    import transformers
    import transformers.tokenization_utils_base as tub

    hf = path / "prismatic" / "extern" / "hf" if (path / "prismatic").exists() else path
    if not (hf / "modeling_prismatic.py").exists():
        raise SystemExit(f"{hf}: no modeling_prismatic.py (pass a checkout of openvla/openvla)")
    shim = types.ModuleType("transformers.tokenization_utils")
    for n in ("PaddingStrategy", "PreTokenizedInput", "TextInput", "TruncationStrategy"):
        setattr(shim, n, getattr(tub, n))
    sys.modules["transformers.tokenization_utils"] = shim
    transformers.tokenization_utils = shim
    timm.__version__ = "0.9.16"
    pkg = types.ModuleType("upstream_hf")
    pkg.__path__ = [str(hf)]
    sys.modules["upstream_hf"] = pkg
    mods = {}
    for name in ("configuration_prismatic", "modeling_prismatic", "processing_prismatic"):
        spec = importlib.util.spec_from_file_location(f"upstream_hf.{name}", hf / f"{name}.py")
        m = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = m
        spec.loader.exec_module(m)
        mods[name] = m
    return mods


def _unpack_list(fn):
    def wrapper(*args, **kwargs):
        out = fn(*args, **kwargs)
        return out[0] if isinstance(out, list) else out

    return wrapper


def upstream_model(mods, ckpt: Path):
    from safetensors.torch import load_file

    raw = json.loads((ckpt / "config.json").read_text())
    cfg = mods["configuration_prismatic"].OpenVLAConfig(
        **{k: v for k, v in raw.items() if k not in ("architectures", "auto_map", "model_type", "transformers_version")})
    cfg._attn_implementation = "eager"
    cfg.text_config._attn_implementation = "eager"
    modeling = mods["modeling_prismatic"]
    modeling.PrismaticPreTrainedModel._supports_sdpa = False
    modeling.PrismaticForConditionalGeneration.tie_weights = lambda self, *a, **k: None
    model = modeling.OpenVLAForActionPrediction(cfg).float().eval()  # compared in float32 (the export's dtype)
    for name in ("featurizer", "fused_featurizer"):
        f = getattr(model.vision_backbone, name, None)
        if f is not None:  # timm 1.0's get_intermediate_layers returns a list where 0.9 gave a tuple
            f.forward = _unpack_list(f.forward)
    index = json.loads((ckpt / "model.safetensors.index.json").read_text())
    sd = {}
    for shard in sorted(set(index["weight_map"].values())):
        sd.update({k: v.float() for k, v in load_file(str(ckpt / shard)).items()})
    model.load_state_dict(sd, strict=True)

    def greedy_generate(input_ids, max_new_tokens, pixel_values=None, **_):
        ids = input_ids
        for _ in range(max_new_tokens):
            with torch.no_grad():
                logits = model(input_ids=ids, pixel_values=pixel_values).logits
            ids = torch.cat([ids, logits[:, -1].argmax(-1, keepdim=True)], dim=1)
        return ids

    model.generate = greedy_generate
    return model


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--upstream", type=Path, required=True, help="checkout of openvla/openvla")
    ap.add_argument("--checkpoint", type=Path, help="OpenVLA checkpoint (default: a fresh tiny one)")
    ap.add_argument("--export", type=Path, help="its export (default: exported here)")
    ap.add_argument("--wasd-bin", type=Path, help="wasd binary for the Rust half")
    ap.add_argument("--unnorm-key", default="libero_object_no_noops")
    ap.add_argument("--json", type=Path, help="write the numbers here")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    from PIL import Image
    from transformers import LlamaTokenizer

    from . import contract, tiny_checkpoint
    from .openvla import export

    work = Path(tempfile.mkdtemp(prefix="wasd-upstream-check."))
    ckpt = a.checkpoint or tiny_checkpoint.build(work / "tiny-openvla", seed=0)
    out = a.export or work / "export"
    if not (out / "manifest.json").exists():
        export(ckpt, out, unnorm_key=a.unnorm_key)
    manifest = json.loads((out / "manifest.json").read_text())
    mods = load_upstream(a.upstream)
    model = upstream_model(mods, ckpt)
    pre = json.loads((ckpt / "preprocessor_config.json").read_text())
    processor = mods["processing_prismatic"].PrismaticImageProcessor(
        **{k: v for k, v in pre.items() if k not in ("auto_map", "image_processor_type", "processor_class")})
    size = manifest["image"]["height"]
    image = np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)
    pil = Image.fromarray(image)
    pixel_values = torch.from_numpy(processor(pil)["pixel_values"])
    tok = LlamaTokenizer.from_pretrained(str(ckpt))
    prompt = f"In: What action should the robot take to {INSTRUCTION.lower()}?\nOut:"
    input_ids = torch.tensor([tok(prompt).input_ids])
    up_action = model.predict_action(input_ids, unnorm_key=a.unnorm_key, pixel_values=pixel_values)
    ids = input_ids
    if ids[0, -1] != manifest["prompt"]["append_token_id"]:
        ids = torch.cat([ids, torch.tensor([[manifest["prompt"]["append_token_id"]]])], dim=1)
    full = model.generate(ids, 7, pixel_values=pixel_values)
    up_tokens = full[0, -7:].tolist()
    with torch.no_grad():
        up_logits = model(input_ids=ids, pixel_values=pixel_values).logits[0].numpy()

    # the export through ONNX Runtime (the same image: normalized as the manifest says)
    im = manifest["image"]
    x = (image.astype(np.float32) * np.float32(im["rescale"]) - np.array(im["mean"], np.float32)) / np.array(im["std"], np.float32)
    vis = contract.ort_session(out / "vision_encoder.onnx").run(None, {"pixel_values": x.transpose(2, 0, 1)[None]})[0]
    emb_s = contract.ort_session(out / "embed_tokens.onnx")
    dec = contract.ort_session(out / "decoder_model_merged.onnx")
    d = manifest["decoder"]
    e = emb_s.run(None, {"input_ids": ids.numpy()})[0]
    embeds = np.concatenate([e[:, :1], vis, e[:, 1:]], axis=1)
    n = embeds.shape[1]
    feed = {"inputs_embeds": embeds, "attention_bias": contract.causal_bias(n, 0).numpy(),
            "position_ids": np.arange(n, dtype=np.int64)[None]}
    z = np.zeros((1, d["num_kv_heads"], 0, d["head_dim"]), np.float32)
    for name in contract.kv_names("past_key_values", d["num_layers"]):
        feed[name] = z
    ort_logits = dec.run(None, feed)[0][0]
    import timm
    import transformers

    result = {
        "toolchain": {"torch": torch.__version__, "transformers": transformers.__version__,
                      "timm": importlib.metadata.version("timm") + " (reported to upstream as " + timm.__version__ + ")"},
        "checkpoint": "tiny (wasd_export.tiny_checkpoint, seed 0)" if a.checkpoint is None else str(ckpt), "instruction": INSTRUCTION, "unnorm_key": a.unnorm_key,
        "upstream_tokens": up_tokens, "upstream_action": [float(v) for v in up_action],
        "prefill_logits_max_abs_ort_vs_upstream": float(np.max(np.abs(ort_logits - up_logits))),
        "prefill_logits_largest_abs_value": float(np.max(np.abs(up_logits))),
        "pixel_values_max_abs_manifest_vs_upstream_processor":
            float(np.max(np.abs(x.transpose(2, 0, 1) - pixel_values[0, :3].numpy()))),
    }
    exe = a.wasd_bin
    if exe is not None:
        pil.save(work / "image.png")
        (work / "ar.toml").write_text(f'name = "export"\n[target]\ndir = "{out}"\nunnorm_key = "{a.unnorm_key}"\n'
                                      '[world_bias]\nkind = "none"\n')
        r = subprocess.run([str(exe), "act", "--config", str(work / "ar.toml"), "--image", str(work / "image.png"),
                            "--instruction", INSTRUCTION, "--json"], capture_output=True, text=True, check=True)
        act = json.loads(r.stdout)
        result["wasd_tokens"] = act["tokens"]
        result["wasd_action"] = act["action"]
        result["tokens_equal"] = act["tokens"] == up_tokens
        result["action_max_abs_wasd_vs_upstream"] = float(np.max(np.abs(np.array(act["action"]) - up_action)))
    print(json.dumps(result, indent=2))
    if a.json:
        a.json.write_text(json.dumps(result, indent=2) + "\n")
    ok = result["prefill_logits_max_abs_ort_vs_upstream"] < 1e-4 and result.get("tokens_equal", True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
