"""Build, train briefly and export the tiny seeded fixture models (see docs/MODEL_CONTRACT.md).

    python -m wasd_train.export_fixtures --out fixtures/tiny --seed 0

Writes tokenizer.json, the target ONNX files + manifest.json, drafter/drafter.onnx +
drafter/manifest.json, reference.safetensors + reference.json. Every reference output is checked
against ONNX Runtime (CPU) and the max abs differences are recorded in reference.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from . import codec
# the fixture's data and training (names kept importable from here)
from .fixture_training import (  # noqa: F401
    ACTION_DIMS,
    N_TRAIN,
    empty_past,
    make_dataset,
    normalize,
    train_drafter,
    train_target,
)
from .models import (
    DecoderWrapper,
    Drafter,
    EmbedWrapper,
    TinyDims,
    TinyVLA,
    causal_bias,
    spatial_align,
    tree_bias,
    tree_depths,
)
# the contract's helpers, imported here by the other exporters and the tests too
from .onnx_contract import (  # noqa: F401
    FORMAT,
    MEAN,
    STD,
    TargetFile,
    apply_contract,
    contract,
    export,
    kv_names,
    onnx_tensors,
    ort_session,
    save_safetensors,
    target_exports,
    versions,
)
from .tiny_tokenizer import (
    BOS,
    EOS,
    PROMPT_TEMPLATE,
    VOCAB_BASE,
    append_token_id,
    build_tokenizer,
    encode_prompt,
    prompt_for,
)

TARGET_NAME = "wasd-tiny-target"
DRAFTER_NAME = "wasd-tiny-drafter"
# Synthetic fixture statistics (LIBERO-shaped: 6 EEF deltas + gripper, gripper not un-normalized).
NORM_STATS = {
    "libero_object": {
        "q01": [-0.8839, -0.9286, -0.8768, -0.1871, -0.1500, -0.2946, 0.0],
        "q99": [0.9375, 0.8732, 0.9375, 0.1596, 0.2550, 0.3354, 1.0],
        "mask": [True, True, True, True, True, True, False],
    }
}
TREE_PARENTS = [-1, 0, 0, 1, 1, 2]
TARGET_STEPS = 200
DRAFTER_STEPS = 150
PARITY_TOL = 1e-4


def train_models(d: TinyDims, tok, examples, seed: int, log):
    """The fixture's target, then its drafter, trained briefly from the seed."""
    torch.manual_seed(seed)
    model = TinyVLA(d)
    train_target(model, tok, examples, TARGET_STEPS, log)
    torch.manual_seed(seed + 1)
    drafter = Drafter(d, model.lm)
    train_drafter(drafter, model, tok, examples, DRAFTER_STEPS, log)
    return model, drafter


