"""Train every model of the WA-SpecDec experiment from LIBERO demonstrations and export them.

    python -m wasd_train.pipeline --demos data/libero/libero_object --out models/libero_object \
        --budget-minutes 180 --seed 0

Stages (each gets a share of ``--budget-minutes`` and stops on time, see ``SHARES``):

1. ``vae``               small conv VAE on the training frames (latent [C_vae, S/8, S/8]), then frozen;
2. ``ar_target``         OpenVLA-shaped VLA: patch encoder + GELU projector + transformers Llama
                         decoder, 7 action tokens per step (OpenVLA 256-bin codec), token CE;
3. ``wa_target``         base (= the AR target) frozen; WAB (frozen VAE -> phi_tok -> 4-layer
                         VideoEncoder -> SpatialAlign -> f_bias) + LoRA (peft) on the Llama +
                         training-only next-frame latent head; ``L_action + 0.1 * L_video``;
   ``wa_novideo_target`` the same without the video loss (ablation);
4. ``drafter_ar``, ``drafter_wa``  EAGLE-style drafters distilled by KL from each frozen target;
5. export of every model in the ONNX contract (docs/MODEL_CONTRACT.md) with an ONNX Runtime parity
   check, plus ``training_config.json`` (arguments, dims, data hash) and ``training_log.json``
   (losses, held-out metrics, parity) in each model directory.

``--ar-target-from DIR`` takes stage 2's AR target from an earlier export as is (e.g. a
closed-loop-tested one from ``results/``): it is evaluated on these demos and exported again, and
the other stages share the whole budget and build the WA arms and drafters on it.
``--targets-from DIR`` takes every target of an earlier run (``DIR/ar_target``, ``DIR/wa_target``)
as is and trains only stage 4, the drafters, with the whole budget (e.g. a set whose drafter got
too few steps because the cores were shared); the targets are exported again into ``--out``
(checked byte-identical) and ``DIR/wa_novideo_target`` is copied, so ``--out`` is a whole set.

Actions: the demos store the env convention (gripper -1 open / +1 close). The pipeline converts
the gripper to OpenVLA's dataset convention ``g = (1 - g_env) / 2`` (1 = open, 0 = close), computes
q01/q99 over the training actions (norm_stats key = the suite name) with the gripper masked
(not normalized), and tokenizes with ``openvla_bins``. Decoding + un-normalizing + LIBERO's
post-processing (``2g - 1``, binarize, sign flip; ``libero_gripper`` in the Rust codec) gives the
env action back; the round trip is measured on the data and logged (``action_roundtrip``).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import codec
from .export_fixtures import (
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
from .models import (
    DecoderWrapper,
    Drafter,
    EmbedWrapper,
    TinyDims,
    TinyVLA,
    WabEncoder,
    causal_bias,
    prefill_and_greedy,
    spatial_align,
)
from .tiny_tokenizer import BOS, EOS, PROMPT_TEMPLATE, VOCAB_BASE, append_token_id, build_tokenizer, encode_prompt
from .warm_start import (WarmStartError, check_dims, load_target_weights, load_widened_weights, manifest_norm_stats,
                         saved_dims, widen_factor)

ACTION_DIMS = 7
# OpenVLA also trains the EOS after the 7 action tokens. The runtime decodes exactly 7 tokens and
# never needs it, and with short budgets EOS (1/8 of all labels, the most frequent class) is an
# attractor for greedy decoding, so it is off by default (--eos-loss turns it on).
EOS_LOSS = False
# HL-Gauss soft labels: each action token's target is a Gaussian (sigma in bins) over the
# neighbouring action bins instead of a one-hot, so predicting bin 127 for a label of 128 costs
# little and the 256-way CE learns the bins' order (Farebrother et al. 2024, "Stop Regressing").
# 0 = plain one-hot CE. Set from --label-sigma-bins.
LABEL_SIGMA_BINS = 2.0
LAMBDA_VIDEO = 0.1
PARITY_TOL = 1e-4
STAGES = ["vae", "ar_target", "wa_target", "wa_novideo_target", "drafter_ar", "drafter_wa"]
# Share of the budget per training stage; the remaining 0.04 is kept for loading the demos. The
# AR target gets the most: every other model starts from it or imitates it, and it is the one
# whose closed-loop success everything else is measured against. The two WA arms get the same
# share, so the video-loss ablation is compute-matched.
SHARES = {"vae": 0.05, "ar_target": 0.52, "wa_target": 0.13, "wa_novideo_target": 0.13,
          "drafter_ar": 0.065, "drafter_wa": 0.065}
# Within a stage, training stops at this fraction of its share; the rest pays for its held-out
# evaluation and export (and, for the drafters, the target-output cache is capped at
# DRAFTER_CACHE_FRACTION). Time a stage leaves unused goes to the next one (``stage_seconds``).
TRAIN_FRACTION = 0.85
DRAFTER_CACHE_FRACTION = 0.35


# ============================================================================ data


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def update_content_hash(h, name: str, array: np.ndarray) -> None:
    """Feed one array to a content digest: its name, dtype and shape, then its bytes (C order)."""
    a = np.ascontiguousarray(array)
    h.update(f"{name}|{a.dtype.str}|{a.shape}\n".encode())
    h.update(a.tobytes())


def expand_demo_paths(paths) -> list[Path]:
    out = []
    for p in paths:
        p = Path(p)
        out += sorted(p.rglob("*.hdf5")) if p.is_dir() else [p]
    return sorted(set(out), key=lambda q: str(q))


def resize_box(frames: np.ndarray, size: int) -> np.ndarray:
    """[T,S,S,3] uint8 -> [T,size,size,3] by integer box (area) averaging (S % size == 0)."""
    s = frames.shape[1]
    if s == size:
        return frames
    if s % size:
        raise ValueError(f"frame size {s} is not a multiple of the model image size {size}")
    f = s // size
    x = frames.reshape(frames.shape[0], size, f, size, f, 3).astype(np.float32).mean(axis=(2, 4))
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def load_demos(paths, image: int, log=print, labels: str = "expert", dagger_fail_max_steps: int | None = None,
               proprio: str | None = None) -> dict:
    """Read LIBERO-layout HDF5 files (``wasd_sim.collect``): every complete demo of every file.

    ``labels="expert"`` trains on ``expert_actions`` (the expert's noise-free action in each
    visited state, DART-style) where a demo has them, else on ``actions`` (what was executed).
    ``dagger_fail_max_steps=N`` keeps only the first N steps of every failed DAgger rollout (files
    written by ``wasd_eval.dagger``; demonstrations and successful rollouts stay whole): a failed
    rollout runs to the step limit, and its tail is the policy stuck where it failed. The content
    digests cover the whole file either way. ``proprio`` (an HDF5 key under each demo, e.g.
    ``obs/gripper_states``) also reads that robot state per frame (``episode["proprio"]``, float32),
    into the content digest too; a demo without it is an error."""
    if dagger_fail_max_steps is not None and dagger_fail_max_steps < 1:
        raise ValueError(f"dagger_fail_max_steps must be >= 1, got {dagger_fail_max_steps}")
    import h5py

    files = expand_demo_paths(paths)
    if not files:
        raise FileNotFoundError(f"no .hdf5 files under {paths}")
    per_file, episodes, suites, label_keys = [], [], set(), set()
    truncated = {"rollouts": 0, "frames_dropped": 0}
    for path in files:
        digest = sha256_file(path)
        n_before = len(episodes)  # the count of this file's demos (files of two rounds share a name)
        # The file's bytes change when the same demos are collected again (HDF5 layout, object
        # headers); the content digest covers only what training reads (instruction, suite, frames,
        # next frames, labels per complete demo), so a regeneration can be checked against it.
        content = hashlib.sha256()
        with h5py.File(path, "r") as f:
            data = f["data"]
            instr = str(data.attrs.get("instruction", data.attrs.get("language", "")))
            suite = str(data.attrs.get("suite", "libero"))
            rotated = bool(data.attrs.get("image_rotated_180", False))
            is_dagger = str(data.attrs.get("source", "")) == "wasd_eval.dagger"
            content.update(f"{suite}|{instr}|{rotated}\n".encode())
            suites.add(suite)
            names = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
            for k in names:
                g = data[k]
                if not g.attrs.get("complete", True):
                    continue
                obs = g["obs/agentview_rgb"][()]
                if "next_obs" in g:
                    nxt = g["next_obs/agentview_rgb"][()]
                else:  # wasd_sim.collect.next_frames
                    nxt = np.concatenate([obs[1:], g["final_obs/agentview_rgb"][()]], 0)
                if not rotated:  # LIBERO/OpenVLA convention: agentview rotated by 180 degrees
                    obs, nxt = obs[:, ::-1, ::-1].copy(), nxt[:, ::-1, ::-1].copy()
                key = "expert_actions" if labels == "expert" and "expert_actions" in g else "actions"
                label_keys.add(key)
                update_content_hash(content, f"{k}/obs", obs)
                update_content_hash(content, f"{k}/next", nxt)
                act = g[key][()]
                update_content_hash(content, f"{k}/{key}", act)
                n = len(act)
                state = None
                if proprio is not None:
                    if proprio not in g:
                        raise ValueError(f"{path}: {k} has no {proprio} (needed by --proprio)")
                    state = g[proprio][()].astype(np.float32)
                    if len(state) != n or state.ndim != 2:
                        raise ValueError(f"{path}: {k}/{proprio} is {list(state.shape)}, expected [{n}, dim]")
                    update_content_hash(content, f"{k}/{proprio}", state)
                if dagger_fail_max_steps is not None and is_dagger and not bool(g.attrs.get("success", False)):
                    n = min(n, dagger_fail_max_steps)
                    truncated["rollouts"] += int(n < len(act))
                    truncated["frames_dropped"] += len(act) - n
                episodes.append({"file": path.name, "demo": k, "instruction": instr, "suite": suite,
                                 "frames": resize_box(obs[:n], image), "next": resize_box(nxt[:n], image),
                                 "actions": act[:n].astype(np.float64)})
                if state is not None:
                    episodes[-1]["proprio"] = state[:n]
        per_file.append({"file": str(path), "name": path.name, "demos": len(episodes) - n_before,
                         "sha256": digest, "content_sha256": content.hexdigest()})
        log(f"data: {path}: {len(episodes) - n_before} demos, sha256 {digest[:12]}, "
            f"content sha256 {content.hexdigest()[:12]}")
    h, hc = hashlib.sha256(), hashlib.sha256()
    for pf in sorted(per_file, key=lambda x: x["name"]):
        h.update(f"{pf['name']}:{pf['sha256']}\n".encode())
        hc.update(f"{pf['name']}:{pf['content_sha256']}\n".encode())
    if len(suites) != 1:
        raise ValueError(f"demos from several suites {sorted(suites)}; train one suite at a time")
    if dagger_fail_max_steps is not None:
        log(f"data: failed DAgger rollouts cut to their first {dagger_fail_max_steps} steps: "
            f"{truncated['rollouts']} rollouts, {truncated['frames_dropped']} frames dropped")
    return {"files": per_file, "data_sha256": h.hexdigest(), "data_content_sha256": hc.hexdigest(),
            "dagger_fail_max_steps": dagger_fail_max_steps, "dagger_truncated": truncated,
            "episodes": episodes, "suite": suites.pop(), "label_keys": sorted(label_keys)}


def split_episodes(episodes, heldout_per_task: int = 1):
    """Hold out the last ``heldout_per_task`` demos of every file that has more than that."""
    by_file: dict[str, list] = {}
    for i, e in enumerate(episodes):
        by_file.setdefault(e["file"], []).append(i)
    train, held = [], []
    for _, idx in sorted(by_file.items()):
        k = heldout_per_task if len(idx) > heldout_per_task else 0
        train += idx[: len(idx) - k]
        held += idx[len(idx) - k:]
    if not held:  # a single demo everywhere: hold out the last episode's second half
        held = []
    return train, held


def gripper_env_to_openvla(g):
    """Env -1 open / +1 close -> OpenVLA dataset convention [0, 1], 1 = open."""
    return (1.0 - np.asarray(g, np.float64)) / 2.0


def libero_gripper(g):
    """OpenVLA LIBERO post-processing (the Rust ``codec::libero_gripper``): [0,1] -> [-1,1],
    binarize by sign, flip the sign (1 = open in the dataset -> -1 = open in the env)."""
    return -np.sign(2.0 * np.asarray(g, np.float64) - 1.0)


def to_dataset_actions(a_env: np.ndarray) -> np.ndarray:
    a = np.array(a_env, np.float64)
    a[:, 6] = gripper_env_to_openvla(a[:, 6])
    return a


def clip_fractions(actions_env: np.ndarray, st: dict) -> list:
    """Per action dimension, the fraction of ``actions_env`` (env convention, [N, 7]) outside the
    q01/q99 of ``st`` in dataset convention, i.e. the values the codec clips to the end bins
    (0 for masked dimensions, which are not normalized)."""
    a = to_dataset_actions(np.asarray(actions_env, dtype=np.float64))
    lo, hi, mask = np.asarray(st["q01"]), np.asarray(st["q99"]), np.asarray(st["mask"], dtype=bool)
    out = ((a < lo) | (a > hi)) & mask
    return [round(float(f), 4) for f in out.mean(axis=0)]


def norm_stats_from(actions_ds: np.ndarray) -> dict:
    q01 = np.quantile(actions_ds, 0.01, axis=0)
    q99 = np.quantile(actions_ds, 0.99, axis=0)
    return {"q01": [float(x) for x in q01], "q99": [float(x) for x in q99],
            "mask": [True] * (ACTION_DIMS - 1) + [False]}


def normalize_actions(a_ds: np.ndarray, st: dict) -> np.ndarray:
    """OpenVLA BOUNDS_Q99: 2 (a - q01) / (q99 - q01) - 1, clipped, masked dims unchanged."""
    q01, q99, mask = (np.asarray(st[k]) for k in ("q01", "q99", "mask"))
    n = np.clip(2.0 * (a_ds - q01) / (q99 - q01 + 1e-8) - 1.0, -1.0, 1.0)
    return np.where(mask.astype(bool), n, a_ds)


def roundtrip_report(a_env: np.ndarray, st: dict) -> dict:
    """tokens -> decode -> un-normalize -> LIBERO gripper post-processing vs the env actions."""
    tok = codec.encode(normalize_actions(to_dataset_actions(a_env), st), VOCAB_BASE)
    dec = codec.unnormalize(codec.decode(tok, VOCAB_BASE), st["q01"], st["q99"], st["mask"])
    grip = libero_gripper(dec[:, 6])
    q01, q99 = np.asarray(st["q01"]), np.asarray(st["q99"])
    inside = (a_env[:, :6] >= q01[:6]) & (a_env[:, :6] <= q99[:6])
    err = np.abs(dec[:, :6] - a_env[:, :6])
    return {"max_abs_err_inside_q01_q99": [float(x) for x in np.where(inside, err, 0).max(0)],
            "bin_width": [float(x) for x in (q99[:6] - q01[:6]) / 255 * 2 / 2],
            "gripper_exact_fraction": float(np.mean(grip == np.sign(a_env[:, 6]))),
            "fraction_inside_q01_q99": float(inside.mean())}


class Frames:
    """Flat per-step training set: images (uint8), next images, action tokens, prompt ids."""

    def __init__(self, episodes, idx, tok, st):
        self.images = np.concatenate([episodes[i]["frames"] for i in idx]) if idx else np.zeros((0, 1, 1, 3), np.uint8)
        self.next = np.concatenate([episodes[i]["next"] for i in idx]) if idx else self.images
        acts = np.concatenate([episodes[i]["actions"] for i in idx]) if idx else np.zeros((0, 7))
        self.actions_env = acts
        with_state = bool(idx) and all("proprio" in episodes[i] for i in idx)
        self.proprio = (np.concatenate([episodes[i]["proprio"] for i in idx]).astype(np.float32) if with_state
                        else np.zeros((len(self.images), 0), np.float32))  # [N, proprio_dim] robot state per frame
        self.tokens = codec.encode(normalize_actions(to_dataset_actions(acts), st), VOCAB_BASE) if idx else np.zeros((0, 7), np.int64)
        prompts = {}
        self.prompt_idx = []
        self.prompts: list[list[int]] = []
        for i in idx:
            ins = episodes[i]["instruction"]
            if ins not in prompts:
                prompts[ins] = len(self.prompts)
                self.prompts.append(encode_prompt(tok, ins))
            self.prompt_idx += [prompts[ins]] * len(episodes[i]["actions"])
        self.prompt_idx = np.asarray(self.prompt_idx, np.int64)
        self.instructions = list(prompts)

    def __len__(self):
        return len(self.images)


def random_shift(rng: np.random.Generator, pad: int, *batches: np.ndarray) -> list[np.ndarray]:
    """DrQ-style augmentation: translate each image by up to ``pad`` pixels (edge-replicated).
    The same shift is applied to the matching image of every batch (I_t and I_{t+1})."""
    if pad <= 0:
        return list(batches)
    n, s = batches[0].shape[:2]
    dx, dy = rng.integers(0, 2 * pad + 1, size=(2, n))
    out = []
    for b in batches:
        padded = np.pad(b, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
        out.append(np.stack([padded[i, dy[i]: dy[i] + s, dx[i]: dx[i] + s] for i in range(n)]))
    return out


def pixel_values(images_u8: np.ndarray) -> torch.Tensor:
    x = torch.from_numpy(np.ascontiguousarray(images_u8)).float().div_(255.0)
    x = (x - torch.tensor(MEAN)) / torch.tensor(STD)
    return x.permute(0, 3, 1, 2).contiguous()


# ============================================================================ models


# --proprio choices: what the robot-state input holds (the HDF5 key it is read from, its width, the
# manifest's name and source); "none" is the image-only model
PROPRIO_INPUTS = {
    "none": {"dim": 0},
    "gripper": {"dim": 2, "hdf5": "obs/gripper_states", "name": "gripper_qpos",
                "source": "robosuite robot0_gripper_qpos (LIBERO obs/gripper_states), raw; "
                          "standardized inside vision_encoder.onnx"},
}


def proprio_spec(d: TinyDims) -> dict | None:
    """The --proprio entry of a model's dimensions (None for an image-only model)."""
    if not d.proprio_dim:
        return None
    hits = [v for v in PROPRIO_INPUTS.values() if v["dim"] == d.proprio_dim and "hdf5" in v]
    if len(hits) != 1:
        raise ValueError(f"no --proprio input has {d.proprio_dim} values")
    return hits[0]


