"""``wasd-export``: command-line entry point.

    wasd-export openvla CHECKPOINT_DIR OUT_DIR [--name NAME] [--unnorm-key KEY] [--prompt-template T]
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
    o.add_argument("--prompt-template", help="override the prompt template (must contain {instruction})")
    a = ap.parse_args(argv)
    from .checkpoint import CheckpointError
    from .openvla import export

    if a.prompt_template is not None and "{instruction}" not in a.prompt_template:
        ap.error("--prompt-template must contain {instruction}")
    try:
        m = export(a.checkpoint, a.out, name=a.name, unnorm_key=a.unnorm_key, template=a.prompt_template,
                   external_data=a.external_data)
    except CheckpointError as e:
        print(f"wasd-export: {e}", file=sys.stderr)
        return 2
    act = m["action"]
    print(f"wrote {a.out}: {m['name']}, image {m['image']['height']}x{m['image']['width']}, "
          f"{m['num_image_tokens']} image tokens, {m['decoder']['num_layers']} layers, vocab {m['decoder']['vocab_size']}, "
          f"action ids {act['token_range'][0]}..{act['token_range'][1]}, unnorm keys {sorted(act['norm_stats'])} "
          f"(default {act['default_unnorm_key']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
