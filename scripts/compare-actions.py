#!/usr/bin/env python3
"""Do two checkouts' bundled models give the same actions? `wasd act --json` on every recorded
frame of a suite, for each config, in checkout A and checkout B; prints the pairs that differ.

    git worktree add /tmp/old 30ba686      # e.g. the models before a graph rewrite
    python3 scripts/compare-actions.py /tmp/old . --suite libero_object --configs ar wa-ar \
        specvla-rho10-chain2 wa-specdec-rho10-chain2 [--every 1] [--wasd target/release/wasd]
"""
import argparse
import json
import subprocess
import sys
from pathlib import Path


def act(wasd, root, suite, cfg, frames, o):
    short = suite.removeprefix("libero_")
    cmd = [wasd, "act", "--config", str(Path(root) / "configs" / f"libero-{short}-{cfg}.toml"),
           "--image", str(frames / o["image"]), "--instruction", o["instruction"],
           "--step", str(o["step"]), "--json"]
    if o.get("proprio"):
        cmd += ["--proprio", ",".join(repr(x) for x in o["proprio"])]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"{' '.join(cmd)}: {r.stderr[-500:]}")
    v = json.loads(r.stdout)
    return v["tokens"], v["action"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--suite", default="libero_object")
    ap.add_argument("--configs", nargs="+", default=["ar", "wa-ar"])
    ap.add_argument("--every", type=int, default=1, help="every k-th recorded frame")
    ap.add_argument("--wasd", default="target/release/wasd")
    args = ap.parse_args()
    frames = Path("fixtures/observations") / args.suite
    obs = json.loads((frames / "observations.json").read_text())["observations"][::args.every]
    n = bad = 0
    for cfg in args.configs:
        for o in obs:
            n += 1
            x = act(args.wasd, args.a, args.suite, cfg, frames, o)
            y = act(args.wasd, args.b, args.suite, cfg, frames, o)
            if x != y:
                bad += 1
                print(f"DIFF {cfg} {o['image']}: {x} vs {y}")
    print(f"{n} frame x config pairs, {bad} differ")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