def make_dims(args) -> TinyDims:
    """Model dimensions from the command line. The patch size defaults to image/8 (an 8x8 grid, 64
    image tokens, OpenVLA's layout shrunk); ``--patch`` sets it apart from the image size, and
    ``--token-merge k`` merges k x k patches into one image token (2: 16 tokens, a 24 % cheaper AR
    step that fitted one task worse, results/suite-ar-token-merge). The VAE latent grid stays
    image/8 either way; SpatialAlign resizes it to the token grid."""
    patch = getattr(args, "patch", None)
    patch = args.image // 8 if patch is None else patch
    if patch < 1 or args.image % patch:
        raise ValueError(f"--patch {patch} must divide --image {args.image}")
    merge = getattr(args, "token_merge", None)
    merge = 1 if merge is None else merge
    if merge < 1 or (args.image // patch) % merge:
        raise ValueError(f"--token-merge {merge} must divide the {args.image // patch}-patch grid side")
    return TinyDims(hidden=args.hidden, layers=args.layers, heads=args.heads, kv_heads=args.kv_heads,
                    head_dim=args.hidden // args.heads, intermediate=args.intermediate, vocab=VOCAB_BASE,
                    max_positions=256, image=args.image, patch=patch, vision_width=args.vision_width,
                    vision_stem=getattr(args, "vision_stem", "patch"),
                    vae_channels=args.vae_channels, vae_grid=args.image // 8, wab_width=args.wab_width,
                    wab_layers=4, wab_heads=4, token_merge=merge,
                    proprio_dim=PROPRIO_INPUTS[getattr(args, "proprio", "none")]["dim"])


class VAE(nn.Module):
    """Small conv VAE: [B,3,S,S] -> (mean, logvar) [B,C,S/8,S/8] -> reconstruction."""

    def __init__(self, c: int, width: int = 32):
        super().__init__()
        w = width
        self.c = c
        self.enc = nn.Sequential(
            nn.Conv2d(3, w, 4, 2, 1), nn.SiLU(), nn.Conv2d(w, 2 * w, 4, 2, 1), nn.SiLU(),
            nn.Conv2d(2 * w, 2 * w, 4, 2, 1), nn.SiLU(), nn.Conv2d(2 * w, 2 * c, 3, 1, 1))
        self.dec = nn.Sequential(
            nn.Conv2d(c, 2 * w, 3, 1, 1), nn.SiLU(), nn.ConvTranspose2d(2 * w, 2 * w, 4, 2, 1), nn.SiLU(),
            nn.ConvTranspose2d(2 * w, w, 4, 2, 1), nn.SiLU(), nn.ConvTranspose2d(w, 3, 4, 2, 1))

    def forward(self, x):
        mu, logvar = self.enc(x).chunk(2, dim=1)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar.clamp(-10, 10))
        return self.dec(z), mu, logvar


