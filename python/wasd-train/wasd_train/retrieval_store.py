"""Builds a HeiSD retrieval store (`.wret`, see crates/verifiers/src/retrieval.rs) from LIBERO
demonstrations (HDF5 written by `wasd_sim.collect`) and a target model directory.

Each demonstration step becomes one entry:
  key      = mean over patches of the target's (world-biased, if the model has a WAB and
             --world-bias is given) patch embeddings of the step's frame — the Rust
             `RetrievalDrafter`'s default key (`KeySource::MeanPatch`);
  tokens   = the step's action and the next `--lookahead` actions (clamped at the end of the
             demo), each as 7 OpenVLA action tokens with the model's normalization statistics;
  feature  = none (use `skip_feature = "key"` in the drafter config for verify-skip).

With ``--collections task`` (the default) the store has one named collection per task: the
instruction of each HDF5 file (its ``data`` group's ``instruction`` attribute, else the file name
without ``_demo.hdf5``, underscores as spaces), so a drafter with ``[drafter.retrieval] scope =
"task"`` searches only the entries of the task it is asked about, as HeiSD does (format version
2); ``--collections none`` writes a version-1 store without them.

Actions in the HDF5 use the environment convention (gripper -1 open / +1 close); they are
mapped to OpenVLA's dataset convention (gripper in [0, 1], 1 = open) before tokenization,
which is what the Rust codec plus LIBERO post-processing invert.

    python -m wasd_train.retrieval_store --model models/libero_object/wa_target \
        --demos data/libero/libero_object/*.hdf5 --out stores/libero_object.wret --world-bias

Only numpy, h5py and onnxruntime are needed (no torch).
"""
from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path

import numpy as np

MAGIC = b"WASDRET1"
VERSION = 1  # no collections
VERSION_COLLECTIONS = 2
_ASCII_LOWER = str.maketrans("ABCDEFGHIJKLMNOPQRSTUVWXYZ", "abcdefghijklmnopqrstuvwxyz")


def fold(name: str) -> str:
    """How the Rust store compares collection names: outer whitespace and ASCII case ignored."""
    return name.strip().translate(_ASCII_LOWER)


