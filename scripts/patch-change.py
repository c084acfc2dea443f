"""How much of the image changes between control steps: the measurement behind
docs/results/prefill-reuse.md ("What changes between frames"). Two steps, two venvs:

    .venv-sim/bin/python scripts/patch-change.py rollout OUT.npz      # one AR episode's frames
    .venv-train/bin/python scripts/patch-change.py analyze OUT.npz    # per-patch change, vision embeddings

``rollout`` runs the bundled LIBERO-Object AR target closed loop (task 0, validation init state
25) and saves every frame it was given with its robot state; ``analyze`` runs the target's
vision encoder (ONNX Runtime) on them and prints, every 6 steps, how many of the 64 patches kept
their pixels and their embedding (cosine to the previous frame), and where the first changed
patch is.
"""
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "libero-object-ar.toml"
TARGET = ROOT / "models" / "libero_object" / "ar_target"


def rollout(out: str, task: int = 0, episode: int = 25, max_steps: int = 140) -> None:
    import wasd
    from wasd_eval import run as R
    from wasd_eval.configs import load_config
    from wasd_sim.env import make_env

    info, policy = load_config(CONFIG), wasd.Policy.from_config(str(CONFIG))
    frames, states = [], []

    class Recording:
        def __getattr__(self, k):
            return getattr(policy, k)

        def act(self, image, instruction, **kw):
            frames.append(np.array(image))
            states.append(np.array(kw.get("proprio", [])))
            return policy.act(image, instruction, **kw)

        def reset(self):
            policy.reset()

    env = make_env("libero_object", task, resolution=256, fast_render=True, seed=0)
    rec = R.run_episode(env, Recording(), info, episode, max_steps=max_steps).record
    env.close()
    print(f"success {rec['success']}, {rec['steps']} steps")
    np.savez_compressed(out, frames=np.stack(frames), proprio=np.stack(states))


def analyze(path: str) -> None:
    import onnxruntime as ort
    from PIL import Image

    d = np.load(path)
    frames, states = d["frames"], d["proprio"].astype(np.float32)
    spec = json.loads((TARGET / "manifest.json").read_text())["image"]
    mean, std = (np.array(spec[k], np.float32)[:, None, None] for k in ("mean", "std"))
    side = spec["height"]

    def prep(f):
        x = np.asarray(Image.fromarray(f).resize((side, side), Image.BILINEAR), np.float32)
        return ((x.transpose(2, 0, 1) * spec["rescale"] - mean) / std).astype(np.float32)

    x = np.stack([prep(f) for f in frames])
    vision = ort.InferenceSession(str(TARGET / "vision_encoder.onnx"))
    emb = np.concatenate([vision.run(None, {"pixel_values": x[i:i + 1], "proprio": states[i:i + 1]})[0]
                          for i in range(len(x))])
    grid, p = 8, side // 8
    pix = x.reshape(len(x), 3, grid, p, grid, p).transpose(0, 2, 4, 1, 3, 5).reshape(len(x), grid * grid, -1)

    def cos(a, b):
        return (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)

    firsts = []
    for t in range(1, len(x)):
        c = cos(emb[t], emb[t - 1])
        changed = np.where(c < 0.999)[0]
        firsts.append(int(changed[0]) if len(changed) else grid * grid)
        if t % 6 == 1:
            dp = np.abs(pix[t] - pix[t - 1]).mean(-1)
            print(f"step {t:3d}: patches with no pixel change {int((dp < 0.01).sum()):2d}, cosine > 0.999 "
                  f"{int((c > 0.999).sum()):2d}, > 0.99 {int((c > 0.99).sum()):2d}, lowest cosine {c.min():.4f}")
    print(f"first changed patch (cosine < 0.999): median {np.median(firsts):.0f}, mean {np.mean(firsts):.1f}")


if __name__ == "__main__":
    if len(sys.argv) != 3 or sys.argv[1] not in ("rollout", "analyze"):
        raise SystemExit(__doc__)
    {"rollout": rollout, "analyze": analyze}[sys.argv[1]](sys.argv[2])