class VaeMean(nn.Module):
    """Frozen encoder half (``vae_encoder.onnx``): pixel_values -> latent mean [B,C,S/8,S/8]."""

    def __init__(self, vae: VAE):
        super().__init__()
        self.enc = vae.enc
        self.c = vae.c

    def forward(self, x):
        return self.enc(x)[:, : self.c]


class VideoHead(nn.Module):
    """Training-only g_eta: world tokens U_t [B,Hz,Wz,C] -> predicted next latent [B,Hz,Wz,C_vae].
    Residual parameterization: prediction = Z_t + delta(U_t), the last layer zero-initialized, so
    training starts exactly at the predict-the-current-frame baseline."""

    def __init__(self, width: int, c_vae: int):
        super().__init__()
        self.fc1 = nn.Linear(width, 2 * width)
        self.fc2 = nn.Linear(2 * width, c_vae)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, u, z_t_nhwc):
        return z_t_nhwc + self.fc2(F.gelu(self.fc1(u)))


# ============================================================================ training utils


class Clock:
    """A stage's stopping rule and schedule position: it ends at ``seconds`` of wall clock or at
    ``max_steps`` steps, whichever comes first, and ``frac`` (the LR schedule's position) follows
    the same limit, so a run capped by steps still decays its learning rate to the end."""

    def __init__(self, seconds: float, max_steps: int | None):
        self.t0 = time.time()
        self.seconds = seconds
        self.max_steps = max_steps
        self.step = 0

    def frac(self) -> float:
        f = (time.time() - self.t0) / max(self.seconds, 1e-6)
        if self.max_steps:
            f = max(f, self.step / self.max_steps)
        return min(1.0, f)

    def done(self, step: int) -> bool:
        self.step = step
        if self.max_steps is not None and step >= self.max_steps:
            return True
        return step > 0 and time.time() - self.t0 >= self.seconds


WARMUP_STEPS = 50  # set from --warmup-steps
INPUT_TOKEN_NOISE_DEFAULT = 0.6  # results/fitting-single-task (runs A, F, G, H, I)
INPUT_TOKEN_NOISE = 0.0  # set from --input-token-noise (AR and WA targets; drafters are distilled on the data's tokens)


# The video-loss ablation pair: both arms train for the same number of seconds.
ABLATION_PAIR = ("wa_target", "wa_novideo_target")


def stage_shares(frozen_ar: bool = False, drafters_only: bool = False) -> dict:
    """The budget share of each stage: ``SHARES``, or, when the AR target is taken as is
    (``--ar-target-from``: no AR training), the AR share handed to the other stages in proportion
    to theirs; with every target taken as is (``--targets-from``: ``drafters_only``) the drafters
    share the whole budget. The loading reserve stays as it is."""
    if not (frozen_ar or drafters_only):
        return dict(SHARES)
    frozen = {"ar_target"} if not drafters_only else {k for k in SHARES if not k.startswith("drafter_")}
    total, rest = sum(SHARES.values()), sum(v for k, v in SHARES.items() if k not in frozen)
    return {k: 0.0 if k in frozen else v * total / rest for k, v in SHARES.items()}


def stage_seconds(stage: str, budget_s: float, elapsed_s: float, paired_s: float | None = None,
                  shares: dict | None = None) -> float:
    """Training seconds for ``stage``: up to the end of its slot in the budget (the stages run in
    ``STAGES`` order after the loading reserve), less its evaluation/export slack. A stage that
    starts early (the ones before it finished sooner) gets the time they left; one that starts
    late still gets half of its own share. The two arms of ``ABLATION_PAIR`` split their joint
    slot evenly: the first gets half of what is left of it, the second (``paired_s`` = the first
    arm's seconds) exactly as much, so the ablation stays compute-matched. ``shares``: the split in
    use (``stage_shares``; default ``SHARES``)."""
    if stage == ABLATION_PAIR[1] and paired_s is not None:
        return paired_s
    shares = SHARES if shares is None else shares
    reserve = 1.0 - sum(shares.values())
    slot = list(ABLATION_PAIR) if stage == ABLATION_PAIR[0] else [stage]
    end = budget_s * (reserve + sum(shares[k] for k in STAGES[: STAGES.index(slot[-1]) + 1]))
    own = TRAIN_FRACTION * shares[stage] * budget_s
    slack = (1.0 - TRAIN_FRACTION) * sum(shares[k] for k in slot) * budget_s
    return max(0.5 * own, (end - elapsed_s - slack) / len(slot))


def set_lr(opt, base: float, step: int, frac: float, warmup: int | None = None):
    warmup = WARMUP_STEPS if warmup is None else warmup
    lr = base * min(1.0, (step + 1) / warmup) * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
    for g in opt.param_groups:
        g["lr"] = lr
    return lr


def proprio_rows(model: TinyVLA, data: Frames, idx: np.ndarray) -> torch.Tensor | None:
    """The robot state of ``data``'s frames ``idx`` for a proprio model (None for an image-only one)."""
    if not model.d.proprio_dim:
        return None
    if data.proprio.shape[1] != model.d.proprio_dim:
        raise ValueError(f"the model takes proprio [{model.d.proprio_dim}], the data hold {data.proprio.shape[1]} values per frame")
    return torch.from_numpy(data.proprio[idx])


def image_rows(model: TinyVLA, pv: torch.Tensor, use_wab: bool, world_bias=None, proprio=None) -> torch.Tensor:
    """The image rows of the prefill: patch embeddings (with the proprio embedding of a proprio
    model), plus the world bias for WA targets."""
    img = model.vision(pv, proprio)
    return img + (model.wab(pv) if world_bias is None else world_bias) if use_wab else img


def seq_batch(model: TinyVLA, data: Frames, idx: np.ndarray, use_wab: bool, world_bias=None, pv=None, inputs=None,
              image_features=None):
    """Teacher-forced batch: [emb(BOS); image(+bias); emb(prompt[1:]); emb(actions)], right-padded;
    labels = -100 outside the 7 action tokens + EOS; also the prefill length per row.
    ``pv`` overrides the pixel values of ``data.images[idx]`` (augmented training images);
    ``inputs`` ([B, 7] token ids) overrides the action tokens fed as inputs (labels stay the data's);
    ``image_features`` (the image rows, world bias included) skips the vision pass."""
    d = model.d
    pv = pixel_values(data.images[idx]) if pv is None else pv
    img = (image_rows(model, pv, use_wab, world_bias, proprio_rows(model, data, idx)) if image_features is None
           else image_features)
    emb = model.lm.model.embed_tokens
    rows, labels, n_pre = [], [], []
    for b, i in enumerate(idx):
        prompt = data.prompts[data.prompt_idx[i]]
        act = [int(t) for t in data.tokens[i]]
        fed = act if inputs is None else [int(t) for t in inputs[b]]
        e = emb(torch.tensor([prompt + fed]))[0]
        rows.append(torch.cat([e[:1], img[b], e[1:]], 0))
        npre = len(prompt) + d.num_patches
        labels.append([-100] * (npre - 1) + act + ([EOS] if EOS_LOSS else [-100]))
        n_pre.append(npre)
    t = max(r.shape[0] for r in rows)
    x = torch.stack([F.pad(r, (0, 0, 0, t - r.shape[0])) for r in rows])
    lab = torch.full((len(idx), t), -100, dtype=torch.long)
    for b, l in enumerate(labels):
        lab[b, : len(l)] = torch.tensor(l)
    return x, lab, n_pre, pv


def decoder_forward(lm, x):
    b, t = x.shape[:2]
    d_layers = lm.config.num_hidden_layers
    kvh = lm.config.num_key_value_heads
    hd = lm.config.head_dim
    past = [torch.zeros(b, kvh, 0, hd)] * (2 * d_layers)
    out = DecoderWrapper(lm)(x, causal_bias(t, 0, b), torch.arange(t)[None].expand(b, t), *past)
    return out[0], out[1]


def action_loss(logits: torch.Tensor, labels: torch.Tensor, sigma_bins: float | None = None) -> torch.Tensor:
    """Training loss on the labelled rows (labels != -100). ``sigma_bins`` > 0: cross-entropy
    against a Gaussian over the action-token ids around each action label (restricted to the 256
    action tokens and normalized); other labels (EOS) stay one-hot. 0: plain token CE."""
    sigma = LABEL_SIGMA_BINS if sigma_bins is None else sigma_bins
    flat, lab = logits.reshape(-1, logits.shape[-1]), labels.reshape(-1)
    if sigma <= 0:
        return F.cross_entropy(flat, lab, ignore_index=-100)
    keep = lab != -100
    lg, y = flat[keep], lab[keep]
    ids = torch.arange(lg.shape[-1])
    lo = VOCAB_BASE - codec.N_BINS
    in_range = ((ids >= lo) & (ids < VOCAB_BASE)).float()
    soft = torch.exp(-0.5 * ((ids[None] - y[:, None]).float() / sigma) ** 2) * in_range[None]
    is_action = (y >= lo) & (y < VOCAB_BASE)
    target = torch.where(is_action[:, None], soft, F.one_hot(y, lg.shape[-1]).float())
    target = target / target.sum(-1, keepdim=True)
    return -(target * F.log_softmax(lg, -1)).sum(-1).mean()


def action_metrics(logits, labels):
    m = labels != -100
    pred = logits.argmax(-1)
    act = m & (labels != EOS)
    acc = (pred[act] == labels[act]).float().mean().item() if act.any() else float("nan")
    bins = (pred[act] - labels[act]).abs().float().mean().item() if act.any() else float("nan")
    return acc, bins


