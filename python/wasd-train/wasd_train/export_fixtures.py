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
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from . import codec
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
from .tiny_tokenizer import (
    BOS,
    EOS,
    INSTRUCTIONS,
    PROMPT_TEMPLATE,
    VOCAB_BASE,
    append_token_id,
    build_tokenizer,
    encode_prompt,
    prompt_for,
)

FORMAT = "wasd-model/1"
TARGET_NAME = "wasd-tiny-target"
DRAFTER_NAME = "wasd-tiny-drafter"
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]
ACTION_DIMS = 7
# Synthetic fixture statistics (LIBERO-shaped: 6 EEF deltas + gripper, gripper not un-normalized).
NORM_STATS = {
    "libero_object": {
        "q01": [-0.8839, -0.9286, -0.8768, -0.1871, -0.1500, -0.2946, 0.0],
        "q99": [0.9375, 0.8732, 0.9375, 0.1596, 0.2550, 0.3354, 1.0],
        "mask": [True, True, True, True, True, True, False],
    }
}
TREE_PARENTS = [-1, 0, 0, 1, 1, 2]
N_TRAIN = 8
TARGET_STEPS = 200
DRAFTER_STEPS = 150
PARITY_TOL = 1e-4


# ----------------------------------------------------------------------------- data


def make_image(rng: np.random.Generator, shift: int = 0) -> np.ndarray:
    """Seeded uint8 [64,64,3] 'scene': noisy table + 2 coloured blocks (shift moves block 1)."""
    img = (rng.integers(90, 140, size=(64, 64, 3))).astype(np.uint8)
    img[40:, :, :] = np.clip(img[40:, :, :].astype(int) + 40, 0, 255).astype(np.uint8)
    for k in range(2):
        y, x = rng.integers(4, 48, size=2)
        col = rng.integers(0, 256, size=3)
        dy = shift if k == 0 else 0
        y = int(min(max(y + dy, 0), 52))
        img[y : y + 12, x : x + 12, :] = col.astype(np.uint8)
    return img


def normalize(img_u8: np.ndarray) -> np.ndarray:
    """uint8 HWC -> float32 NCHW, (x/255 - mean)/std."""
    x = img_u8.astype(np.float32) / 255.0
    x = (x - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None]).astype(np.float32)


def make_dataset(seed: int):
    rng = np.random.default_rng(seed)
    examples = []
    for n in range(N_TRAIN):
        state = rng.bit_generator.state
        img = make_image(rng)
        rng.bit_generator.state = state
        nxt = make_image(rng, shift=4)  # same scene, block 1 moved: I_{t+1}
        a = rng.uniform(-0.7, 0.7, size=ACTION_DIMS)
        a[6] = 1.0 if rng.random() < 0.5 else -1.0  # gripper open / close (normalized)
        examples.append(
            {"image": img, "next_image": nxt, "instruction": INSTRUCTIONS[n], "actions_norm": a,
             "action_tokens": codec.encode(a, VOCAB_BASE)}
        )
    return examples


# ----------------------------------------------------------------------------- training


def batch_inputs(model: TinyVLA, tok, examples, with_actions: bool = True):
    """Right-padded teacher-forced batch: embeds, labels (-100 outside actions+EOS), lengths."""
    d = model.d
    seqs, labels, lens = [], [], []
    for ex in examples:
        ids = encode_prompt(tok, ex["instruction"])
        act = [int(t) for t in ex["action_tokens"]]
        full = ids + act
        n_prefill = len(ids) + d.num_patches
        lab = [-100] * (n_prefill - 1) + act + [EOS]
        seqs.append((ex, full))
        labels.append(lab)
        lens.append(len(lab))
    tmax = max(lens)
    embeds = []
    for ex, full in seqs:
        pv = torch.from_numpy(normalize(ex["image"]))
        ids = torch.tensor([full])
        e = model.prefill_embeds(pv, ids)
        e = F.pad(e, (0, 0, 0, tmax - e.shape[1]))
        embeds.append(e)
    lab = torch.full((len(examples), tmax), -100, dtype=torch.long)
    for i, l in enumerate(labels):
        lab[i, : len(l)] = torch.tensor(l)
    return torch.cat(embeds), lab, tmax


def empty_past(d: TinyDims, batch: int = 1):
    z = torch.zeros(batch, d.kv_heads, 0, d.head_dim)
    return [z] * (2 * d.layers)


