"""Frames and instructions for drafter distillation, read from what a user has:

* a folder with ``observations.json`` (``wasd-observations/1``, the format ``wasd bench`` reads:
  ``{"format", "observations": [{"image": PNG path relative to the file, "instruction", "step",
  "proprio"?, "episode"?}]}``);
* LIBERO-layout HDF5 demonstrations (one ``.hdf5`` file or a folder of them): ``data/demo_N/obs/
  agentview_rgb`` frames ``[T, H, W, 3]`` uint8, the instruction from ``data.attrs["instruction"]``
  (``wasd_sim.collect``), else ``data.attrs["problem_info"]["language_instruction"]`` (LIBERO's
  own files), else the file name (``pick_up_the_bowl_demo.hdf5`` -> ``pick up the bowl``). LIBERO
  stores the agent view upside down and OpenVLA's LIBERO fine-tunes see it rotated by 180 degrees,
  so frames are rotated unless the file says it already did (``image_rotated_180``).

No labels are read: the drafter is distilled from the target's own outputs on these frames.
Also the runtime's image resize (``resize_bilinear``, as ``crates/onnx/src/image.rs`` does it) so
that the training inputs are the ones ``wasd`` feeds the target."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """Frames that cannot be read (missing files, unknown layout, bad entries)."""


@dataclass
class Frame:
    image: np.ndarray  # [H, W, 3] uint8 RGB, as stored (resized to the target's size later)
    instruction: str
    group: str  # the episode it belongs to: held-out splits keep episodes whole
    source: str  # where it came from, for the report
    proprio: np.ndarray | None = None  # robot state for targets that declare ``proprio``


def load_frames(path: Path, stride: int = 1, max_frames: int | None = None, image_key: str = "obs/agentview_rgb",
                proprio_key: str | None = None, rotate_180: bool | None = None) -> list[Frame]:
    """Every ``stride``-th frame of every episode under ``path`` (an ``observations.json`` folder,
    an ``.hdf5`` file or a folder of them), then at most ``max_frames`` spread evenly over them."""
    path = Path(path)
    if stride < 1:
        raise DataError(f"stride must be >= 1, got {stride}")
    if path.is_dir() and (path / "observations.json").exists():
        frames = read_observations(path)[::stride]
    elif path.suffix in (".hdf5", ".h5") or (path.is_dir() and any(path.rglob("*.hdf5"))):
        files = sorted(path.rglob("*.hdf5")) if path.is_dir() else [path]
        frames = [f for p in files for f in read_hdf5(p, stride, image_key, proprio_key, rotate_180)]
    elif not path.exists():
        raise DataError(f"{path} does not exist")
    else:
        raise DataError(f"{path}: expected a folder with observations.json, an .hdf5 file or a folder of .hdf5 files")
    if not frames:
        raise DataError(f"{path}: no frames")
    if max_frames is not None and len(frames) > max_frames:
        keep = np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(np.int64))
        frames = [frames[i] for i in keep]
    return frames


def read_observations(folder: Path) -> list[Frame]:
    from PIL import Image

    f = folder / "observations.json"
    try:
        doc = json.loads(f.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"{f}: {e}") from e
    if not isinstance(doc, dict) or doc.get("format") != "wasd-observations/1":
        raise DataError(f"{f}: format is not wasd-observations/1")
    out = []
    for i, o in enumerate(doc.get("observations", [])):
        if not isinstance(o, dict) or not isinstance(o.get("image"), str) or not isinstance(o.get("instruction"), str):
            raise DataError(f"{f}: observation {i} needs an image path and an instruction")
        p = folder / o["image"]
        try:
            img = np.asarray(Image.open(p).convert("RGB"), dtype=np.uint8)
        except OSError as e:
            raise DataError(f"{f}: observation {i}: {e}") from e
        pr = o.get("proprio")
        out.append(Frame(img, o["instruction"], str(o.get("episode", o["image"])), f"{folder.name}/{o['image']}",
                         None if pr is None else np.asarray(pr, np.float32)))
    return out


def instruction_of(path: Path, attrs) -> str:
    """The instruction of a LIBERO-layout file (see the module docstring for the order)."""
    for key in ("instruction", "language"):
        if key in attrs and str(attrs[key]).strip():
            return str(attrs[key])
    if "problem_info" in attrs:
        try:
            text = json.loads(attrs["problem_info"]).get("language_instruction", "")
        except (TypeError, ValueError, AttributeError):
            text = ""
        if str(text).strip():
            return str(text)
    name = re.sub(r"_demo$", "", path.stem)
    name = re.sub(r"^([A-Z]+_)+SCENE\d+_", "", name)  # LIBERO-10/90 file prefixes (KITCHEN_SCENE3_...)
    return name.replace("_", " ")


def read_hdf5(path: Path, stride: int, image_key: str, proprio_key: str | None, rotate_180: bool | None) -> list[Frame]:
    import h5py

    out = []
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: {e}") from e
    with f:
        if "data" not in f:
            raise DataError(f"{path}: no `data` group (LIBERO layout: data/demo_N/{image_key})")
        data = f["data"]
        instr = instruction_of(path, data.attrs)
        rotate = (not bool(data.attrs.get("image_rotated_180", False))) if rotate_180 is None else rotate_180
        demos = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        for k in demos:
            g = data[k]
            if image_key not in g:
                raise DataError(f"{path}: {k} has no {image_key}")
            ds = g[image_key]
            if ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8:
                raise DataError(f"{path}: {k}/{image_key} is {ds.dtype} {list(ds.shape)}, expected uint8 [T, H, W, 3]")
            idx = np.arange(0, ds.shape[0], stride)
            imgs = ds[()][idx]
            if rotate:
                imgs = imgs[:, ::-1, ::-1]
            state = None
            if proprio_key is not None:
                if proprio_key not in g:
                    raise DataError(f"{path}: {k} has no {proprio_key} (the target takes proprio)")
                state = np.asarray(g[proprio_key][()], np.float32).reshape(ds.shape[0], -1)[idx]
            for j, t in enumerate(idx):
                out.append(Frame(np.ascontiguousarray(imgs[j]), instr, f"{path.name}/{k}", f"{path.name}/{k}/{t}",
                                 None if state is None else state[j]))
    return out


def split_heldout(frames: list[Frame], fraction: float, seed: int = 0) -> tuple[list[Frame], list[Frame]]:
    """A seeded split by episode: about ``fraction`` of the groups held out (at least one when
    there are two or more and ``fraction`` > 0)."""
    groups = sorted({f.group for f in frames})
    n_held = int(round(fraction * len(groups)))
    if fraction > 0 and len(groups) > 1:
        n_held = min(max(n_held, 1), len(groups) - 1)
    held = set(np.random.default_rng(seed).permutation(len(groups))[:n_held].tolist())
    held_names = {groups[i] for i in held}
    return [f for f in frames if f.group not in held_names], [f for f in frames if f.group in held_names]


def resize_bilinear(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """``[H, W, 3]`` uint8 -> ``[h, w, 3]`` float32 on the 0..255 scale, the runtime's resize:
    half-pixel centres, clamped at the border, no antialiasing."""
    src = img.astype(np.float32)
    hh, ww = img.shape[:2]
    if (hh, ww) == (h, w):
        return src
    fy = np.maximum((np.arange(h, dtype=np.float32) + np.float32(0.5)) * np.float32(hh / h) - np.float32(0.5), 0)
    fx = np.maximum((np.arange(w, dtype=np.float32) + np.float32(0.5)) * np.float32(ww / w) - np.float32(0.5), 0)
    y0 = np.minimum(fy.astype(np.int64), hh - 1)
    x0 = np.minimum(fx.astype(np.int64), ww - 1)
    y1, x1 = np.minimum(y0 + 1, hh - 1), np.minimum(x0 + 1, ww - 1)
    ly, lx = (fy - y0)[:, None, None], (fx - x0)[None, :, None]
    top = src[y0][:, x0] * (1 - lx) + src[y0][:, x1] * lx
    bot = src[y1][:, x0] * (1 - lx) + src[y1][:, x1] * lx
    return (top * (1 - ly) + bot * ly).astype(np.float32)
