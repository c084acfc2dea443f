"""The export stage: a target or a drafter written in the ONNX contract (docs/MODEL_CONTRACT.md)
with its manifest, its PyTorch reference cases (``reference.safetensors``) and an ONNX Runtime
parity check against them (``PARITY_TOL``), which a failing export raises on."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .. import codec
from ..onnx_contract import (
    FORMAT,
    MEAN,
    STD,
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
from ..models import DecoderWrapper, Drafter, EmbedWrapper, TinyDims, TinyVLA, causal_bias, prefill_and_greedy, spatial_align
from ..tiny_tokenizer import BOS, EOS, PROMPT_TEMPLATE, VOCAB_BASE, append_token_id, encode_prompt
from .common import ACTION_DIMS, PARITY_TOL
from .data import pixel_values, proprio_spec


def target_manifest(d: TinyDims, name: str, files: dict, out: Path, tok, norm_stats: dict, unnorm_key: str, rope_theta: float):
    m = {
        "format": FORMAT, "kind": "target", "name": name, "files": files,
        "image": {"height": d.image, "width": d.image, "channels": 3, "layout": "NCHW", "mean": MEAN, "std": STD,
                  "rescale": 1.0 / 255.0, "source_layout": "HWC uint8 RGB"},
        "patch_grid": [d.grid, d.grid], "num_image_tokens": d.num_patches, "hidden_size": d.hidden,
        "decoder": {"num_layers": d.layers, "num_attention_heads": d.heads, "num_kv_heads": d.kv_heads,
                    "head_dim": d.head_dim, "vocab_size": d.vocab, "max_positions": d.max_positions,
                    "attention": "bias", "hidden_states": True, "rope_theta": rope_theta},
        "prompt": {"template": PROMPT_TEMPLATE, "lowercase": True, "bos_token_id": BOS, "eos_token_id": EOS,
                   "append_token_id": append_token_id(tok), "layout": ["bos", "image", "text"]},
        "action": {"codec": "openvla_bins", "vocab_base": VOCAB_BASE, "bins": 256, "dims": ACTION_DIMS,
                   "token_range": [VOCAB_BASE - 256, VOCAB_BASE - 1], "norm_stats": {unnorm_key: norm_stats},
                   "default_unnorm_key": unnorm_key},
    }
    if "world_bias" in files:
        m["world_bias"] = {"apply": "add_to_image_features", "latent_shape": [d.vae_channels, d.vae_grid, d.vae_grid],
                           "latent_layout": "NCHW", "width": d.wab_width,
                           "spatial_align": {"mode": "bilinear", "align_corners": False,
                                             "from": [d.vae_grid, d.vae_grid], "to": [d.grid, d.grid]}}
    spec = proprio_spec(d)
    if spec is not None:  # "requires": a loader that does not feed the state refuses the model (contract 8)
        m["proprio"] = {"dim": d.proprio_dim, "name": spec["name"], "source": spec["source"]}
        m["requires"] = ["proprio"]
    m["tensors"] = {v: onnx_tensors(out / v) for v in files.values() if v.endswith(".onnx")}
    return m


def export_target(model: TinyVLA, use_wab: bool, out: Path, name: str, tok, norm_stats, unnorm_key, ref_image, ref_instruction, log,
                  ref_proprio=None):
    d = model.d
    out.mkdir(parents=True, exist_ok=True)
    tok.save(str(out / "tokenizer.json"))
    spec = contract(d)
    dec = DecoderWrapper(model.lm).eval()
    emb = EmbedWrapper(model.lm).eval()
    L = d.layers
    exports = target_exports(model, use_wab)
    files = {f.role: f.file for f in exports} | {"tokenizer": "tokenizer.json"}
    for f in exports:
        export(f.module, f.args, out / f.file, f.inputs, f.outputs, f.dynamic_axes)
    for v in files.values():
        if v.endswith(".onnx"):
            apply_contract(out / v, spec[v])

    # ---------------------------------------------------------------- references (PyTorch)
    R: dict[str, torch.Tensor] = {}
    ids = encode_prompt(tok, ref_instruction)
    pv = pixel_values(ref_image[None])
    R["image"] = torch.from_numpy(ref_image.copy())
    R["pixel_values"] = pv
    R["input_ids"] = torch.tensor([ids])
    pr = None
    if d.proprio_dim:
        if ref_proprio is None:
            raise ValueError(f"{name}: a proprio model's export needs the reference frame's robot state")
        pr = torch.as_tensor(np.asarray(ref_proprio, np.float32).reshape(1, d.proprio_dim))
        R["proprio"] = pr
    with torch.no_grad():
        R["image_features"] = model.vision(pv, pr)
        img = R["image_features"]
        if use_wab:
            R["vae.latent"] = model.wab.vae(pv)
            R["wab.world_tokens"] = model.wab.encoder(R["vae.latent"])
            R["wab.aligned_tokens"] = spatial_align(R["wab.world_tokens"], d.grid)
            R["world_bias"] = model.wab.head(R["wab.aligned_tokens"])
            img = img + R["world_bias"]
        te = emb(R["input_ids"])
        R["text_embeds"] = te
        pre = torch.cat([te[:, :1], img, te[:, 1:]], 1)
        P = pre.shape[1]
        R["prefill.inputs_embeds"], R["prefill.attention_bias"], R["prefill.position_ids"] = pre, causal_bias(P, 0), torch.arange(P)[None]
        o, toks, step_logits = prefill_and_greedy(model, pre, ACTION_DIMS)
        R["prefill.logits"], R["prefill.hidden_states"] = o[0], o[1]
        for i, n in enumerate(kv_names("present", L)):
            R[f"prefill.{n}"] = o[2 + i]
        present = list(o[2:])
        R["prefill.next_token"] = torch.tensor([toks[0]])
        R["ar.tokens"], R["ar.logits"] = torch.tensor(toks), torch.stack(step_logits)
        a_norm = codec.decode(np.array(toks), VOCAB_BASE)
        R["ar.actions_norm"] = torch.from_numpy(a_norm)
        R["ar.actions"] = torch.from_numpy(codec.unnormalize(a_norm, norm_stats["q01"], norm_stats["q99"], norm_stats["mask"]))
        chain = torch.tensor([toks[:4]])
        R["chain.input_ids"], R["chain.inputs_embeds"] = chain, emb(chain)
        R["chain.attention_bias"], R["chain.position_ids"] = causal_bias(4, P), torch.arange(P, P + 4)[None]
        oc = dec(R["chain.inputs_embeds"], R["chain.attention_bias"], R["chain.position_ids"], *present)
        R["chain.logits"], R["chain.hidden_states"] = oc[0], oc[1]
    R = {k: v.detach().clone().contiguous() for k, v in R.items()}

    # ---------------------------------------------------------------- ONNX Runtime parity
    N = {k: v.numpy() for k, v in R.items()}
    par = {}

    def md(key, a, b):
        par[f"max_abs.{key}"] = float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))

    vision_feed = {"pixel_values": N["pixel_values"]} | ({"proprio": N["proprio"]} if d.proprio_dim else {})
    md("image_features", ort_session(out / "vision_encoder.onnx").run(None, vision_feed)[0], N["image_features"])
    es = ort_session(out / "embed_tokens.onnx")
    md("text_embeds", es.run(None, {"input_ids": N["input_ids"]})[0], N["text_embeds"])
    if use_wab:
        md("world_bias", ort_session(out / "world_bias.onnx").run(None, {"pixel_values": N["pixel_values"]})[0], N["world_bias"])
        md("vae.latent", ort_session(out / "vae_encoder.onnx").run(None, {"pixel_values": N["pixel_values"]})[0], N["vae.latent"])
        md("wab.world_tokens", ort_session(out / "wab_encoder.onnx").run(None, {"latent": N["vae.latent"]})[0], N["wab.world_tokens"])
        md("wab_head.world_bias", ort_session(out / "wab_head.onnx").run(None, {"aligned_tokens": N["wab.aligned_tokens"]})[0], N["world_bias"])
    ds = ort_session(out / "decoder_model_merged.onnx")
    kvn = kv_names("past_key_values", L)
    emp = np.zeros((1, d.kv_heads, 0, d.head_dim), np.float32)
    o = ds.run(None, {"inputs_embeds": N["prefill.inputs_embeds"], "attention_bias": N["prefill.attention_bias"],
                      "position_ids": N["prefill.position_ids"], **{n: emp for n in kvn}})
    md("prefill.logits", o[0], N["prefill.logits"])
    md("prefill.hidden_states", o[1], N["prefill.hidden_states"])
    md("prefill.present", np.concatenate([x.ravel() for x in o[2:]]),
       np.concatenate([N[f"prefill.{n}"].ravel() for n in kv_names("present", L)]))
    oc = ds.run(None, {"inputs_embeds": N["chain.inputs_embeds"], "attention_bias": N["chain.attention_bias"],
                       "position_ids": N["chain.position_ids"], **dict(zip(kvn, o[2:]))})
    md("chain.logits", oc[0], N["chain.logits"])
    past, p, toks = o[2:], o[0].shape[1], [int(o[0][0, -1].argmax())]
    for _ in range(ACTION_DIMS - 1):
        e = es.run(None, {"input_ids": np.array([[toks[-1]]], np.int64)})[0]
        oo = ds.run(None, {"inputs_embeds": e, "attention_bias": np.zeros((1, 1, 1, p + 1), np.float32),
                           "position_ids": np.array([[p]], np.int64), **dict(zip(kvn, past))})
        past, p = oo[2:], p + 1
        toks.append(int(oo[0][0, -1].argmax()))
    par["ar_tokens_equal"] = toks == N["ar.tokens"].tolist()
    worst = max(v for k, v in par.items() if k.startswith("max_abs"))
    log(f"export {name}: parity worst max abs {worst:.2e}, ORT greedy == torch: {par['ar_tokens_equal']}")
    if worst > PARITY_TOL or not par["ar_tokens_equal"]:
        raise RuntimeError(f"{name}: ONNX Runtime parity failed: {par}")

    meta = {"format": "wasd-reference/1", "model": name, "instruction": ref_instruction,
            "prompt": PROMPT_TEMPLATE.format(instruction=ref_instruction.lower()), "unnorm_key": unnorm_key}
    save_safetensors(out / "reference.safetensors", N, meta)
    (out / "reference.json").write_text(json.dumps({
        "format": "wasd-reference/1", "file": "reference.safetensors", "metadata": meta, "prefill_len": P,
        "prompt_len": len(ids), "ar_tokens": toks, "parity": par, "parity_tolerance": PARITY_TOL,
        "tensors": {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in N.items()},
        "note": "subset of the fixtures/tiny reference keys (no tree / drafter cases); the drafter's "
                "references are in the drafter directory", "versions": versions()}, indent=2) + "\n")
    manifest = target_manifest(d, name, files, out, tok, norm_stats, unnorm_key,
                               float(model.lm.config.rope_parameters["rope_theta"]))
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return {"parity": par, "prefill": R, "ar_tokens": toks}


def export_drafter(drafter: Drafter, d: TinyDims, out: Path, name: str, target_name: str, target_ref: dict, tok, log,
                   window: int | None = None):
    out.mkdir(parents=True, exist_ok=True)
    spec = contract(d)["drafter/drafter.onnx"]
    t_d, p_d = 3, 5
    bt = {0: "batch", 1: "seq"}
    dummy = [torch.zeros(1, d.kv_heads, p_d, d.head_dim)] * 2
    export(drafter, [torch.zeros(1, t_d, d.hidden), torch.zeros(1, t_d, d.hidden), causal_bias(t_d, p_d),
                     torch.arange(p_d, p_d + t_d)[None]] + dummy, out / "drafter.onnx",
           ["inputs_embeds", "target_hidden", "attention_bias", "position_ids"] + kv_names("past_key_values", 1),
           ["logits", "hidden_states"] + kv_names("present", 1),
           {"inputs_embeds": bt, "target_hidden": bt, "attention_bias": {0: "batch", 2: "seq", 3: "total"},
            "position_ids": bt, "logits": bt, "hidden_states": bt,
            **{n: {0: "batch", 2: "past"} for n in kv_names("past_key_values", 1)},
            **{n: {0: "batch", 2: "total"} for n in kv_names("present", 1)}})
    apply_contract(out / "drafter.onnx", spec)
    R = target_ref["prefill"]
    R2: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        pre, hs = R["prefill.inputs_embeds"], R["prefill.hidden_states"]
        a1 = int(R["prefill.next_token"][0])
        e_a1 = R["chain.inputs_embeds"][:, :1]  # = embed_tokens([a1]) (chain starts with a1)
        dr_e = torch.cat([pre[:, 1:], e_a1], 1)
        if window is not None:  # the drafter's prefill: only the last `window` rows (contract 6.6)
            dr_e, hs = dr_e[:, -window:], hs[:, -window:]
        P = dr_e.shape[1]
        emp = torch.zeros(1, d.kv_heads, 0, d.head_dim)
        R2["drafter.prefill.inputs_embeds"], R2["drafter.prefill.target_hidden"] = dr_e, hs
        R2["drafter.prefill.attention_bias"], R2["drafter.prefill.position_ids"] = causal_bias(P, 0), torch.arange(P)[None]
        o = drafter(dr_e, hs, causal_bias(P, 0), torch.arange(P)[None], emp, emp)
        R2["drafter.prefill.logits"], R2["drafter.prefill.hidden_states"] = o[0], o[1]
        R2["drafter.prefill.present.0.key"], R2["drafter.prefill.present.0.value"] = o[2], o[3]
        drafts = [int(o[0][0, -1].argmax())]
        h_last, pk, pvv = o[1][:, -1:], o[2], o[3]
        embt = torch.from_numpy(np.asarray(target_ref["embed_table"]))
        for s in range(2):
            e1 = embt[drafts[-1]][None, None]
            b1, p1 = causal_bias(1, P + s), torch.tensor([[P + s]])
            if s == 0:
                R2["drafter.step.inputs_embeds"], R2["drafter.step.target_hidden"] = e1, h_last
                R2["drafter.step.attention_bias"], R2["drafter.step.position_ids"] = b1, p1
            o = drafter(e1, h_last, b1, p1, pk, pvv)
            if s == 0:
                R2["drafter.step.logits"], R2["drafter.step.hidden_states"] = o[0], o[1]
            drafts.append(int(o[0][0, -1].argmax()))
            h_last, pk, pvv = o[1][:, -1:], o[2], o[3]
        R2["drafter.draft_tokens"] = torch.tensor(drafts)
    N = {k: v.detach().clone().contiguous().numpy() for k, v in R2.items()}
    s = ort_session(out / "drafter.onnx")
    par = {}

    def run(prefix, k, v):
        return s.run(None, {"inputs_embeds": N[f"{prefix}.inputs_embeds"], "target_hidden": N[f"{prefix}.target_hidden"],
                            "attention_bias": N[f"{prefix}.attention_bias"], "position_ids": N[f"{prefix}.position_ids"],
                            "past_key_values.0.key": k, "past_key_values.0.value": v})

    emp = np.zeros((1, d.kv_heads, 0, d.head_dim), np.float32)
    od = run("drafter.prefill", emp, emp)
    par["max_abs.drafter.prefill.logits"] = float(np.abs(od[0] - N["drafter.prefill.logits"]).max())
    par["max_abs.drafter.prefill.hidden_states"] = float(np.abs(od[1] - N["drafter.prefill.hidden_states"]).max())
    os_ = run("drafter.step", od[2], od[3])
    par["max_abs.drafter.step.logits"] = float(np.abs(os_[0] - N["drafter.step.logits"]).max())
    par["max_abs.drafter.step.hidden_states"] = float(np.abs(os_[1] - N["drafter.step.hidden_states"]).max())
    worst = max(par.values())
    par["draft_tokens"] = drafts
    par["target_ar_tokens"] = target_ref["ar_tokens"]
    par["drafts_match_target"] = [int(a == b) for a, b in zip(drafts, target_ref["ar_tokens"][1:4])]
    log(f"export {name}: parity worst max abs {worst:.2e}; drafts {drafts} vs target {target_ref['ar_tokens'][1:4]}")
    if worst > PARITY_TOL:
        raise RuntimeError(f"{name}: ONNX Runtime parity failed: {par}")
    meta = {"format": "wasd-reference/1", "model": target_name, "drafter": name}
    if window is not None:
        meta["prompt_window"] = str(window)
    save_safetensors(out / "reference.safetensors", N, meta)
    (out / "reference.json").write_text(json.dumps({"format": "wasd-reference/1", "metadata": meta, "prefill_len": P,
                                                     "parity": par, "parity_tolerance": PARITY_TOL,
                                                     "note": "drafter cases on the target's reference prefill (target dir reference.safetensors)"},
                                                    indent=2) + "\n")
    manifest = {
        "format": FORMAT, "kind": "drafter", "name": name, "target": target_name, "style": "eagle",
        "files": {"drafter": "drafter.onnx"}, "vocab_size": d.vocab, "hidden_size": d.hidden,
        "decoder": {"num_layers": 1, "num_attention_heads": d.heads, "num_kv_heads": d.kv_heads, "head_dim": d.head_dim,
                    "vocab_size": d.vocab, "max_positions": d.max_positions, "attention": "bias", "hidden_states": True},
        "inputs_embeds_from": "target:embed_tokens",
        "tensors": {"drafter.onnx": onnx_tensors(out / "drafter.onnx")},
    }
    if window is not None:
        # "requires": a loader that does not implement the window refuses the drafter (contract 8)
        # instead of ignoring the key and prefilling the whole prompt
        manifest["prompt_window"] = window
        manifest["requires"] = ["prompt_window"]
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return par
