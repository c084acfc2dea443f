"""The tiny fixture's data and training: seeded synthetic scenes with two instructions and their
action tokens, a short teacher-forced training of the target (action CE + a next-frame latent
loss through the world bias) and the drafter's distillation from it (``export_fixtures.build``
runs both, then exports)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from . import codec
from .models import DecoderWrapper, Drafter, TinyDims, TinyVLA, causal_bias
from .onnx_contract import MEAN, STD
from .tiny_tokenizer import EOS, INSTRUCTIONS, VOCAB_BASE, encode_prompt

ACTION_DIMS = 7
N_TRAIN = 8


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