def export_onnx(out: Path, model: TinyVLA, drafter: Drafter, d: TinyDims) -> None:
    """Every ONNX file of the fixture (the target's seven and the drafter's), then the contract's
    names and shapes stamped on each (``apply_contract``)."""
    dec = DecoderWrapper(model.lm).eval()
    emb = EmbedWrapper(model.lm).eval()
    L = d.layers
    pv_dummy = torch.zeros(1, 3, d.image, d.image)
    bt = {0: "batch", 1: "seq"}
    kv_in = {n: {0: "batch", 2: "past"} for n in kv_names("past_key_values", L)}
    kv_out = {n: {0: "batch", 2: "total"} for n in kv_names("present", L)}
    export(model.vision, [pv_dummy], out / "vision_encoder.onnx", ["pixel_values"], ["image_features"],
           {"pixel_values": {0: "batch"}, "image_features": {0: "batch"}})
    export(emb, [torch.zeros(1, 3, dtype=torch.long)], out / "embed_tokens.onnx", ["input_ids"], ["inputs_embeds"],
           {"input_ids": bt, "inputs_embeds": bt})
    t_d, p_d = 3, 5
    dummy_past = [torch.zeros(1, d.kv_heads, p_d, d.head_dim)] * (2 * L)
    export(dec, [torch.zeros(1, t_d, d.hidden), causal_bias(t_d, p_d), torch.arange(p_d, p_d + t_d)[None]] + dummy_past,
           out / "decoder_model_merged.onnx",
           ["inputs_embeds", "attention_bias", "position_ids"] + kv_names("past_key_values", L),
           ["logits", "hidden_states"] + kv_names("present", L),
           {"inputs_embeds": bt, "attention_bias": {0: "batch", 2: "seq", 3: "total"}, "position_ids": bt,
            "logits": bt, "hidden_states": bt, **kv_in, **kv_out})
    export(model.wab, [pv_dummy], out / "world_bias.onnx", ["pixel_values"], ["world_bias"],
           {"pixel_values": {0: "batch"}, "world_bias": {0: "batch"}})
    export(model.wab.vae, [pv_dummy], out / "vae_encoder.onnx", ["pixel_values"], ["latent"],
           {"pixel_values": {0: "batch"}, "latent": {0: "batch"}})
    export(model.wab.encoder, [torch.zeros(1, d.vae_channels, d.vae_grid, d.vae_grid)], out / "wab_encoder.onnx",
           ["latent"], ["world_tokens"], {"latent": {0: "batch"}, "world_tokens": {0: "batch"}})
    export(model.wab.head, [torch.zeros(1, d.num_patches, d.wab_width)], out / "wab_head.onnx",
           ["aligned_tokens"], ["world_bias"], {"aligned_tokens": {0: "batch"}, "world_bias": {0: "batch"}})
    dkv_in = {n: {0: "batch", 2: "past"} for n in kv_names("past_key_values", 1)}
    dkv_out = {n: {0: "batch", 2: "total"} for n in kv_names("present", 1)}
    export(drafter, [torch.zeros(1, t_d, d.hidden), torch.zeros(1, t_d, d.hidden), causal_bias(t_d, p_d),
                     torch.arange(p_d, p_d + t_d)[None]] + dummy_past[:2],
           out / "drafter" / "drafter.onnx",
           ["inputs_embeds", "target_hidden", "attention_bias", "position_ids"] + kv_names("past_key_values", 1),
           ["logits", "hidden_states"] + kv_names("present", 1),
           {"inputs_embeds": bt, "target_hidden": bt, "attention_bias": {0: "batch", 2: "seq", 3: "total"},
            "position_ids": bt, "logits": bt, "hidden_states": bt, **dkv_in, **dkv_out})

    for rel, spec in contract(d).items():
        apply_contract(out / rel, spec)


def run_dec(dec, e, bias, pos, past):
    """One decoder call: (logits, hidden states, the present key/values)."""
    o = dec(e, bias, pos, *past)
    return o[0], o[1], list(o[2:])


def greedy(dec, emb, d: TinyDims, pre_e, n_new):
    """Greedy AR after the prefill ``pre_e``: 1 prefill + ``n_new - 1`` single-token steps; the
    tokens and each step's last-row logits."""
    lg, _, past = run_dec(dec, pre_e, causal_bias(pre_e.shape[1], 0), torch.arange(pre_e.shape[1])[None], empty_past(d))
    toks, step_logits = [int(lg[0, -1].argmax())], [lg[0, -1]]
    p = pre_e.shape[1]
    for _ in range(n_new - 1):
        e = emb(torch.tensor([[toks[-1]]]))
        lg, _, past = run_dec(dec, e, causal_bias(1, p), torch.tensor([[p]]), past)
        p += 1
        toks.append(int(lg[0, -1].argmax()))
        step_logits.append(lg[0, -1])
    return toks, torch.stack(step_logits)


def alt(t, k):
    """An action token ``k`` bins away from ``t``, kept inside the action range (a tree's sibling)."""
    return int(min(max(t + k, VOCAB_BASE - 256), VOCAB_BASE - 1))


