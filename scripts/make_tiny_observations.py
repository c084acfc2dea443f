#!/usr/bin/env python3
"""Writes fixtures/observations/tiny/: the tiny fixture's reference image (obs_00) and seeded
shifted/noisy copies of it, with LIBERO-Object-style instructions, for `wasd bench`.

Run with a Python that has numpy and safetensors (e.g. .venv-train/bin/python):
    python scripts/make_tiny_observations.py
"""
import json
import struct
import zlib
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fixtures/observations/tiny"


def write_png(path, a):
    h, w, _ = a.shape
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))

    def chunk(t, data):
        c = struct.pack(">I", len(data)) + t + data
        return c + struct.pack(">I", zlib.crc32(t + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))
    path.write_bytes(png)


def main():
    img = load_file(str(ROOT / "fixtures/tiny/reference.safetensors"))["image"]
    rng = np.random.default_rng(0)
    instr = ["pick up the alphabet soup and place it in the basket",
             "pick up the cream cheese and place it in the basket",
             "pick up the black bowl between the plate and the ramekin and place it on the plate",
             "pick up the ketchup and place it in the basket"]
    OUT.mkdir(parents=True, exist_ok=True)
    obs = []
    for i in range(8):
        a = img.astype(np.int16)
        if i:
            shift = rng.integers(-6, 7, size=2)
            a = np.roll(a, shift, axis=(0, 1)) + rng.integers(-12, 13, size=a.shape)
        a = np.clip(a, 0, 255).astype(np.uint8)
        name = f"obs_{i:02d}.png"
        write_png(OUT / name, a)
        obs.append({"image": name, "instruction": instr[i % 4], "step": i})
    meta = {"format": "wasd-observations/1",
            "source": "the tiny fixture's reference image (obs_00) and seeded shifts/noise of it; "
                      "regenerate with scripts/make_tiny_observations.py",
            "observations": obs}
    (OUT / "observations.json").write_text(json.dumps(meta, indent=1))


if __name__ == "__main__":
    main()