def per_dim_metrics(pred: np.ndarray, want: np.ndarray) -> dict:
    """|bin error| of each of the 7 tokens, their xyz mean and the gripper's open/close agreement
    after LIBERO's binarization, from [N, 7] predicted and wanted token ids."""
    err = np.abs(pred - want).astype(np.float64).mean(0)
    grip = [libero_gripper(codec.decode(np.clip(t[:, 6], VOCAB_BASE - codec.N_BINS, VOCAB_BASE - 1), VOCAB_BASE))
            for t in (pred, want)]
    return {"mean_abs_bin_err": [round(float(v), 2) for v in err], "xyz_mean_abs_bin_err": float(err[:3].mean()),
            "gripper_agreement": float(np.mean(grip[0] == grip[1]))}


def action_rows(n_pre) -> torch.Tensor:
    """[B, 7] sequence positions whose logits predict the 7 action tokens."""
    return torch.tensor(n_pre)[:, None] - 1 + torch.arange(ACTION_DIMS)[None]


@torch.no_grad()
def greedy_action_tokens(model: TinyVLA, data: Frames, idx: np.ndarray, use_wab: bool, pv=None, first_logits=None) -> np.ndarray:
    """[B, 7] action tokens decoded greedily, each after the model's own earlier tokens (unrestricted
    argmax, as the Rust policy decodes). One vision pass, seven decoder passes; ``first_logits`` (a
    teacher-forced pass over the same rows) saves the first. The result is a fixed point: fed back as inputs,
    every position's argmax is the token itself."""
    free = data.tokens[idx].copy()  # position k's logits only see inputs before k: the tail is never read
    pv = pixel_values(data.images[idx]) if pv is None else pv
    img = image_rows(model, pv, use_wab, proprio=proprio_rows(model, data, idx))  # once: only the fed-back tokens change
    x, _, n_pre, _ = seq_batch(model, data, idx, use_wab, pv=pv, image_features=img)
    rows = action_rows(n_pre)
    logits = first_logits if first_logits is not None else decoder_forward(model.lm, x)[0]
    for k in range(1, ACTION_DIMS + 1):
        free[:, k - 1] = logits.argmax(-1).gather(1, rows[:, k - 1: k]).numpy()[:, 0]
        if k < ACTION_DIMS:
            x, _, _, _ = seq_batch(model, data, idx, use_wab, pv=pv, inputs=free, image_features=img)
            logits, _ = decoder_forward(model.lm, x)
    return free


@torch.no_grad()
def eval_target(model: TinyVLA, data: Frames, use_wab: bool, bs: int = 32, max_n: int = 192) -> dict:
    """Held-out metrics on ``max_n`` evenly spaced rows.

    Teacher-forced (each action token sees the true tokens before it): one-hot CE, greedy token
    accuracy and mean |bin error|, and ``per_dim`` (``per_dim_metrics``: the numbers that decide a
    grasp, which the all-token mean hides). ``free_running``: the same metrics when each token is
    decoded greedily after the model's *own* earlier tokens (unrestricted argmax, as the Rust
    policy decodes): what the policy does at run time. The gap between the two is the in-step
    exposure bias (a gripper token that copies the z token's phase looks perfect teacher-forced)."""
    if len(data) == 0:
        return {}
    model.eval()
    n = min(len(data), max_n)
    idx_all = np.linspace(0, len(data) - 1, n).astype(np.int64)
    ce, acc, dist, cnt = 0.0, 0.0, 0.0, 0
    pred_rows, want_rows, free_rows = [], [], []
    for s in range(0, n, bs):
        idx = idx_all[s: s + bs]
        x, lab, n_pre, pv = seq_batch(model, data, idx, use_wab)
        logits, _ = decoder_forward(model.lm, x)
        ce += F.cross_entropy(logits.reshape(-1, logits.shape[-1]), lab.reshape(-1), ignore_index=-100).item() * len(idx)
        a, b = action_metrics(logits, lab)
        acc += a * len(idx)
        dist += b * len(idx)
        cnt += len(idx)
        rows = action_rows(n_pre)
        pred_rows.append(logits.argmax(-1).gather(1, rows).numpy())
        want_rows.append(lab.gather(1, rows).numpy())
        free_rows.append(greedy_action_tokens(model, data, idx, use_wab, pv=pv, first_logits=logits))
    pred, want, free = np.concatenate(pred_rows), np.concatenate(want_rows), np.concatenate(free_rows)
    return {"action_ce": ce / cnt, "token_acc": acc / cnt, "mean_abs_bin_err": dist / cnt, "frames": cnt,
            "per_dim": per_dim_metrics(pred, want),
            "free_running": {"token_acc": float(np.mean(free == want)),
                             "mean_abs_bin_err": float(np.abs(free - want).mean()),
                             "per_dim": per_dim_metrics(free, want)}}


# ============================================================================ stages


# the streams of the stages' batch order, augmentation and input noise: stream k of a run with
# --seed s is default_rng(k + SEED_STRIDE * s), so seed 0 keeps the streams of every earlier run
SEED_STRIDE = 1000


def stage_rng(stream: int, seed: int = 0) -> np.random.Generator:
    """The numpy generator of a stage's stream ``stream`` under the run's ``--seed`` ``seed``."""
    return np.random.default_rng(stream + SEED_STRIDE * seed)


def train_vae(vae: VAE, train: Frames, held: Frames, clock: Clock, log, bs: int, lr: float, beta: float = 1e-3,
              seed: int = 0):
    opt = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
    rng = stage_rng(0, seed)
    hist, step = [], 0
    vae.train()
    while not clock.done(step):
        idx = rng.integers(0, len(train), size=min(bs, len(train)))
        # both I_t and I_{t+1} frames are training images for the compressor
        imgs = np.where(rng.random(len(idx))[:, None, None, None] < 0.5, train.images[idx], train.next[idx])
        x = pixel_values(imgs)
        rec, mu, logvar = vae(x)
        l_rec = F.mse_loss(rec, x)
        l_kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).mean()
        loss = l_rec + beta * l_kl
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 0:
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "recon_mse": l_rec.item(), "kl": l_kl.item(), "lr": cur})
            log(f"vae step {step:5d} recon {l_rec.item():.4f} kl {l_kl.item():.3f}")
        step += 1
    vae.eval()
    vae.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist}
    ev = held if len(held) else train
    with torch.no_grad():
        x = pixel_values(ev.images[:: max(1, len(ev) // 256)])
        mu = vae.enc(x)[:, : vae.c]
        res["heldout_recon_mse"] = F.mse_loss(vae.dec(mu), x).item()
        res["latent_mean"] = mu.mean().item()
        res["latent_std"] = mu.std().item()
    log(f"vae: {step} steps, held-out recon mse (posterior mean) {res['heldout_recon_mse']:.4f}")
    return res


def corrupt_action_inputs(rng: np.random.Generator, tokens: np.ndarray, p: float) -> np.ndarray | None:
    """The action tokens fed as decoder *inputs* (labels stay the data's), each replaced with
    probability ``p`` by a uniformly random action token. Greedy decoding feeds the model its own
    earlier tokens, errors included; trained only on the true ones, a late token (the gripper)
    learns to copy the earlier tokens' phase and flips when one of them is wrong (teacher-forced
    vs free-running gripper agreement 0.99 vs 0.84-0.88 on training frames,
    results/fitting-single-task). ``p`` = 0: None (the data's tokens)."""
    if p <= 0:
        return None
    lo = VOCAB_BASE - codec.N_BINS
    noise = rng.integers(lo, VOCAB_BASE, size=tokens.shape)
    return np.where(rng.random(tokens.shape) < p, noise, tokens)


class WeightEma:
    """An exponential moving average (Polyak average) of ``params``, updated after each optimizer
    step: ``shadow = r * shadow + (1 - r) * param`` with ``r = min(decay, (1 + n) / (10 + n))`` after
    ``n`` updates (the usual warm-up, so the first steps' random weights fade out fast). ``swap``
    exchanges the live weights and the average in place (twice = no-op), so one module evaluates and
    exports either. Behaviour-cloning policies are usually deployed from such an average: a single
    late checkpoint carries the last mini-batches' noise into every closed-loop step."""

    @staticmethod
    def check_decay(decay: float) -> float:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"--ema must be a decay in (0, 1) (0 turns it off), got {decay}")
        return float(decay)

    def __init__(self, params, decay: float):
        self.decay = self.check_decay(decay)
        self.params = list(params)
        self.shadow = [p.detach().clone() for p in self.params]
        self.updates = 0

    def rate(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))

    @torch.no_grad()
    def update(self):
        r = self.rate()
        for s, p in zip(self.shadow, self.params):
            s.mul_(r).add_(p.detach(), alpha=1.0 - r)
        self.updates += 1

    @torch.no_grad()
    def swap(self):
        for s, p in zip(self.shadow, self.params):
            live = p.detach().clone()
            p.copy_(s)
            s.copy_(live)


AUTOCAST_CHOICES = ("off", "bf16")


def autocast(kind: str):
    """The training forward passes' precision (``--autocast``): ``"bf16"`` runs them under
    ``torch.autocast`` on the CPU with bfloat16 (matmuls and convolutions in bf16, which CPUs with
    AMX or AVX-512 BF16 run faster; the weights, their gradients, the optimizer state, the losses and
    every evaluation and export stay float32); ``"off"`` is plain float32."""
    if kind not in AUTOCAST_CHOICES:
        raise ValueError(f"--autocast must be one of {', '.join(AUTOCAST_CHOICES)}, got {kind!r}")
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=kind == "bf16")