def train_target(model: TinyVLA, tok, examples, steps: int, log):
    d = model.d
    dec = DecoderWrapper(model.lm)
    video_head = torch.nn.Linear(d.wab_width, d.vae_channels)  # g_eta, training only
    model.wab.vae.requires_grad_(False)  # frozen latent compressor
    params = [p for p in model.parameters() if p.requires_grad] + list(video_head.parameters())
    opt = torch.optim.AdamW(params, lr=3e-3, weight_decay=0.0)
    pv = torch.cat([torch.from_numpy(normalize(ex["image"])) for ex in examples])
    pv_next = torch.cat([torch.from_numpy(normalize(ex["next_image"])) for ex in examples])
    with torch.no_grad():
        z_next = model.wab.vae(pv_next).permute(0, 2, 3, 1)  # [B,Hz,Wz,C_vae]
    model.train()
    for step in range(steps):
        embeds, labels, t = batch_inputs(model, tok, examples)
        b = embeds.shape[0]
        pos = torch.arange(t)[None].expand(b, t)
        logits = dec(embeds, causal_bias(t, 0, b), pos, *empty_past(d, b))[0]
        # labels[:, i] is the target of position i (already shifted in batch_inputs).
        l_action = F.cross_entropy(logits.reshape(-1, d.vocab), labels.reshape(-1), ignore_index=-100)
        u = model.wab.encoder(model.wab.vae(pv))
        l_video = F.mse_loss(video_head(u), z_next)
        loss = l_action + 0.1 * l_video
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == steps - 1:
            log(f"target step {step:4d} action_ce {l_action.item():.4f} video {l_video.item():.4f}")
    model.eval()
    model.requires_grad_(False)


def target_full(model: TinyVLA, tok, ex):
    """Teacher-forced target pass over prefill + 7 actions (for drafter distillation)."""
    d = model.d
    ids = encode_prompt(tok, ex["instruction"]) + [int(t) for t in ex["action_tokens"]]
    e = model.prefill_embeds(torch.from_numpy(normalize(ex["image"])), torch.tensor([ids]))
    t = e.shape[1]
    out = DecoderWrapper(model.lm)(e, causal_bias(t, 0), torch.arange(t)[None], *empty_past(d))
    return e, out[0], out[1]


def train_drafter(drafter: Drafter, model: TinyVLA, tok, examples, steps: int, log):
    d = model.d
    with torch.no_grad():
        data = [target_full(model, tok, ex) for ex in examples]
    params = [p for p in drafter.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=3e-3, weight_decay=0.0)
    drafter.train()
    for step in range(steps):
        loss = 0.0
        for e, logits, hidden in data:
            t = e.shape[1] - 1
            # position t holds (emb of item t+1, target hidden t) and predicts the target at t+1.
            inp, th = e[:, 1:], hidden[:, :-1]
            emp = torch.zeros(1, d.kv_heads, 0, d.head_dim)
            q_logits = drafter(inp, th, causal_bias(t, 0), torch.arange(t)[None], emp, emp)[0]
            p_t = F.softmax(logits[:, 1:], dim=-1)
            kl = F.kl_div(F.log_softmax(q_logits, dim=-1), p_t, reduction="none").sum(-1)
            w = torch.ones(t)
            w[-(ACTION_DIMS + 1):] = 10.0  # emphasise the action positions
            loss = loss + (kl[0] * w).sum() / w.sum()
        loss = loss / len(data)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 50 == 0 or step == steps - 1:
            log(f"drafter step {step:4d} kl {loss.item():.4f}")
    drafter.eval()
    drafter.requires_grad_(False)


# ----------------------------------------------------------------------------- export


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