@torch.no_grad()
def prefill_references(R: dict, model: TinyVLA, dec, emb, d: TinyDims, image, ids) -> dict:
    """Into ``R``: the inputs, every world-bias stage, the text embeddings and the prefill (logits,
    hidden states, present key/values, next token). Returns what the later cases start from."""
    pv = torch.from_numpy(normalize(image))
    input_ids = torch.tensor([ids], dtype=torch.long)
    R["image"] = torch.from_numpy(image.copy())
    R["pixel_values"] = pv
    R["input_ids"] = input_ids
    R["image_features"] = model.vision(pv)
    R["vae.latent"] = model.wab.vae(pv)
    R["wab.world_tokens"] = model.wab.encoder(R["vae.latent"])
    R["wab.aligned_tokens"] = spatial_align(R["wab.world_tokens"], d.grid)
    R["world_bias"] = model.wab.head(R["wab.aligned_tokens"])
    assert torch.equal(R["world_bias"], model.wab(pv))
    text_emb = emb(input_ids)
    R["text_embeds"] = text_emb
    pre = torch.cat([text_emb[:, :1], R["image_features"] + R["world_bias"], text_emb[:, 1:]], dim=1)
    assert torch.allclose(pre, model.prefill_embeds(pv, input_ids), atol=0, rtol=0)
    P = pre.shape[1]
    R["prefill.inputs_embeds"] = pre
    R["prefill.attention_bias"] = causal_bias(P, 0)
    R["prefill.position_ids"] = torch.arange(P)[None]
    lg, hs, present = run_dec(dec, pre, R["prefill.attention_bias"], R["prefill.position_ids"], empty_past(d))
    R["prefill.logits"], R["prefill.hidden_states"] = lg, hs
    for i, n in enumerate(kv_names("present", d.layers)):
        R[f"prefill.{n}"] = present[i]
    a1 = int(lg[0, -1].argmax())
    R["prefill.next_token"] = torch.tensor([a1])
    return {"pre": pre, "P": P, "hs": hs, "present": present, "a1": a1, "text_emb": text_emb}


@torch.no_grad()
def decoding_references(R: dict, dec, emb, d: TinyDims, ctx: dict) -> dict:
    """Into ``R``: greedy AR (with and without the world bias, decoded and un-normalized), chain
    scoring of a1..a4 and tree scoring of ``TREE_PARENTS`` after the prefill cache. Returns the AR
    tokens and the tree's tokens and depths."""
    pre, P, present, text_emb = ctx["pre"], ctx["P"], ctx["present"], ctx["text_emb"]
    # Greedy AR: 1 prefill + 6 single-token steps.
    ar, ar_logits = greedy(dec, emb, d, pre, ACTION_DIMS)
    R["ar.tokens"] = torch.tensor(ar)
    R["ar.logits"] = ar_logits
    a_norm = codec.decode(np.array(ar), VOCAB_BASE)
    st = NORM_STATS["libero_object"]
    R["ar.actions_norm"] = torch.from_numpy(a_norm)
    R["ar.actions"] = torch.from_numpy(codec.unnormalize(a_norm, st["q01"], st["q99"], st["mask"]))
    pre_nowab = torch.cat([text_emb[:, :1], R["image_features"], text_emb[:, 1:]], dim=1)
    R["ar_no_wab.tokens"] = torch.tensor(greedy(dec, emb, d, pre_nowab, ACTION_DIMS)[0])

    # Chain scoring: 4 new tokens (a1..a4) after the prefill cache.
    chain_ids = torch.tensor([ar[:4]])
    R["chain.input_ids"] = chain_ids
    R["chain.inputs_embeds"] = emb(chain_ids)
    R["chain.attention_bias"] = causal_bias(4, P)
    R["chain.position_ids"] = torch.arange(P, P + 4)[None]
    R["chain.logits"], R["chain.hidden_states"], _ = run_dec(
        dec, R["chain.inputs_embeds"], R["chain.attention_bias"], R["chain.position_ids"], present)

    # Tree scoring: 6 nodes after the prefill cache, ancestor-or-self bias, depth positions.
    tree_tokens = [ar[0], ar[1], alt(ar[1], 3), ar[2], alt(ar[2], -5), ar[2]]
    depth = tree_depths(TREE_PARENTS)
    R["tree.parents"] = torch.tensor(TREE_PARENTS)
    R["tree.input_ids"] = torch.tensor([tree_tokens])
    R["tree.inputs_embeds"] = emb(R["tree.input_ids"])
    R["tree.attention_bias"] = tree_bias(TREE_PARENTS, P)
    R["tree.position_ids"] = torch.tensor([[P + x for x in depth]])
    R["tree.logits"], R["tree.hidden_states"], _ = run_dec(
        dec, R["tree.inputs_embeds"], R["tree.attention_bias"], R["tree.position_ids"], present)
    return {"ar": ar, "tree_tokens": tree_tokens, "depth": depth}