def train_ar_target(model: TinyVLA, train: Frames, held: Frames, clock: Clock, log, bs: int, lr: float, shift: int = 0,
                    ema: float = 0.0, amp: str = "off", seed: int = 0):
    """Train the AR target in place (batches, shifts and input noise from ``stage_rng(1, seed)``).
    With ``ema`` > 0 the model ends holding the weights' moving average (``WeightEma``; what gets
    exported as ``ar_target``), and the held-out metrics of the last raw weights go to ``res["ema"]``;
    the returned ``WeightEma``'s ``swap`` brings the raw weights back (None without ``ema``).
    ``amp``: the forward passes' precision (``autocast``)."""
    model.wab.requires_grad_(False)
    params = [p for n, p in model.named_parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    avg = WeightEma(params, ema) if ema > 0 else None
    rng = stage_rng(1, seed)
    hist, step = [], 0
    model.train()
    while not clock.done(step):
        idx = rng.integers(0, len(train), size=min(bs, len(train)))
        (img,) = random_shift(rng, shift, train.images[idx])
        fed = corrupt_action_inputs(rng, train.tokens[idx], INPUT_TOKEN_NOISE)
        with autocast(amp):
            x, lab, _, _ = seq_batch(model, train, idx, use_wab=False, pv=pixel_values(img), inputs=fed)
            logits, _ = decoder_forward(model.lm, x)
        logits = logits.float()
        loss = action_loss(logits, lab)
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if avg is not None:
            avg.update()
        if step % 25 == 0:
            acc, bins = action_metrics(logits.detach(), lab)
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "action_ce": loss.item(),
                         "token_acc": acc, "mean_abs_bin_err": bins, "lr": cur})
            log(f"ar_target step {step:5d} action_ce {loss.item():.4f} acc {acc:.3f} |bin err| {bins:.2f}")
        step += 1
    model.eval()
    model.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist}
    if avg is not None:
        raw = {"heldout": eval_target(model, held, use_wab=False), "train_eval": eval_target(model, train, use_wab=False, max_n=96)}
        log(f"ar_target: {step} steps, raw (last) weights held-out {raw['heldout']}")
        avg.swap()
        res["ema"] = {"decay": avg.decay, "updates": avg.updates, "exported": "the moving average (ar_target_raw: the last weights)",
                      "raw": raw}
    res.update(heldout=eval_target(model, held, use_wab=False), train_eval=eval_target(model, train, use_wab=False, max_n=96))
    log(f"ar_target: {step} steps, held-out {res['heldout']}{' (EMA weights)' if avg is not None else ''}")
    return res, avg


def make_wa(base: TinyVLA, vae: VAE, d: TinyDims, seed: int, lora_r: int):
    """Copy of the frozen base + frozen VAE encoder + fresh WAB (f_bias zero-init) + LoRA."""
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(seed)
    model = copy.deepcopy(base)
    model.requires_grad_(False)
    model.wab.vae = copy.deepcopy(VaeMean(vae)).requires_grad_(False)
    model.wab.encoder = WabEncoder(d)
    nn.init.zeros_(model.wab.head.f_bias.weight)
    nn.init.zeros_(model.wab.head.f_bias.bias)
    model.wab.encoder.requires_grad_(True)
    model.wab.head.requires_grad_(True)
    cfg = LoraConfig(r=lora_r, lora_alpha=2 * lora_r, lora_dropout=0.0, bias="none",
                     target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"])
    peft_model = get_peft_model(model.lm, cfg)
    return model, peft_model


def video_losses(model: TinyVLA, head: VideoHead, pv, pv_next):
    with torch.no_grad():
        z_t = model.wab.vae(pv).permute(0, 2, 3, 1)
        z_n = model.wab.vae(pv_next).permute(0, 2, 3, 1)
    u = model.wab.encoder(z_t.permute(0, 3, 1, 2))
    return F.mse_loss(head(u, z_t), z_n), F.mse_loss(z_t, z_n), u


def train_wa_target(model: TinyVLA, peft_model, train: Frames, held: Frames, clock: Clock, log, bs: int, lr: float,
                    lam: float, name: str, shift: int = 0, amp: str = "off", seed: int = 0):
    d = model.d
    head = VideoHead(d.wab_width, d.vae_channels)
    params = [p for p in model.parameters() if p.requires_grad]
    if lam > 0:
        params += list(head.parameters())
    n_lora = sum(p.numel() for n, p in model.lm.named_parameters() if p.requires_grad)
    n_wab = sum(p.numel() for p in model.wab.parameters() if p.requires_grad)
    log(f"{name}: trainable LoRA {n_lora} + WAB {n_wab} + video head {sum(p.numel() for p in head.parameters()) if lam > 0 else 0}")
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    rng = stage_rng(2, seed)
    hist, step = [], 0
    model.train()
    while not clock.done(step):
        idx = rng.integers(0, len(train), size=min(bs, len(train)))
        img, img_next = random_shift(rng, shift, train.images[idx], train.next[idx])
        pv = pixel_values(img)
        fed = corrupt_action_inputs(rng, train.tokens[idx], INPUT_TOKEN_NOISE)
        with autocast(amp):
            l_video, l_base, u = video_losses(model, head, pv, pixel_values(img_next))
            wb = model.wab.head(spatial_align(u, d.grid))
            x, lab, _, _ = seq_batch(model, train, idx, use_wab=True, world_bias=wb, pv=pv, inputs=fed)
            logits, _ = decoder_forward(model.lm, x)
        l_video, l_base, logits = l_video.float(), l_base.float(), logits.float()
        l_action = action_loss(logits, lab)
        loss = l_action + lam * l_video
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % 25 == 0:
            acc, bins = action_metrics(logits.detach(), lab)
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "loss": loss.item(), "action_ce": l_action.item(),
                         "video": l_video.item(), "video_copy_baseline": l_base.item(), "token_acc": acc,
                         "mean_abs_bin_err": bins, "lr": cur})
            log(f"{name} step {step:5d} action_ce {l_action.item():.4f} video {l_video.item():.5f} "
                f"(copy {l_base.item():.5f}) acc {acc:.3f}")
        step += 1
    model.eval()
    head.eval()
    # merge LoRA into the Llama weights (the exported decoder is one plain Llama)
    model.lm = peft_model.merge_and_unload()
    model.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist, "lambda_video": lam,
           "trainable": {"lora": n_lora, "wab": n_wab}}
    res["heldout"] = eval_target(model, held, use_wab=True)
    res["train_eval"] = eval_target(model, train, use_wab=True, max_n=96)
    if lam > 0:
        res["video_eval"] = {"heldout": eval_video(model, head, held), "train_subset": eval_video(model, head, train, max_n=256)}
    log(f"{name}: {step} steps, held-out {res['heldout']}")
    return res, head


@torch.no_grad()
def eval_video(model: TinyVLA, head: VideoHead, data: Frames, bs: int = 64, max_n: int | None = None) -> dict:
    """Next-frame latent MSE of g_eta vs the predict-the-current-frame baseline (all frames, or
    ``max_n`` evenly spaced ones)."""
    if len(data) == 0:
        return {}
    sel = np.arange(len(data)) if max_n is None or len(data) <= max_n else np.linspace(0, len(data) - 1, max_n).astype(np.int64)
    tot_m, tot_b, n = 0.0, 0.0, 0
    for s in range(0, len(sel), bs):
        sl = sel[s: s + bs]
        lv, lb, _ = video_losses(model, head, pixel_values(data.images[sl]), pixel_values(data.next[sl]))
        k = len(sl)
        tot_m += lv.item() * k
        tot_b += lb.item() * k
        n += k
    m, b = tot_m / n, tot_b / n
    return {"frames": n, "video_mse_model": m, "video_mse_copy_baseline": b, "ratio_model_over_baseline": m / b if b else float("nan"),
            "model_below_baseline": bool(m < b)}


@torch.no_grad()
def target_cache(model: TinyVLA, data: Frames, idx: np.ndarray, use_wab: bool, bs: int = 32, deadline: float | None = None,
                 window: int | None = None):
    """Teacher-forced target pass for drafter distillation: per example the drafter inputs
    (embeds[1:], hidden[:-1]) and the target logits of the rows that matter for drafting.
    ``window`` (a drafter ``prompt_window``): keep only the last ``window`` of the prompt's rows
    (the drafter's prefill rows), as the Rust drafter feeds them; RoPE sees relative positions only,
    so the kept rows start at position 0."""
    out = []
    for s in range(0, len(idx), bs):
        if deadline is not None and s > 0 and time.time() > deadline:
            break
        ii = idx[s: s + bs]
        x, lab, n_pre, _ = seq_batch(model, data, ii, use_wab)
        logits, hidden = decoder_forward(model.lm, x)
        for b, npre in enumerate(n_pre):
            t = npre + ACTION_DIMS  # real length (prefill + 7 actions)
            s0 = 0 if window is None else max(0, npre - window)  # drafter rows 0..npre-1 are its prefill
            out.append({"embeds": x[b, 1 + s0:t].clone(), "hidden": hidden[b, s0: t - 1].clone(),
                        # drafter row r predicts target logits at r+1; rows npre-2 .. t-2
                        "rows": (npre - 2 - s0, t - 1 - s0), "p": F.softmax(logits[b, npre - 1: t], -1).clone()})
    return out


def drafter_batch(cache, sel):
    t = max(c["embeds"].shape[0] for c in (cache[i] for i in sel))
    e = torch.stack([F.pad(cache[i]["embeds"], (0, 0, 0, t - cache[i]["embeds"].shape[0])) for i in sel])
    h = torch.stack([F.pad(cache[i]["hidden"], (0, 0, 0, t - cache[i]["hidden"].shape[0])) for i in sel])
    return e, h, t


def drafter_forward(drafter: Drafter, d: TinyDims, e, h, t):
    b = e.shape[0]
    emp = torch.zeros(b, d.kv_heads, 0, d.head_dim)
    return drafter(e, h, causal_bias(t, 0, b), torch.arange(t)[None].expand(b, t), emp, emp)[0]


def drafter_kl(drafter, d, cache, sel):
    e, h, t = drafter_batch(cache, sel)
    q = F.log_softmax(drafter_forward(drafter, d, e, h, t), -1)
    loss, agree, n = 0.0, 0.0, 0
    for b, i in enumerate(sel):
        r0, r1 = cache[i]["rows"]
        p = cache[i]["p"]
        qq = q[b, r0:r1]
        loss = loss + (p * (torch.log(p.clamp_min(1e-12)) - qq)).sum(-1).mean()
        # agreement on the action rows that produce drafts (a2..a7): rows r0+1 .. r1-1
        agree += (qq[1:-1].argmax(-1) == p[1:-1].argmax(-1)).float().sum().item()
        n += p.shape[0] - 2
    return loss / len(sel), agree / max(n, 1)


