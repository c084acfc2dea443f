"""``wasd-export``: command-line entry point.

    wasd-export openvla CHECKPOINT_DIR OUT_DIR [--name NAME] [--unnorm-key KEY] [--prompt-template T]
                        [--external-data] [--no-stream] [--weights-dtype bfloat16]
    wasd-export distill-drafter TARGET_DIR DATA OUT_DIR [...]   (also ``wasd-distill-drafter``)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wasd-export", description="Export a checkpoint into the wasd model contract")
    sub = ap.add_subparsers(dest="cmd", required=True)
    o = sub.add_parser("openvla", help="a Hugging Face OpenVLA checkpoint (config.json + *.safetensors + tokenizer)")
    o.add_argument("checkpoint", type=Path, help="checkpoint directory (the Hugging Face layout)")
    o.add_argument("out", type=Path, help="target directory to write (manifest.json + ONNX graphs + tokenizer.json)")
    o.add_argument("--name", help="manifest name (default: the checkpoint directory's name)")
    o.add_argument("--unnorm-key", help="default_unnorm_key (default: the first dataset of norm_stats); every "
                   "dataset is exported either way")
    o.add_argument("--external-data", action=argparse.BooleanOptionalAction, default=None,
                   help="weights in <graph>.onnx.data files beside the graphs (default: for checkpoints over 1 GiB)")
    o.add_argument("--stream", action=argparse.BooleanOptionalAction, default=True,
                   help="trace on placeholders and write the weights tensor by tensor from the shards, so memory "
                   "stays near one tensor (default); --no-stream: the classic export with all float32 weights in memory")
    o.add_argument("--weights-dtype", choices=["float32", "bfloat16", "float16"], default="float32",
                   help="dtype the checkpoint's tensors are stored in, each cast to float32 inside the graph "
                   "(bfloat16: the shards' bits as they are, half the float32 size; default float32)")
    o.add_argument("--prompt-template", help="override the prompt template (must contain {instruction})")
    add_distill_args(sub.add_parser("distill-drafter", help="distil an EAGLE drafter for an exported target "
                                    "(self-distillation on your frames; docs/BRING_YOUR_MODEL.md)"))
    a = ap.parse_args(argv)
    if a.cmd == "distill-drafter":
        return run_distill(a, ap)
    from .checkpoint import CheckpointError
    from .openvla import export
    from .streaming import StreamingError

    if a.prompt_template is not None and "{instruction}" not in a.prompt_template:
        ap.error("--prompt-template must contain {instruction}")
    try:
        m = export(a.checkpoint, a.out, name=a.name, unnorm_key=a.unnorm_key, template=a.prompt_template,
                   external_data=a.external_data, stream=a.stream, weights_dtype=a.weights_dtype)
    except (CheckpointError, StreamingError) as e:
        print(f"wasd-export: {e}", file=sys.stderr)
        return 2
    act = m["action"]
    print(f"wrote {a.out}: {m['name']}, image {m['image']['height']}x{m['image']['width']}, "
          f"{m['num_image_tokens']} image tokens, {m['decoder']['num_layers']} layers, vocab {m['decoder']['vocab_size']}, "
          f"action ids {act['token_range'][0]}..{act['token_range'][1]}, unnorm keys {sorted(act['norm_stats'])} "
          f"(default {act['default_unnorm_key']})")
    return 0


def add_distill_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", type=Path, help="target directory of the model contract (e.g. wasd-export openvla's output)")
    p.add_argument("data", type=Path, help="frames + instructions: a folder with observations.json, a LIBERO-layout "
                   ".hdf5 file or a folder of them")
    p.add_argument("out", type=Path, help="drafter directory to write (drafter.onnx, manifest.json, exact-chain.toml, "
                   "distill_report.json)")
    p.add_argument("--heldout", type=Path, help="held-out frames (same formats); default: --heldout-fraction of DATA's episodes")
    p.add_argument("--heldout-fraction", type=float, default=0.1, help="episodes of DATA held out when --heldout is not given")
    p.add_argument("--stride", type=int, default=1, help="every K-th frame of each episode (default 1)")
    p.add_argument("--max-frames", type=int, help="at most N training frames, spread evenly")
    p.add_argument("--image-key", default="obs/agentview_rgb", help="HDF5 frames under each demo (default obs/agentview_rgb)")
    p.add_argument("--proprio-key", help="HDF5 robot state under each demo, for targets that declare proprio "
                   "(default obs/gripper_states for such targets)")
    p.add_argument("--rotate-180", action=argparse.BooleanOptionalAction, default=None,
                   help="rotate HDF5 frames by 180 degrees (default: unless the file's image_rotated_180 says it was done)")
    p.add_argument("--steps", type=int, default=2000, help="training steps (default 2000)")
    p.add_argument("--minutes", type=float, default=60.0, help="training wall-clock limit (default 60)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--prompt-window", type=int, default=8, help="the drafter reads the last K prompt rows (manifest "
                   "prompt_window; default 8); 0: the whole prompt (much more memory per batch)")
    p.add_argument("--intermediate", type=int, help="the drafter layer's MLP width (default 2 x hidden)")
    p.add_argument("--gamma", type=int, default=3, help="chain length in the written exact-chain.toml (default 3)")
    p.add_argument("--world-bias", action=argparse.BooleanOptionalAction, default=None,
                   help="add the target's world_bias graph to the image features (default: when it has one)")
    p.add_argument("--name", help="drafter name (default: TARGET_NAME-drafter)")
    p.add_argument("--seed", type=int, default=0)


def run_distill(a, ap) -> int:
    import json

    from .distill import DistillError, distill
    from .frames import DataError, load_frames, split_heldout

    if a.prompt_window < 0 or a.steps < 1 or a.batch < 1 or a.gamma < 1 or not 0 <= a.heldout_fraction < 1:
        ap.error("--prompt-window >= 0, --steps/--batch/--gamma >= 1 and 0 <= --heldout-fraction < 1")
    try:
        m = json.loads((a.target / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        print(f"wasd-distill-drafter: {a.target}: cannot read manifest.json ({e})", file=sys.stderr)
        return 2
    proprio_key = a.proprio_key or ("obs/gripper_states" if "proprio" in m else None)
    kw = {"stride": a.stride, "image_key": a.image_key, "proprio_key": proprio_key, "rotate_180": a.rotate_180}
    try:
        frames = load_frames(a.data, max_frames=None if a.heldout else a.max_frames, **kw)
        if a.heldout:
            train, held = frames, load_frames(a.heldout, **kw)
        else:
            train, held = split_heldout(frames, a.heldout_fraction, a.seed)
            if a.max_frames is not None and len(train) > a.max_frames:
                train = train[:: -(-len(train) // a.max_frames)]
        r = distill(a.target, train, held, a.out, name=a.name, steps=a.steps, seconds=60.0 * a.minutes, batch=a.batch,
                    lr=a.lr, window=a.prompt_window or None, intermediate=a.intermediate, gamma=a.gamma, seed=a.seed,
                    world_bias=a.world_bias, data_desc={"data": str(a.data), "heldout": str(a.heldout or a.data),
                                                        "stride": a.stride, "heldout_fraction": a.heldout_fraction})
    except (DataError, DistillError) as e:
        print(f"wasd-distill-drafter: {e}", file=sys.stderr)
        return 2
    h = r["heldout"]
    agree = h["trained"].get("top1_agree_action_rows")
    print(f"wrote {a.out}: drafter {r['drafter']} for {r['target']} ({r['train_frames']} training frames, "
          f"{r['training']['steps']} steps); held-out top-1 agreement on action tokens 2..: "
          + (f"{agree:.3f} (at initialisation {h['initialisation']['top1_agree_action_rows']:.3f}, "
             f"{r['heldout_frames']} frames)" if agree is not None else "n/a (no held-out frames)")
          + f"; config {a.out / r['config']}")
    return 0


def distill_main(argv: list[str] | None = None) -> int:
    """``wasd-distill-drafter TARGET_DIR DATA OUT_DIR``: the same as ``wasd-export distill-drafter``."""
    ap = argparse.ArgumentParser(prog="wasd-distill-drafter",
                                 description="Distil an EAGLE drafter for a contract target from its ONNX graphs")
    add_distill_args(ap)
    return run_distill(ap.parse_args(argv), ap)


if __name__ == "__main__":
    sys.exit(main())
