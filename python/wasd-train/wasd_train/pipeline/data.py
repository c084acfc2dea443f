"""The data stage: LIBERO-layout HDF5 demonstrations (``wasd_sim.collect``) read into episodes, split
into training and held-out demos, their actions converted to OpenVLA's dataset convention and
normalized (q01/q99, the gripper masked), and flattened into ``Frames``; also the model dimensions
from the command line (``make_dims``) and the robot-state inputs (``PROPRIO_INPUTS``)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from .. import codec
from ..onnx_contract import MEAN, STD
from ..models import TinyDims
from ..tiny_tokenizer import VOCAB_BASE, encode_prompt
from .common import ACTION_DIMS, sha256_file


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
    step that fitted one task worse; docs/RESULTS.md). The VAE latent grid stays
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