def train_drafter(drafter: Drafter, target: TinyVLA, use_wab: bool, train: Frames, held: Frames, clock: Clock, log,
                  bs: int, lr: float, name: str, window: int | None = None, seed: int = 0):
    d = target.d
    rng = stage_rng(3, seed)
    t0 = time.time()
    order = stage_rng(4, seed).permutation(len(train))  # random subset if the cache runs out of time
    cache = target_cache(target, train, order, use_wab, deadline=t0 + DRAFTER_CACHE_FRACTION * clock.seconds, window=window)
    n_cache = len(cache)
    log(f"{name}: cached target outputs for {n_cache}/{len(train)} frames in {time.time() - t0:.1f} s")
    params = [p for p in drafter.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    hist, step = [], 0
    drafter.train()
    while not clock.done(step):
        sel = rng.integers(0, len(cache), size=min(bs, len(cache)))
        loss, agree = drafter_kl(drafter, d, cache, sel)
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % 25 == 0:
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "kl": loss.item(), "top1_agree": agree, "lr": cur})
            log(f"{name} step {step:5d} kl {loss.item():.4f} top1 agreement {agree:.3f}")
        step += 1
    drafter.eval()
    drafter.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist, "cached_frames": n_cache}
    with torch.no_grad():
        if len(held):
            hidx = np.linspace(0, len(held) - 1, min(len(held), 128)).astype(np.int64)
            hc = target_cache(target, held, hidx, use_wab, window=window)
            kls, ags = [], []
            for s in range(0, len(hc), 32):
                sel = list(range(s, min(s + 32, len(hc))))
                k, a = drafter_kl(drafter, d, hc, sel)
                kls.append(k.item() * len(sel))
                ags.append(a * len(sel))
            res["heldout"] = {"kl": sum(kls) / len(hc), "top1_agree_action_rows": sum(ags) / len(hc), "frames": len(hc)}
            log(f"{name}: {step} steps, held-out {res['heldout']}")
    return res


# ============================================================================ export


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


# ============================================================================ driver


def write_json(path: Path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)) + "\n")


def check_run_args(args) -> None:
    """Option values and combinations that cannot mean anything, refused before anything is read or
    written (``main`` turns the ``ValueError`` into a usage error)."""
    if getattr(args, "seed", 0) < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    n = getattr(args, "dagger_fail_max_steps", None)
    if n is not None and n < 1:
        raise ValueError(f"--dagger-fail-max-steps must be >= 1, got {n}")
    w = getattr(args, "drafter_prompt_window", None)
    if w is not None and w < 1:
        raise ValueError(f"--drafter-prompt-window must be >= 1, got {w}")
    if getattr(args, "widen", False) and not getattr(args, "init_from", None):
        raise ValueError("--widen widens the --init-from export: give --init-from")
    noise = getattr(args, "widen_noise", 0.001)
    if not (noise >= 0 and math.isfinite(noise)):
        raise ValueError(f"--widen-noise must be a finite number >= 0, got {noise}")
    if getattr(args, "autocast", "off") != "off" and getattr(args, "targets_from", None):
        raise ValueError("--targets-from trains only the drafters, which --autocast does not cover: it does not apply")
    trains_ar = (("--init-from", getattr(args, "init_from", None)), ("--ar-only", args.ar_only),
                 ("--ema", args.ema), ("--norm-stats data", getattr(args, "norm_stats", "init") == "data"))
    if getattr(args, "targets_from", None):
        if Path(args.out).resolve() == Path(args.targets_from).resolve():
            raise ValueError("--targets-from: --out must be another directory (the targets are exported again there)")
        for flag, bad in (("--ar-target-from", getattr(args, "ar_target_from", None)),) + trains_ar:
            if bad:
                raise ValueError(f"--targets-from takes every target as is (only the drafters are trained): {flag} does not apply")
    if getattr(args, "ar_target_from", None):
        for flag, bad in trains_ar:
            if bad:
                raise ValueError(f"--ar-target-from takes the AR target as is (no AR training): {flag} does not apply")


def frozen_ar_result(ar: TinyVLA, train: Frames, held: Frames, src: Path, use_wab: bool = False) -> dict:
    """A target stage's record when the target is taken as is: no steps, its metrics on this run's
    held-out and training frames, and the source export's own training log (its history)."""
    src_log = src / "training_log.json"
    return {"steps": 0, "seconds": 0.0, "history": [], "frozen_from": str(src),
            "source_training_log": json.loads(src_log.read_text()) if src_log.is_file() else None,
            "heldout": eval_target(ar, held, use_wab=use_wab), "train_eval": eval_target(ar, train, use_wab=use_wab, max_n=96)}


def load_wa_target(d: TinyDims, tdir: Path, log) -> tuple[TinyVLA, dict]:
    """A world-aware export (``wa_target``: LoRA merged into the decoder, the world bias with its
    frozen VAE encoder) read back into a frozen ``TinyVLA`` built like the pipeline's WA targets
    (``make_wa``'s modules), checked against the export's reference."""
    if not (tdir / "world_bias.onnx").is_file():
        raise WarmStartError(f"{tdir}: no world_bias.onnx (not a world-aware export)")
    model = TinyVLA(d)
    model.wab.vae = VaeMean(VAE(d.vae_channels))
    model.wab.encoder = WabEncoder(d)
    report = load_target_weights(model, tdir, log, world_bias=True)
    return model.requires_grad_(False).eval(), report