def build(out: Path, seed: int, log=print) -> dict:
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
    torch.manual_seed(seed)
    model = TinyVLA(d)
    train_target(model, tok, examples, TARGET_STEPS, log)
    torch.manual_seed(seed + 1)
    drafter = Drafter(d, model.lm)
    train_drafter(drafter, model, tok, examples, DRAFTER_STEPS, log)
    t_train = time.time() - t0

    # ------------------------------------------------------------------ ONNX export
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

    # ------------------------------------------------------------------ references (PyTorch)
    ref_ex = examples[0]
    instruction = ref_ex["instruction"]
    image = ref_ex["image"]
    pv = torch.from_numpy(normalize(image))
    ids = encode_prompt(tok, instruction)
    input_ids = torch.tensor([ids], dtype=torch.long)
    R: dict[str, torch.Tensor] = {}
    R["image"] = torch.from_numpy(image.copy())
    R["pixel_values"] = pv
    R["input_ids"] = input_ids
    with torch.no_grad():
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

        def run_dec(e, bias, pos, past):
            o = dec(e, bias, pos, *past)
            return o[0], o[1], list(o[2:])

        R["prefill.inputs_embeds"] = pre
        R["prefill.attention_bias"] = causal_bias(P, 0)
        R["prefill.position_ids"] = torch.arange(P)[None]
        lg, hs, present = run_dec(pre, R["prefill.attention_bias"], R["prefill.position_ids"], empty_past(d))
        R["prefill.logits"], R["prefill.hidden_states"] = lg, hs
        for i, n in enumerate(kv_names("present", L)):
            R[f"prefill.{n}"] = present[i]
        a1 = int(lg[0, -1].argmax())
        R["prefill.next_token"] = torch.tensor([a1])

        # Greedy AR: 1 prefill + 6 single-token steps.
        def greedy(pre_e, n_new):
            lg, _, past = run_dec(pre_e, causal_bias(pre_e.shape[1], 0), torch.arange(pre_e.shape[1])[None], empty_past(d))
            toks, step_logits = [int(lg[0, -1].argmax())], [lg[0, -1]]
            p = pre_e.shape[1]
            for _ in range(n_new - 1):
                e = emb(torch.tensor([[toks[-1]]]))
                lg, _, past = run_dec(e, causal_bias(1, p), torch.tensor([[p]]), past)
                p += 1
                toks.append(int(lg[0, -1].argmax()))
                step_logits.append(lg[0, -1])
            return toks, torch.stack(step_logits)

        ar, ar_logits = greedy(pre, ACTION_DIMS)
        R["ar.tokens"] = torch.tensor(ar)
        R["ar.logits"] = ar_logits
        a_norm = codec.decode(np.array(ar), VOCAB_BASE)
        st = NORM_STATS["libero_object"]
        R["ar.actions_norm"] = torch.from_numpy(a_norm)
        R["ar.actions"] = torch.from_numpy(codec.unnormalize(a_norm, st["q01"], st["q99"], st["mask"]))
        pre_nowab = torch.cat([text_emb[:, :1], R["image_features"], text_emb[:, 1:]], dim=1)
        R["ar_no_wab.tokens"] = torch.tensor(greedy(pre_nowab, ACTION_DIMS)[0])

        # Chain scoring: 4 new tokens (a1..a4) after the prefill cache.
        chain_ids = torch.tensor([ar[:4]])
        R["chain.input_ids"] = chain_ids
        R["chain.inputs_embeds"] = emb(chain_ids)
        R["chain.attention_bias"] = causal_bias(4, P)
        R["chain.position_ids"] = torch.arange(P, P + 4)[None]
        R["chain.logits"], R["chain.hidden_states"], _ = run_dec(
            R["chain.inputs_embeds"], R["chain.attention_bias"], R["chain.position_ids"], present)

        # Tree scoring: 6 nodes after the prefill cache, ancestor-or-self bias, depth positions.
        def alt(t, k):
            return int(min(max(t + k, VOCAB_BASE - 256), VOCAB_BASE - 1))

        tree_tokens = [ar[0], ar[1], alt(ar[1], 3), ar[2], alt(ar[2], -5), ar[2]]
        depth = tree_depths(TREE_PARENTS)
        R["tree.parents"] = torch.tensor(TREE_PARENTS)
        R["tree.input_ids"] = torch.tensor([tree_tokens])
        R["tree.inputs_embeds"] = emb(R["tree.input_ids"])
        R["tree.attention_bias"] = tree_bias(TREE_PARENTS, P)
        R["tree.position_ids"] = torch.tensor([[P + x for x in depth]])
        R["tree.logits"], R["tree.hidden_states"], _ = run_dec(
            R["tree.inputs_embeds"], R["tree.attention_bias"], R["tree.position_ids"], present)

        # Drafter: prefill over the target prefix (shifted embeds + a1), then 2 own steps.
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

    R = {k: v.detach().clone().contiguous() for k, v in R.items()}
    hf = check_hf(model, R)
    log("wrapper vs stock transformers LlamaForCausalLM (max abs):")
    for k, v in hf.items():
        log(f"  {k}: {v}")

    # ------------------------------------------------------------------ ONNX Runtime parity
    parity = check_parity(out, R, d)
    worst = max(v for k, v in parity.items() if k.startswith("max_abs"))
    log("parity (max abs, onnxruntime CPU vs PyTorch):")
    for k, v in parity.items():
        log(f"  {k}: {v}")
    if worst > PARITY_TOL:
        raise RuntimeError(f"ONNX Runtime parity {worst} > {PARITY_TOL}")

    # ------------------------------------------------------------------ write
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

    ref_json = {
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
    (out / "reference.json").write_text(json.dumps(ref_json, indent=2) + "\n")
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