@torch.no_grad()
def drafter_references(R: dict, drafter: Drafter, emb, d: TinyDims, ctx: dict) -> list[int]:
    """Into ``R``: the drafter's prefill over the target prefix (shifted embeds + a1), then 2 own
    steps. Returns its 3 draft tokens."""
    pre, P, hs, a1 = ctx["pre"], ctx["P"], ctx["hs"], ctx["a1"]
    dr_e = torch.cat([pre[:, 1:], emb(torch.tensor([[a1]]))], dim=1)
    emp = torch.zeros(1, d.kv_heads, 0, d.head_dim)
    R["drafter.prefill.inputs_embeds"] = dr_e
    R["drafter.prefill.target_hidden"] = hs
    R["drafter.prefill.attention_bias"] = causal_bias(P, 0)
    R["drafter.prefill.position_ids"] = torch.arange(P)[None]
    o = drafter(dr_e, hs, R["drafter.prefill.attention_bias"], R["drafter.prefill.position_ids"], emp, emp)
    R["drafter.prefill.logits"], R["drafter.prefill.hidden_states"] = o[0], o[1]
    R["drafter.prefill.present.0.key"], R["drafter.prefill.present.0.value"] = o[2], o[3]
    drafts = [int(o[0][0, -1].argmax())]
    h_last, pk, pvv = o[1][:, -1:], o[2], o[3]
    for s in range(2):
        e1 = emb(torch.tensor([[drafts[-1]]]))
        bias1, pos1 = causal_bias(1, P + s), torch.tensor([[P + s]])
        if s == 0:
            R["drafter.step.inputs_embeds"], R["drafter.step.target_hidden"] = e1, h_last
            R["drafter.step.attention_bias"], R["drafter.step.position_ids"] = bias1, pos1
        o = drafter(e1, h_last, bias1, pos1, pk, pvv)
        if s == 0:
            R["drafter.step.logits"], R["drafter.step.hidden_states"] = o[0], o[1]
        drafts.append(int(o[0][0, -1].argmax()))
        h_last, pk, pvv = o[1][:, -1:], o[2], o[3]
    R["drafter.draft_tokens"] = torch.tensor(drafts)
    return drafts


def checked_parity(out: Path, model: TinyVLA, R: dict, d: TinyDims, log) -> tuple[dict, dict]:
    """The wrapper against stock transformers, then every reference case in ONNX Runtime, both
    logged; raises when ONNX Runtime is off by more than ``PARITY_TOL``."""
    hf = check_hf(model, R)
    log("wrapper vs stock transformers LlamaForCausalLM (max abs):")
    for k, v in hf.items():
        log(f"  {k}: {v}")
    parity = check_parity(out, R, d)
    worst = max(v for k, v in parity.items() if k.startswith("max_abs"))
    log("parity (max abs, onnxruntime CPU vs PyTorch):")
    for k, v in parity.items():
        log(f"  {k}: {v}")
    if worst > PARITY_TOL:
        raise RuntimeError(f"ONNX Runtime parity {worst} > {PARITY_TOL}")
    return hf, parity