def run(args, log=print) -> dict:
    global EOS_LOSS, WARMUP_STEPS, LABEL_SIGMA_BINS, INPUT_TOKEN_NOISE
    if not 0.0 <= float(args.input_token_noise) <= 1.0:
        raise ValueError(f"--input-token-noise must be a probability in [0, 1], got {args.input_token_noise}")
    INPUT_TOKEN_NOISE = float(args.input_token_noise)
    if args.ema:  # refused before any demo is read
        WeightEma.check_decay(args.ema)
    EOS_LOSS = bool(args.eos_loss)
    LABEL_SIGMA_BINS = float(args.label_sigma_bins)
    WARMUP_STEPS = int(args.warmup_steps)
    t_start = time.time()
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(args.threads)
    check_run_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = args.budget_minutes * 60.0
    targets_dir = Path(args.targets_from) if getattr(args, "targets_from", None) else None
    if targets_dir is not None:  # every target as is: the AR target by --ar-target-from's path
        for stage in ("ar_target", "wa_target"):
            if not (targets_dir / stage / "manifest.json").is_file():
                raise WarmStartError(f"--targets-from {targets_dir}: no {stage}/manifest.json (not a pipeline output)")
        frozen_dir = targets_dir / "ar_target"
    else:
        frozen_dir = Path(args.ar_target_from) if getattr(args, "ar_target_from", None) else None
    shares = stage_shares(frozen_ar=frozen_dir is not None, drafters_only=targets_dir is not None)
    stage_s = {k: budget * v for k, v in shares.items()}
    d = make_dims(args)
    init_dir = Path(args.init_from) if getattr(args, "init_from", None) else frozen_dir
    flag = "--init-from" if frozen_dir is None else "--ar-target-from" if targets_dir is None else "--targets-from"
    norm_mode = getattr(args, "norm_stats", "init")
    widen = bool(getattr(args, "widen", False))
    if init_dir is not None:  # refuse before the demos are read: same dimensions, a readable export
        if widen:  # or a narrower one, by one integer factor
            widen_factor(saved_dims(init_dir), d)
        else:
            check_dims(d, init_dir)
        manifest_norm_stats(init_dir, args.unnorm_key)
        if (init_dir / "world_bias.onnx").exists():
            raise WarmStartError(f"{flag} {init_dir}: a world-aware export; the AR stage starts from an AR target")
    if targets_dir is not None:
        check_dims(d, targets_dir / "wa_target")
        if manifest_norm_stats(targets_dir / "wa_target", args.unnorm_key)[1] != manifest_norm_stats(init_dir, args.unnorm_key)[1]:
            raise WarmStartError(f"--targets-from {targets_dir}: wa_target and ar_target have different norm_stats "
                                 "(not one pipeline run's targets)")
    tok = build_tokenizer()

    pspec = proprio_spec(d)
    data = load_demos(args.demos, d.image, log, labels=args.labels, dagger_fail_max_steps=args.dagger_fail_max_steps,
                      proprio=pspec["hdf5"] if pspec else None)
    eps = data["episodes"]
    suite = args.unnorm_key or data["suite"]
    tr_idx, ho_idx = split_episodes(eps, args.heldout_per_task)
    train_actions_env = np.concatenate([eps[i]["actions"] for i in tr_idx])
    st = norm_stats_from(to_dataset_actions(train_actions_env))
    if init_dir is not None:
        key, st_init = manifest_norm_stats(init_dir, suite)
        if norm_mode == "init":  # keep the warm-start model's bins: its tokens keep their meaning
            log(f"warm start: norm_stats[{key}] from {init_dir}/manifest.json {st_init} (these demos' own: {st})")
            st = st_init
        else:  # --norm-stats data: the weights start from the export, the bins are re-fitted
            log(f"warm start: weights only; norm_stats[{suite}] re-fitted on these demos {st} "
                f"(the init model's norm_stats[{key}] {st_init} are not used: its action tokens change meaning)")
    clipped = clip_fractions(train_actions_env, st)
    log(f"training action values outside the q01/q99 in use (clipped to the end bins), per dimension: {clipped}")
    train = Frames(eps, tr_idx, tok, st)
    held = Frames(eps, ho_idx, tok, st)
    rt = roundtrip_report(np.concatenate([e["actions"] for e in eps]), st)
    log(f"data sha256 {data['data_sha256']}, content sha256 {data['data_content_sha256']}; {len(eps)} demos -> train {len(tr_idx)} ({len(train)} frames), "
        f"held-out {len(ho_idx)} ({len(held)} frames); norm_stats[{suite}] {st}")
    log(f"action round trip: {rt}")
    unk = [i for i in train.instructions + held.instructions if 0 in encode_prompt(tok, i)]
    if unk:
        log(f"warning: instructions with <unk> pieces: {unk}")

    common = {
        "pipeline": "wasd_train.pipeline", "command": args.command_line, "seed": args.seed,
        "budget_minutes": args.budget_minutes, "stage_budget_seconds": stage_s, "threads": args.threads,
        "dims": asdict(d), "data": {"data_sha256": data["data_sha256"], "data_content_sha256": data["data_content_sha256"], "files": data["files"], "suite": data["suite"],
                                     "dagger_fail_max_steps": data["dagger_fail_max_steps"], "dagger_truncated": data["dagger_truncated"],
                                     "train_demos": [f"{eps[i]['file']}/{eps[i]['demo']}" for i in tr_idx],
                                     "heldout_demos": [f"{eps[i]['file']}/{eps[i]['demo']}" for i in ho_idx],
                                     "train_frames": len(train), "heldout_frames": len(held), "image_size": d.image,
                                     "resize": "integer box (area) average from the stored frame size to image_size (none when equal)",
                                     "frames_rotated_180": "by wasd_sim.collect (image_rotated_180 attr); rotated here otherwise"},
        "actions": {"norm_stats_key": suite, "norm_stats": st, "normalization": "OpenVLA BOUNDS_Q99 (q01/q99 of the training actions), gripper masked",
                    "gripper": "demos: env -1 open / +1 close; trained on OpenVLA dataset convention g=(1-g_env)/2 (1 open, 0 close); "
                               "at run time decode -> un-normalize -> libero_gripper (2g-1, sign, flip) gives the env command",
                    "roundtrip": rt, "codec": "openvla_bins", "vocab_base": VOCAB_BASE,
                    "clipped_fraction_per_dim": clipped,
                    "norm_stats_source": ("init model" if init_dir is not None and norm_mode == "init" else "training actions"),
                    "labels": {"requested": args.labels, "hdf5_keys": data["label_keys"]}},
        "augmentation": {"random_shift_px": args.augment_shift, "applies_to": "ar_target, wa_target, wa_novideo_target (I_t and I_t+1 shifted alike)"},
        "warmup_steps": args.warmup_steps,
        "label_sigma_bins": LABEL_SIGMA_BINS,
        "versions": versions(),
    }
    summary = {"data_sha256": data["data_sha256"], "data_content_sha256": data["data_content_sha256"], "norm_stats": st, "stages": {}}
    stage_train_s = {}

    def stage_clock(stage):
        if args.ar_only:  # the whole budget less the loading reserve and the AR stage's own slack
            reserve = 1.0 - sum(shares.values())
            sec = max(1.0, budget * (1.0 - reserve) - (1.0 - TRAIN_FRACTION) * shares[stage] * budget - (time.time() - t_start))
        else:
            sec = stage_seconds(stage, budget, time.time() - t_start, stage_train_s.get(ABLATION_PAIR[0]), shares)
        stage_train_s[stage] = round(sec, 1)
        log(f"{stage}: {sec:.0f} s of training (share {shares[stage] * budget:.0f} s)")
        return Clock(sec, args.max_steps)
    names = {k: f"wasd-{suite}-{k.replace('_', '-')}" for k in STAGES}

    def stage_cfg(stage, extra):
        return {**common, "stage": stage, "name": names.get(stage), **extra}

    # ---------------------------------------------------------------- 1. VAE
    r_vae = None
    if targets_dir is not None:  # inside the WA target taken as is: its record comes from its log
        r_vae = json.loads((targets_dir / "wa_target" / "training_log.json").read_text()).get("vae")
    elif not args.ar_only:
        torch.manual_seed(args.seed)
        vae = VAE(d.vae_channels)
        r_vae = train_vae(vae, train, held, stage_clock("vae"), log, args.batch_vae, args.lr_vae, seed=args.seed)
        summary["stages"]["vae"] = {k: v for k, v in r_vae.items() if k != "history"}
        # the VAE lives inside the WA targets (vae_encoder.onnx); its log goes to out/vae_training_log.json
        write_json(out / "vae_training_log.json", {"stage": "vae", "data_sha256": data["data_sha256"], **r_vae})

    ref_ep = eps[ho_idx[0]] if ho_idx else eps[0]
    ref_image, ref_instr = ref_ep["frames"][len(ref_ep["frames"]) // 2], ref_ep["instruction"]
    ref_proprio = ref_ep["proprio"][len(ref_ep["frames"]) // 2] if d.proprio_dim else None

    def finish_target(stage, model, use_wab, res, extra_cfg):
        tdir = out / stage
        exp = export_target(model, use_wab, tdir, names[stage], tok, st, suite, ref_image, ref_instr, log, ref_proprio)
        res["parity"] = exp["parity"]
        write_json(tdir / "training_config.json", stage_cfg(stage, extra_cfg))
        write_json(tdir / "training_log.json", {"stage": stage, "name": names[stage], "data_sha256": data["data_sha256"],
                                                **res, "vae": r_vae if use_wab else None})
        exp["embed_table"] = model.lm.model.embed_tokens.weight.detach().numpy().copy()
        summary["stages"][stage] = {k: v for k, v in res.items() if k not in ("history", "source_training_log")}
        return exp

    # ---------------------------------------------------------------- 2. AR target
    torch.manual_seed(args.seed)
    ar = TinyVLA(d)
    if targets_dir is not None:
        common["targets_from"] = summary["targets_from"] = {"dir": str(targets_dir)}
    if init_dir is not None:
        key = "init_from" if frozen_dir is None else "ar_target_from"
        loaded = (load_widened_weights(ar, init_dir, log, noise=args.widen_noise, seed=args.seed) if widen
                  else load_target_weights(ar, init_dir, log))
        common[key] = {**loaded, "dir": str(init_dir),
                       "decoder_sha256": sha256_file(init_dir / "decoder_model_merged.onnx"),
                       "norm_stats": ("from the init model's manifest" if norm_mode == "init"
                                      else "re-fitted on this run's training actions (--norm-stats data)")}
        summary[key] = common[key]
    if d.proprio_dim:  # the state's standardization: from the init export when it had one, else these demos'
        if init_dir is not None and saved_dims(init_dir).proprio_dim:
            src = f"{init_dir} (warm start)"
        else:
            ar.vision.proprio.set_stats(train.proprio.mean(0), train.proprio.std(0))
            src = "this run's training frames (mean, std)"
        common["proprio"] = summary["proprio"] = {
            **{k: v for k, v in pspec.items()}, "dim": d.proprio_dim, "standardization_from": src,
            "center": ar.vision.proprio.center.tolist(), "scale": ar.vision.proprio.scale.tolist()}
        log(f"proprio: {pspec['hdf5']} [{d.proprio_dim}], center {common['proprio']['center']}, "
            f"scale {common['proprio']['scale']} ({src})")
    if frozen_dir is not None:  # the AR target as is: evaluated on this run's data, exported again, not trained
        log(f"ar_target: {frozen_dir} as is ({flag}): no AR training; its budget share goes to the other stages")
        ar.requires_grad_(False)
        r_ar, ar_avg = frozen_ar_result(ar, train, held, frozen_dir), None
        log(f"ar_target: held-out {r_ar['heldout']}")
        ar_cfg = {"trainable": "none: the exported AR target of --ar-target-from, unchanged",
                  "source_training_config": json.loads((frozen_dir / "training_config.json").read_text())}
    else:
        r_ar, ar_avg = train_ar_target(ar, train, held, stage_clock("ar_target"), log, args.batch, args.lr,
                                       args.augment_shift, ema=args.ema, amp=args.autocast, seed=args.seed)
        ar_cfg = {"trainable": "vision encoder + projector + Llama (all)",
                  "lr": args.lr, "batch": args.batch, "loss": "L_action (CE on the 7 action tokens, HL-Gauss soft labels when label_sigma_bins > 0; + EOS with --eos-loss)",
                  "eos_loss": EOS_LOSS, "label_sigma_bins": LABEL_SIGMA_BINS,
                  "input_token_noise": INPUT_TOKEN_NOISE, "autocast": args.autocast,
                  "ema": ({"decay": args.ema, "weights": "exponential moving average of the trainable weights (WeightEma)"}
                          if ar_avg is not None else None)}
    if ar_avg is not None:  # the paired control first: the same run's last weights, unaveraged
        ar_avg.swap()
        raw = {k: v for k, v in r_ar.items() if k not in ("heldout", "train_eval", "ema")} | r_ar["ema"]["raw"]
        raw_exp = export_target(ar, False, out / "ar_target_raw", names["ar_target"] + "-raw", tok, st, suite,
                                ref_image, ref_instr, log, ref_proprio)
        raw["parity"] = raw_exp["parity"]
        write_json(out / "ar_target_raw" / "training_config.json",
                   stage_cfg("ar_target", {**ar_cfg, "name": names["ar_target"] + "-raw",
                                           "ema": {"decay": args.ema, "weights": "the last weights, NOT averaged: "
                                                   "the paired control of ar_target (same run, same steps)"}}))
        write_json(out / "ar_target_raw" / "training_log.json",
                   {"stage": "ar_target", "name": names["ar_target"] + "-raw", "data_sha256": data["data_sha256"], **raw})
        summary["stages"]["ar_target_raw"] = {k: v for k, v in raw.items() if k != "history"}
        ar_avg.swap()
    ar_exp = finish_target("ar_target", ar, False, r_ar, ar_cfg)
    if frozen_dir is not None:
        same = sha256_file(out / "ar_target" / "decoder_model_merged.onnx") == common["ar_target_from"]["decoder_sha256"]
        log(f"ar_target: exported again from {frozen_dir}; decoder_model_merged.onnx byte-identical to the source: {same}")

    def finish_run(**extra):
        summary.update(stage_train_seconds=stage_train_s, seconds_total=round(time.time() - t_start, 1), **extra)
        write_json(out / "pipeline_summary.json", summary)
        log(f"pipeline{' (--ar-only)' if args.ar_only else ''} done in {summary['seconds_total']:.0f} s (budget {budget:.0f} s)")
        return summary

    if args.ar_only:
        return finish_run(ar_only=True)

    # ---------------------------------------------------------------- 3. WA target + ablation
    wa_cfg = {"base": names["ar_target"], "trainable": "WAB (phi_tok, 4-layer VideoEncoder, f_bias; VAE frozen) + LoRA",
              "lora": {"r": args.lora_r, "alpha": 2 * args.lora_r, "targets": "q,k,v,o,gate,up,down", "merged_for_export": True},
              "lr": args.lr_wa, "batch": args.batch, "video_head": "residual MLP: Z_t + MLP(U_t), last layer zero-init (training only)",
              "input_token_noise": INPUT_TOKEN_NOISE, "autocast": args.autocast}
    if targets_dir is not None:  # the WA target as is (exported again: the drafter's reference needs it)
        src = targets_dir / "wa_target"
        wa, wa_load = load_wa_target(d, src, log)
        r_wa = frozen_ar_result(wa, train, held, src, use_wab=True)
        log(f"wa_target: {src} as is (--targets-from): held-out {r_wa['heldout']}")
        ve = ((r_wa["source_training_log"] or {}).get("video_eval") or {}).get("heldout", {})
        wa_exp = finish_target("wa_target", wa, True, r_wa, {
            "trainable": "none: the exported WA target of --targets-from, unchanged", "targets_from": {**wa_load, "dir": str(src)},
            "source_training_config": json.loads((src / "training_config.json").read_text())})
        for f in ("decoder_model_merged.onnx", "world_bias.onnx"):
            same = sha256_file(out / "wa_target" / f) == sha256_file(src / f)
            log(f"wa_target: exported again from {src}; {f} byte-identical to the source: {same}")
        ab = targets_dir / "wa_novideo_target"
        if ab.is_dir():  # no drafter uses it: copied
            shutil.rmtree(out / "wa_novideo_target", ignore_errors=True)
            shutil.copytree(ab, out / "wa_novideo_target")
            log(f"wa_novideo_target: copied from {ab} (--targets-from)")
    else:
        wa, wa_peft = make_wa(ar, vae, d, args.seed + 10, args.lora_r)
        r_wa, _ = train_wa_target(wa, wa_peft, train, held, stage_clock("wa_target"), log, args.batch,
                                  args.lr_wa, LAMBDA_VIDEO, "wa_target", args.augment_shift, amp=args.autocast,
                                  seed=args.seed)
        ve = r_wa.get("video_eval", {}).get("heldout", {})
        if ve:
            log(f"HELD-OUT next-frame latent MSE: WA video head {ve['video_mse_model']:.6f} vs predict-current-frame "
                f"{ve['video_mse_copy_baseline']:.6f} (ratio {ve['ratio_model_over_baseline']:.4f}, below baseline: {ve['model_below_baseline']})")
        wa_exp = finish_target("wa_target", wa, True, r_wa, {**wa_cfg, "loss": f"L_action + {LAMBDA_VIDEO} * L_video"})
        wn, wn_peft = make_wa(ar, vae, d, args.seed + 10, args.lora_r)
        r_wn, _ = train_wa_target(wn, wn_peft, train, held, stage_clock("wa_novideo_target"), log, args.batch,
                                  args.lr_wa, 0.0, "wa_novideo_target", args.augment_shift, amp=args.autocast,
                                  seed=args.seed)
        finish_target("wa_novideo_target", wn, True, r_wn, {**wa_cfg, "loss": "L_action only (ablation: WAB without the video loss)",
                                                             "video_head": None})

    # ---------------------------------------------------------------- 4. drafters
    for stage, target, use_wab, texp, tname in (("drafter_ar", ar, False, ar_exp, names["ar_target"]),
                                                 ("drafter_wa", wa, True, wa_exp, names["wa_target"])):
        torch.manual_seed(args.seed + 20)
        dr = Drafter(d, target.lm)
        window = getattr(args, "drafter_prompt_window", None)
        r_dr = train_drafter(dr, target, use_wab, train, held, stage_clock(stage), log,
                             args.batch_drafter, args.lr_drafter, stage, window=window, seed=args.seed)
        ddir = out / stage
        r_dr["parity"] = export_drafter(dr, d, ddir, names[stage], tname, texp, tok, log, window=window)
        write_json(ddir / "training_config.json", stage_cfg(stage, {
            "target": tname, "loss": "KL(p_target || q_draft) on the action rows (EAGLE alignment, docs/MODEL_CONTRACT.md 6.6)",
            "lr": args.lr_drafter, "batch": args.batch_drafter, "world_aware_prefill": use_wab,
            "prompt_window": window}))
        write_json(ddir / "training_log.json", {"stage": stage, "name": names[stage], "target": tname,
                                                "data_sha256": data["data_sha256"], **r_dr})
        summary["stages"][stage] = {k: v for k, v in r_dr.items() if k != "history"}

    return finish_run(video_heldout=ve)


def parser():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", nargs="+", required=True, help="HDF5 files or directories (searched recursively)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--budget-minutes", type=float, default=180.0, help="total wall-clock budget (default ~3 h on 2 cores)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seeds the models' initialisation and every stage's batch order, augmentation and "
                         "input noise (stage_rng); 0 reproduces every committed run")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--unnorm-key", default=None, help="norm_stats key (default: the suite name in the demos)")
    ap.add_argument("--heldout-per-task", type=int, default=1, help="demos held out per task file")
    ap.add_argument("--max-steps", type=int, default=None, help="cap steps per stage (smoke tests)")
    ap.add_argument("--init-from", default=None, metavar="DIR",
                    help="warm start: an exported target directory (e.g. a previous run's ar_target) whose "
                         "weights start the AR stage, read from its ONNX files and checked against its "
                         "reference; its model dimensions are kept, and its action norm_stats unless --norm-stats data")
    ap.add_argument("--ar-target-from", default=None, metavar="DIR",
                    help="the AR target is this exported AR target as is (no AR training; weights read from its "
                         "ONNX files and checked against its reference, its norm_stats kept): the run trains the "
                         "VAE, the WA arms and the drafters on it, the AR stage's budget share split among them")
    ap.add_argument("--targets-from", default=None, metavar="DIR",
                    help="every target is taken as is from DIR, a pipeline output (DIR/ar_target, DIR/wa_target; "
                         "weights read from their ONNX files and checked against their references, exported again "
                         "into --out; DIR/wa_novideo_target copied): the run trains only the two drafters, which "
                         "share the whole budget (e.g. a drafter that got too few steps in its set's run)")
    ap.add_argument("--widen", action="store_true",
                    help="with --init-from: the init export may be narrower, by one integer factor in hidden size, "
                         "MLP width, heads and key/value heads (head size, depth, vision encoder equal): its weights "
                         "are tiled so the wide model starts with the same logits (checked against its reference), "
                         "then perturbed by --widen-noise to break the copies' symmetry")
    ap.add_argument("--widen-noise", type=float, default=0.001, metavar="R",
                    help="with --widen: Gaussian noise of R times each tiled tensor's standard deviation (default 0.001; the log and training_config.json record how far it moved the reference logits)")
    ap.add_argument("--norm-stats", choices=["init", "data"], default="init",
                    help="with --init-from: init keeps the init model's q01/q99 (its action tokens keep their "
                         "meaning; actions outside clip to the end bins); data re-fits them on this run's "
                         "training actions (e.g. DAgger labels with a wider range than the demos)")
    ap.add_argument("--eos-loss", action="store_true", help="also train the EOS label after the 7 action tokens")
    ap.add_argument("--ar-only", action="store_true",
                    help="train and export only the AR target, with the whole budget (fitting experiments)")
    g = ap.add_argument_group("model size")
    g.add_argument("--image", type=int, default=128)
    g.add_argument("--patch", type=int, default=None,
                   help="vision patch size (default image/8: 64 image tokens); image/patch squared image tokens")
    g.add_argument("--token-merge", type=int, default=1,
                   help="merge k x k neighbouring patches into one image token after the vision block "
                        "(2: 16 image tokens instead of 64, a decoder step ~half as long)")
    g.add_argument("--hidden", type=int, default=128)
    g.add_argument("--layers", type=int, default=6)
    g.add_argument("--heads", type=int, default=4)
    g.add_argument("--kv-heads", type=int, default=2)
    g.add_argument("--intermediate", type=int, default=384)
    g.add_argument("--vision-width", type=int, default=96)
    g.add_argument("--proprio", choices=list(PROPRIO_INPUTS), default="none",
                   help="robot state given to the target beside the image (added to every image token by a "
                        "zero-initialized MLP; vision_encoder.onnx gets a 'proprio' input, the manifest a 'proprio' "
                        "key): gripper = the two finger joint positions (obs/gripper_states, robosuite "
                        "robot0_gripper_qpos); none = image only (every model before it)")
    g.add_argument("--vision-stem", choices=["patch", "conv"], default="patch",
                   help="patch: one 16x16 conv per patch (ViT); conv: 3x3 stride-2 conv stack to the same grid")
    g.add_argument("--vae-channels", type=int, default=4)
    g.add_argument("--wab-width", type=int, default=32)
    g.add_argument("--lora-r", type=int, default=8)
    g = ap.add_argument_group("optimization")
    g.add_argument("--batch", type=int, default=32)
    g.add_argument("--batch-vae", type=int, default=32)
    g.add_argument("--batch-drafter", type=int, default=32)
    g.add_argument("--lr", type=float, default=2e-3)
    g.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="export the AR target as an exponential moving average of its weights with this decay "
                        "(e.g. 0.999; 0 = off, the last weights); the last weights go to ar_target_raw/ beside it")
    g.add_argument("--autocast", choices=AUTOCAST_CHOICES, default="off",
                   help="precision of the target stages' training forward passes: bf16 = torch.autocast with bfloat16 "
                        "(faster on CPUs with AMX / AVX-512 BF16; weights, optimizer, losses, evaluation and export stay "
                        "float32; the VAE and drafters always train in float32)")
    g.add_argument("--warmup-steps", type=int, default=50, help="linear LR warm-up per stage")
    g.add_argument("--augment-shift", type=int, default=4,
                   help="random image translation (pixels) while training the targets; 0 = off")
    g.add_argument("--dagger-fail-max-steps", type=int, default=None, metavar="N",
                   help="keep only the first N steps of each failed DAgger rollout (wasd_eval.dagger files)")
    g.add_argument("--labels", choices=["expert", "executed"], default="expert",
                   help="expert: the noise-free expert_actions where the demos have them (DART); executed: actions")
    g.add_argument("--label-sigma-bins", type=float, default=LABEL_SIGMA_BINS,
                   help="HL-Gauss soft action labels: Gaussian width in bins (0 = one-hot token CE)")
    g.add_argument("--input-token-noise", type=float, default=INPUT_TOKEN_NOISE_DEFAULT,
                   help="AR and WA targets: replace each fed-back action token (decoder input, not label) "
                        "by a random action token with this probability")
    g.add_argument("--lr-wa", type=float, default=2e-3)
    g.add_argument("--lr-vae", type=float, default=2e-3)
    g.add_argument("--lr-drafter", type=float, default=2e-3)
    g.add_argument("--drafter-prompt-window", type=int, default=None, metavar="K",
                   help="the drafters attend to the last K rows of the prompt only (manifest prompt_window): "
                        "their prefill per action costs K rows instead of the whole prompt's (default: the whole prompt)")
    return ap


def main(argv=None):
    import sys

    ap = parser()
    args = ap.parse_args(argv)
    try:
        make_dims(args)
    except ValueError as e:  # before anything is written
        ap.error(str(e))
    try:
        check_run_args(args)
    except ValueError as e:
        ap.error(str(e))
    args.command_line = "python -m wasd_train.pipeline " + " ".join(sys.argv[1:] if argv is None else argv)
    logf = Path(args.out) / "pipeline.log"
    logf.parent.mkdir(parents=True, exist_ok=True)
    fh = open(logf, "w")  # this run's log only: every other file of --out is rewritten too

    def log(msg):
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        print(line, flush=True)
        fh.write(line + "\n")
        fh.flush()

    run(args, log)


if __name__ == "__main__":
    main()