def resize_bilinear(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Half-pixel bilinear resize, the same arithmetic as wasd-onnx's `preprocess`."""
    ih, iw, _ = img.shape
    if (ih, iw) == (h, w):
        return img.astype(np.float32)
    x = img.astype(np.float32)
    fy = np.maximum((np.arange(h, dtype=np.float32) + 0.5) * (ih / h) - 0.5, 0.0)
    fx = np.maximum((np.arange(w, dtype=np.float32) + 0.5) * (iw / w) - 0.5, 0.0)
    y0 = np.minimum(fy.astype(np.int64), ih - 1)
    x0 = np.minimum(fx.astype(np.int64), iw - 1)
    y1 = np.minimum(y0 + 1, ih - 1)
    x1 = np.minimum(x0 + 1, iw - 1)
    ly = (fy - y0)[:, None, None]
    lx = (fx - x0)[None, :, None]
    top = x[y0][:, x0] * (1 - lx) + x[y0][:, x1] * lx
    bot = x[y1][:, x0] * (1 - lx) + x[y1][:, x1] * lx
    return top * (1 - ly) + bot * ly


def pixel_values(img: np.ndarray, spec: dict) -> np.ndarray:
    x = resize_bilinear(img, spec["height"], spec["width"]) * float(spec.get("rescale", 1 / 255))
    x = (x - np.asarray(spec["mean"], np.float32)) / np.asarray(spec["std"], np.float32)
    return x.transpose(2, 0, 1)[None].astype(np.float32)


class OpenVlaCodec:
    """OpenVLA's 256-bin tokenizer with a vocabulary base (numpy, float64)."""

    def __init__(self, vocab_base: int, bins: int, q01, q99, mask):
        self.base = vocab_base
        self.edges = np.linspace(-1.0, 1.0, bins)
        self.q01 = np.asarray(q01, np.float64)
        self.q99 = np.asarray(q99, np.float64)
        self.mask = np.asarray(mask, bool)

    def encode(self, a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, np.float64).copy()
        n = np.where(self.q99 == self.q01, 0.0,
                     np.clip(2 * (a - self.q01) / (self.q99 - self.q01 + 1e-8) - 1, -1, 1))
        a = np.where(self.mask, n, a)
        return (self.base - np.digitize(np.clip(a, -1, 1), self.edges)).astype(np.uint32)


def env_to_dataset_gripper(actions: np.ndarray) -> np.ndarray:
    """-1 open / +1 close  →  1 open / 0 close."""
    out = np.asarray(actions, np.float64).copy()
    out[:, 6] = (1.0 - np.clip(out[:, 6], -1, 1)) / 2.0
    return out


def write_store(path: Path, keys: np.ndarray, tokens: np.ndarray, lookahead: int,
                collections: list[str] | None = None, collection_ids: np.ndarray | None = None) -> None:
    """Writes the documented layout: version 1, or version 2 when ``collections`` (names) are
    given, with ``collection_ids[i]`` the collection of entry ``i``."""
    n, dim = keys.shape
    tpa = tokens.shape[1] // (1 + lookahead)
    if collections:
        ids = np.asarray(collection_ids, np.int64)
        if ids.shape != (n,) or ids.min() < 0 or ids.max() >= len(collections):
            raise ValueError("every entry needs a collection index below the number of collections")
        folded = [fold(c) for c in collections]
        if len(set(folded)) != len(folded):
            raise ValueError(f"collection names repeat (ASCII case and outer spaces ignored): {collections}")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(MAGIC)
        f.write(struct.pack("<IIIIIQ", VERSION_COLLECTIONS if collections else VERSION, dim, tpa, lookahead, 0, n))
        if collections:
            f.write(struct.pack("<I", len(collections)))
            for name in collections:
                raw = name.encode("utf-8")
                f.write(struct.pack("<I", len(raw)) + raw)
        for i, (k, t) in enumerate(zip(keys.astype("<f4"), tokens.astype("<u4"))):
            if collections:
                f.write(struct.pack("<I", int(ids[i])))
            f.write(k.tobytes())
            f.write(t.tobytes())


def read_header(path: Path) -> dict:
    with open(path, "rb") as f:
        assert f.read(8) == MAGIC, "not a .wret store"
        version, dim, tpa, look, feat, n = struct.unpack("<IIIIIQ", f.read(28))
        out = dict(version=version, key_dim=dim, tokens_per_action=tpa, lookahead=look,
                   feature_dim=feat, entries=n)
        if version == VERSION_COLLECTIONS:
            (count,) = struct.unpack("<I", f.read(4))
            names = []
            for _ in range(count):
                (length,) = struct.unpack("<I", f.read(4))
                names.append(f.read(length).decode("utf-8"))
            out["collections"] = names
    return out


def task_name(data, file: Path) -> str:
    """A demo file's task: its instruction attribute, else its LIBERO file name as words."""
    instr = str(data.attrs.get("instruction", data.attrs.get("language", ""))).strip()
    if instr:
        return instr
    stem = file.name.removesuffix(".hdf5").removesuffix("_demo")
    return stem.replace("_", " ")


# the demos' HDF5 key of each proprio input a manifest may name (wasd_train.pipeline.PROPRIO_INPUTS)
PROPRIO_HDF5 = {"gripper_qpos": "obs/gripper_states"}


def build(model_dir: Path, demo_files: list[Path], out: Path, unnorm_key: str | None,
          lookahead: int = 3, world_bias: bool = False, max_demos: int | None = None,
          demos_per_file: int | None = None, collections: str = "task") -> dict:
    import h5py
    import onnxruntime as ort

    m = json.loads((model_dir / "manifest.json").read_text())
    spec = m["image"]
    act = m["action"]
    key = unnorm_key or act.get("default_unnorm_key")
    stats = act["norm_stats"][key]
    codec = OpenVlaCodec(act["vocab_base"], act.get("bins", 256), stats["q01"], stats["q99"],
                         stats.get("mask", [True] * act["dims"]))
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    vision = ort.InferenceSession(str(model_dir / m["files"]["vision_encoder"]), so)
    proprio = m.get("proprio")  # the robot state the keys' vision pass needs (docs/MODEL_CONTRACT.md)
    if proprio is not None and proprio.get("name") not in PROPRIO_HDF5:
        raise ValueError(f"{model_dir}: proprio {proprio.get('name')!r} has no demo key here (known: {sorted(PROPRIO_HDF5)})")
    wab = None
    if world_bias:
        wab = ort.InferenceSession(str(model_dir / m["files"]["world_bias"]), so)
    if collections not in ("task", "none"):
        raise ValueError(f"collections must be 'task' or 'none', not {collections!r}")
    keys, toks, ids, tasks = [], [], [], []
    demos = 0
    for file in demo_files:
        with h5py.File(file, "r") as h:
            data = h["data"]
            task = task_name(data, Path(file))
            folded = [fold(n) for n in tasks]
            if fold(task) not in folded:
                tasks.append(task)
                folded.append(fold(task))
            cid = folded.index(fold(task))
            names = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
            for name in names[:demos_per_file]:
                if max_demos is not None and demos >= max_demos:
                    break
                demos += 1
                d = data[name]
                frames = d["obs/agentview_rgb"][()]
                # the noise-free expert labels where the demo has them (the targets are trained on them)
                actions = env_to_dataset_gripper(d["expert_actions" if "expert_actions" in d else "actions"][()])
                t_all = np.stack([codec.encode(a) for a in actions])
                state = None
                if proprio is not None:
                    hkey = PROPRIO_HDF5[proprio["name"]]
                    if hkey not in d:
                        raise ValueError(f"{file}: {name} has no {hkey} (the target takes proprio {proprio['name']})")
                    state = d[hkey][()].astype(np.float32)
                for t in range(len(actions)):
                    pv = pixel_values(frames[t], spec)
                    feed = {"pixel_values": pv} | ({"proprio": state[t][None]} if state is not None else {})
                    feats = vision.run(["image_features"], feed)[0][0]
                    if wab is not None:
                        feats = feats + wab.run(["world_bias"], {"pixel_values": pv})[0][0]
                    keys.append(feats.mean(0))
                    idx = [min(t + j, len(actions) - 1) for j in range(lookahead + 1)]
                    toks.append(np.concatenate([t_all[i] for i in idx]))
                    ids.append(cid)
    if not keys:
        raise SystemExit("no demonstrations found")
    # a collection no entry landed in (its file's demos came after --max-demos) is left out
    used = sorted(set(ids))
    remap = {c: i for i, c in enumerate(used)}
    scoped = collections == "task"
    write_store(out, np.stack(keys), np.stack(toks), lookahead,
                [tasks[c] for c in used] if scoped else None,
                np.asarray([remap[c] for c in ids]) if scoped else None)
    return dict(read_header(out), demos=demos, files=[str(f) for f in demo_files],
                model=m["name"], unnorm_key=key, world_bias=world_bias)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="target model directory")
    p.add_argument("--demos", type=Path, nargs="+", required=True, help="HDF5 demonstration files")
    p.add_argument("--out", type=Path, required=True, help="output .wret file")
    p.add_argument("--unnorm-key", default=None)
    p.add_argument("--lookahead", type=int, default=3)
    p.add_argument("--world-bias", action="store_true", help="add the model's world bias to the patches")
    p.add_argument("--max-demos", type=int, default=None, help="in all")
    p.add_argument("--demos-per-file", type=int, default=None,
                   help="the first N demos of each task file (keeps a store over many tasks small)")
    p.add_argument("--collections", choices=["task", "none"], default="task",
                   help="one named collection per task (the instruction; for scope = \"task\" "
                        "drafters; format version 2), or none (version 1)")
    a = p.parse_args()
    info = build(a.model, a.demos, a.out, a.unnorm_key, a.lookahead, a.world_bias, a.max_demos,
                 a.demos_per_file, a.collections)
    print(json.dumps(info, indent=1))


if __name__ == "__main__":
    main()