def write_manifests(out: Path, model: TinyVLA, d: TinyDims, app_id: int) -> None:
    """The target's ``manifest.json`` and the drafter's ``drafter/manifest.json``."""
    files = {
        "vision_encoder": "vision_encoder.onnx",
        "embed_tokens": "embed_tokens.onnx",
        "decoder": "decoder_model_merged.onnx",
        "world_bias": "world_bias.onnx",
        "vae_encoder": "vae_encoder.onnx",
        "wab_encoder": "wab_encoder.onnx",
        "wab_head": "wab_head.onnx",
        "tokenizer": "tokenizer.json",
    }
    manifest = {
        "format": FORMAT,
        "kind": "target",
        "name": TARGET_NAME,
        "files": files,
        "image": {"height": d.image, "width": d.image, "channels": 3, "layout": "NCHW", "mean": MEAN, "std": STD,
                  "rescale": 1.0 / 255.0, "source_layout": "HWC uint8 RGB"},
        "patch_grid": [d.grid, d.grid],
        "num_image_tokens": d.num_patches,
        "hidden_size": d.hidden,
        "decoder": {"num_layers": d.layers, "num_attention_heads": d.heads, "num_kv_heads": d.kv_heads,
                    "head_dim": d.head_dim, "vocab_size": d.vocab, "max_positions": d.max_positions,
                    "attention": "bias", "hidden_states": True, "rope_theta": float(model.lm.config.rope_parameters["rope_theta"])},
        "prompt": {"template": PROMPT_TEMPLATE, "lowercase": True, "bos_token_id": BOS, "eos_token_id": EOS,
                   "append_token_id": app_id, "layout": ["bos", "image", "text"]},
        "action": {"codec": "openvla_bins", "vocab_base": VOCAB_BASE, "bins": 256, "dims": ACTION_DIMS,
                   "token_range": [VOCAB_BASE - 256, VOCAB_BASE - 1], "norm_stats": NORM_STATS,
                   "default_unnorm_key": "libero_object"},
        "world_bias": {"apply": "add_to_image_features", "latent_shape": [d.vae_channels, d.vae_grid, d.vae_grid],
                       "latent_layout": "NCHW", "width": d.wab_width,
                       "spatial_align": {"mode": "bilinear", "align_corners": False,
                                         "from": [d.vae_grid, d.vae_grid], "to": [d.grid, d.grid]}},
        "tensors": {k: onnx_tensors(out / v) for k, v in files.items() if v.endswith(".onnx")},
    }
    manifest["tensors"] = {files[k]: v for k, v in manifest["tensors"].items()}
    drafter_manifest = {
        "format": FORMAT,
        "kind": "drafter",
        "name": DRAFTER_NAME,
        "target": TARGET_NAME,
        "style": "eagle",
        "files": {"drafter": "drafter.onnx"},
        "vocab_size": d.vocab,
        "hidden_size": d.hidden,
        "decoder": {"num_layers": 1, "num_attention_heads": d.heads, "num_kv_heads": d.kv_heads, "head_dim": d.head_dim,
                    "vocab_size": d.vocab, "max_positions": d.max_positions, "attention": "bias", "hidden_states": True},
        "inputs_embeds_from": "target:embed_tokens",
        "tensors": {"drafter.onnx": onnx_tensors(out / "drafter" / "drafter.onnx")},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    (out / "drafter" / "manifest.json").write_text(json.dumps(drafter_manifest, indent=2) + "\n")


def reference_record(R: dict, meta: dict, P: int, ids, dec_out: dict, drafts, ref_ex, parity, hf) -> dict:
    """``reference.json``: the metadata, the cases' tokens, the parity numbers and every tensor's
    dtype and shape."""
    ar, tree_tokens, depth = dec_out["ar"], dec_out["tree_tokens"], dec_out["depth"]
    return {
        "format": "wasd-reference/1",
        "file": "reference.safetensors",
        "metadata": meta,
        "prefill_len": P,
        "prompt_len": len(ids),
        "tree": {"parents": TREE_PARENTS, "depths": depth, "tokens": tree_tokens,
                 "bias": "ancestor-or-self 0, else finfo(float32).min; all past columns 0",
                 "position_ids": "prefill_len + depth"},
        "ar_tokens": ar,
        "ar_no_wab_tokens": R["ar_no_wab.tokens"].tolist(),
        "drafter_draft_tokens": drafts,
        "drafter_matches_ar": [int(a == b) for a, b in zip(drafts, ar[1:4])],
        "train_labels_ref": [int(t) for t in ref_ex["action_tokens"]],
        "parity": parity,
        "wrapper_vs_transformers": hf,
        "parity_tolerance": PARITY_TOL,
        "tensors": {k: {"dtype": str(v.dtype).replace("torch.", ""), "shape": list(v.shape)} for k, v in R.items()},
        "descriptions": DESCRIPTIONS,
        "versions": versions(),
    }


def build(out: Path, seed: int, log=print) -> dict:
    """The whole fixture from the seed: train, export, compute the reference cases, check them in
    ONNX Runtime, write the manifests, ``reference.safetensors`` and ``reference.json``."""
    t0 = time.time()
    torch.manual_seed(seed)
    np.random.seed(seed)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    out.mkdir(parents=True, exist_ok=True)
    d = TinyDims()

    tok = build_tokenizer()
    tok.save(str(out / "tokenizer.json"))
    app_id = append_token_id(tok)

    examples = make_dataset(seed)
    model, drafter = train_models(d, tok, examples, seed, log)
    t_train = time.time() - t0
    export_onnx(out, model, drafter, d)

    # the reference cases (PyTorch), on the first training example
    ref_ex = examples[0]
    instruction = ref_ex["instruction"]
    ids = encode_prompt(tok, instruction)
    dec = DecoderWrapper(model.lm).eval()
    emb = EmbedWrapper(model.lm).eval()
    R: dict[str, torch.Tensor] = {}
    ctx = prefill_references(R, model, dec, emb, d, ref_ex["image"], ids)
    dec_out = decoding_references(R, dec, emb, d, ctx)
    drafts = drafter_references(R, drafter, emb, d, ctx)
    R = {k: v.detach().clone().contiguous() for k, v in R.items()}
    hf, parity = checked_parity(out, model, R, d, log)

    meta = {
        "format": "wasd-reference/1",
        "model": TARGET_NAME,
        "drafter": DRAFTER_NAME,
        "seed": str(seed),
        "instruction": instruction,
        "prompt": prompt_for(instruction),
        "tree_parents": json.dumps(TREE_PARENTS),
        "unnorm_key": "libero_object",
    }
    save_safetensors(out / "reference.safetensors", {k: v.numpy() for k, v in R.items()}, meta)
    write_manifests(out, model, d, app_id)
    ref_json = reference_record(R, meta, ctx["P"], ids, dec_out, drafts, ref_ex, parity, hf)
    (out / "reference.json").write_text(json.dumps(ref_json, indent=2) + "\n")
    ar = dec_out["ar"]
    log(f"AR tokens {ar} (labels {ref_ex['action_tokens'].tolist()}), no-WAB {R['ar_no_wab.tokens'].tolist()}, drafts {drafts}")
    log(f"training {t_train:.1f} s; done in {time.time() - t0:.1f} s")
    return ref_json


DESCRIPTIONS = {
    "image": "uint8 [64,64,3] HWC RGB input image (seeded)",
    "pixel_values": "float32 [1,3,64,64] = (image/255 - mean)/std, NCHW",
    "input_ids": "int64 [1,T_text] BOS + prompt tokens + append_token_id",
    "image_features": "vision_encoder output (no world bias)",
    "text_embeds": "embed_tokens(input_ids)",
    "vae.latent": "vae_encoder output [1,C_vae,Hz,Wz]",
    "wab.world_tokens": "wab_encoder output [1,Hz,Wz,C]",
    "wab.aligned_tokens": "SpatialAlign(world_tokens) [1,64,C] (computed on the host in the split form)",
    "world_bias": "world_bias.onnx output = wab_head(aligned_tokens)",
    "prefill.*": "decoder on [emb(BOS); image_features + world_bias; emb(input_ids[1:])] with an empty cache",
    "prefill.next_token": "argmax of prefill.logits[0,-1] (first action token)",
    "ar.*": "greedy AR decode of 7 tokens (1 prefill + 6 single-token steps); ar.logits[k] = logits that chose token k",
    "ar_no_wab.tokens": "the same greedy decode without the world bias",
    "chain.*": "4 tokens (ar.tokens[0..4]) scored after the prefill cache (present from prefill.*), causal bias",
    "tree.*": "6-node tree after the prefill cache; parents in tree.parents",
    "drafter.prefill.*": "drafter over the prefix: inputs_embeds[t] = prefill.inputs_embeds[t+1] (last = emb(prefill.next_token)), target_hidden = prefill.hidden_states",
    "drafter.step.*": "one drafter step: emb(draft_tokens[0]) + drafter hidden of the last prefill position, at position prefill_len, on the drafter.prefill.present cache",
    "drafter.draft_tokens": "greedy drafts: argmax of drafter.prefill.logits[0,-1], then 2 own steps",
}


def check_hf(model: TinyVLA, R: dict) -> dict:
    """The export wrapper against the stock ``LlamaForCausalLM.forward`` (DynamicCache, its own
    causal mask; and a custom 4-D float mask for the tree)."""
    from transformers import DynamicCache

    res = {}
    lm = model.lm
    with torch.no_grad():
        o = lm(inputs_embeds=R["prefill.inputs_embeds"], use_cache=True, output_hidden_states=True)
        res["prefill.logits"] = float((o.logits - R["prefill.logits"]).abs().max())
        res["prefill.hidden_states"] = float((o.hidden_states[-1] - R["prefill.hidden_states"]).abs().max())
        cache = o.cache
        oc = lm(inputs_embeds=R["chain.inputs_embeds"], cache=cache, use_cache=True)
        res["chain.logits"] = float((oc.logits - R["chain.logits"]).abs().max())
        try:
            cache2 = DynamicCache(config=lm.config)
            for i in range(lm.config.num_hidden_layers):
                cache2.update(R[f"prefill.present.{i}.key"], R[f"prefill.present.{i}.value"], i)
            ot = lm(inputs_embeds=R["tree.inputs_embeds"], attention_mask=R["tree.attention_bias"],
                    position_ids=R["tree.position_ids"], cache=cache2, use_cache=True)
            res["tree.logits_custom_4d_mask"] = float((ot.logits - R["tree.logits"]).abs().max())
        except Exception as exc:  # noqa: BLE001 - recorded, not fatal
            res["tree.logits_custom_4d_mask"] = f"not supported: {type(exc).__name__}: {exc}"[:300]
    return res


def check_parity(out: Path, R: dict, d: TinyDims) -> dict:
    """Re-run every reference case in ONNX Runtime (CPU, 1 thread); returns max abs diffs."""
    np_ = {k: v.numpy() for k, v in R.items()}
    res = {}

    def md(name, a, b):
        res[f"max_abs.{name}"] = float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))

    s = ort_session(out / "vision_encoder.onnx")
    md("image_features", s.run(None, {"pixel_values": np_["pixel_values"]})[0], np_["image_features"])
    s = ort_session(out / "world_bias.onnx")
    md("world_bias", s.run(None, {"pixel_values": np_["pixel_values"]})[0], np_["world_bias"])
    s = ort_session(out / "vae_encoder.onnx")
    md("vae.latent", s.run(None, {"pixel_values": np_["pixel_values"]})[0], np_["vae.latent"])
    s = ort_session(out / "wab_encoder.onnx")
    md("wab.world_tokens", s.run(None, {"latent": np_["vae.latent"]})[0], np_["wab.world_tokens"])
    s = ort_session(out / "wab_head.onnx")
    md("wab_head.world_bias", s.run(None, {"aligned_tokens": np_["wab.aligned_tokens"]})[0], np_["world_bias"])
    s = ort_session(out / "embed_tokens.onnx")
    md("text_embeds", s.run(None, {"input_ids": np_["input_ids"]})[0], np_["text_embeds"])

    dec = ort_session(out / "decoder_model_merged.onnx")
    kvn = kv_names("past_key_values", d.layers)
    emp = np.zeros((1, d.kv_heads, 0, d.head_dim), np.float32)

    def run_dec(prefix, past):
        feeds = {"inputs_embeds": np_[f"{prefix}.inputs_embeds"], "attention_bias": np_[f"{prefix}.attention_bias"],
                 "position_ids": np_[f"{prefix}.position_ids"]}
        feeds.update(dict(zip(kvn, past)))
        return dec.run(None, feeds)

    o = run_dec("prefill", [emp] * len(kvn))
    md("prefill.logits", o[0], np_["prefill.logits"])
    md("prefill.hidden_states", o[1], np_["prefill.hidden_states"])
    md("prefill.present", np.concatenate([x.ravel() for x in o[2:]]),
       np.concatenate([np_[f"prefill.{n}"].ravel() for n in kv_names("present", d.layers)]))
    past = o[2:]
    for case in ("chain", "tree"):
        oc = run_dec(case, past)
        md(f"{case}.logits", oc[0], np_[f"{case}.logits"])
        md(f"{case}.hidden_states", oc[1], np_[f"{case}.hidden_states"])
    # Tree path 0 -> 1 -> 3 carries the same tokens as chain positions 0..2.
    res["tree_path_vs_chain.max_abs"] = float(np.max(np.abs(np_["tree.logits"][0, [0, 1, 3]] - np_["chain.logits"][0, :3])))

    # Greedy AR in ONNX Runtime, token for token.
    emb = ort_session(out / "embed_tokens.onnx")
    toks = [int(o[0][0, -1].argmax())]
    p = o[0].shape[1]
    for _ in range(ACTION_DIMS - 1):
        e = emb.run(None, {"input_ids": np.array([[toks[-1]]], np.int64)})[0]
        feeds = {"inputs_embeds": e, "attention_bias": np.zeros((1, 1, 1, p + 1), np.float32),
                 "position_ids": np.array([[p]], np.int64)}
        feeds.update(dict(zip(kvn, past)))
        oo = dec.run(None, feeds)
        past = oo[2:]
        p += 1
        toks.append(int(oo[0][0, -1].argmax()))
    res["ar_tokens_equal"] = toks == np_["ar.tokens"].tolist()
    if not res["ar_tokens_equal"]:
        raise RuntimeError(f"ORT greedy {toks} != torch {np_['ar.tokens'].tolist()}")

    dr = ort_session(out / "drafter" / "drafter.onnx")

    def run_dr(prefix, pk, pv):
        return dr.run(None, {"inputs_embeds": np_[f"{prefix}.inputs_embeds"], "target_hidden": np_[f"{prefix}.target_hidden"],
                             "attention_bias": np_[f"{prefix}.attention_bias"], "position_ids": np_[f"{prefix}.position_ids"],
                             "past_key_values.0.key": pk, "past_key_values.0.value": pv})

    od = run_dr("drafter.prefill", emp, emp)
    md("drafter.prefill.logits", od[0], np_["drafter.prefill.logits"])
    md("drafter.prefill.hidden_states", od[1], np_["drafter.prefill.hidden_states"])
    os_ = run_dr("drafter.step", od[2], od[3])
    md("drafter.step.logits", os_[0], np_["drafter.step.logits"])
    md("drafter.step.hidden_states", os_[1], np_["drafter.step.hidden_states"])
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("fixtures/tiny"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    build(args.out, args.seed)


if __name__ == "__main__":
    main()
