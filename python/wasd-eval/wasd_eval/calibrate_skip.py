"""HeiSD verify-skip calibration: the threshold ``T_skip`` from demonstrations the store does not hold.

    python -m wasd_eval.calibrate_skip --config configs/libero-spatial-wa-heisd.toml \\
        --demos data/libero/libero_spatial --first-demo 5 --per-file 3 \\
        --out models/libero_spatial/heisd_skip_calibration.json

HeiSD skips the target pass of an action when the similarity ``S`` of the query to the top-1
retrieved entry reaches ``T_skip``, and then commits the retrieved tokens unverified. The
threshold must therefore come from data: offline, on historical pairs, ``T_skip = min(S_h)`` over
the pairs judged acceptable (spec ``docs/specs/verifiers.md`` §3(c)). This command makes those pairs through
the deploy path itself. Every frame of each chosen demonstration goes through the Rust policy of
``--config`` with two overrides merged over it (``wasd.Policy.from_config(..., overrides=...)``):
verify-skip off and ``top_k = 1``, so that each action's first round verifies exactly the
candidate a skip would commit. A pair is then

  S          = the round's similarity (``stats["similarity_per_round"][0]``, the same number the
               skip rule compares: the key or lm_head cosine the config's drafter computes);
  acceptable = the target accepted the whole top-1 candidate under HeiSD's sequence-wise rule
               (every group: per-token and per-group bounds, the gripper exact), i.e. a skip
               there would have committed what verification commits.

Two rules are reported (``--rule`` picks the one written as ``threshold``):

* ``min``: the spec's ``min(S_h)`` over acceptable pairs. Any acceptable pair at low similarity
  drags it down, so on keys that separate poorly it skips nearly everything.
* ``precision`` (default): the lowest threshold at which at least ``--precision`` of the pairs
  it would skip are acceptable, over at least ``--min-support`` pairs: skips as often as
  possible while a skipped action is wrong at most ``1 - precision`` of the time on held-out
  demonstrations. When no threshold reaches it, ``threshold`` is the never-skip value
  (``--never``, above any cosine).

The output JSON has the pairs' summary, both rules with the skip rate and precision they give on
these pairs, a curve over similarity quantiles, and the TOML lines for the config. Use demos that
are not in the store (``wasd_train.retrieval_store --demos-per-file N`` stores demos 0..N-1 of
each file, so ``--first-demo N``): on stored frames the top-1 entry is the frame itself.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .configs import load_config
from .replay import demo_files, demo_names_and_instruction
from .run import proprio_kwargs

CALIBRATION_OVERRIDES = "[verifier.heisd.skip]\nenabled = false\n[drafter.retrieval]\ntop_k = 1\n"
FORMAT = "wasd-skip-calibration/1"


def pair_from_stats(stats: dict) -> tuple[float, bool] | None:
    """(similarity, acceptable) of an action's first round, or None when that round was not a
    verified retrieval proposal (a drafter-mode round of a hybrid drafter, or no similarity).
    The round's accepted count is ``stats["accepted_per_round"][0]``."""
    sims = stats.get("similarity_per_round") or []
    if not sims or sims[0] is None or stats["modes"][0] != "Retrieval":
        return None
    if stats["skipped_rounds"]:
        raise ValueError("the calibration policy skipped a verification: verify-skip must be off")
    remaining = len(stats["tokens"]) - 1  # the prefill decides the first token
    return float(sims[0]), int(stats["accepted_per_round"][0]) == remaining


def rate_at(sim: np.ndarray, ok: np.ndarray, t: float) -> dict:
    """What threshold ``t`` does on these pairs: the share it skips and the acceptable share of those."""
    skip = sim >= t
    n = int(skip.sum())
    return {"threshold": float(t), "skipped": n, "skip_rate": n / len(sim) if len(sim) else 0.0,
            "precision": float(ok[skip].mean()) if n else None}


def choose_thresholds(sim, ok, precision: float = 0.9, min_support: int = 20, never: float = 1.01) -> dict:
    """Both rules on pairs (``sim``: similarities, ``ok``: acceptable flags)."""
    sim = np.asarray(sim, np.float64)
    ok = np.asarray(ok, bool)
    if sim.shape != ok.shape or sim.ndim != 1:
        raise ValueError("sim and ok must be 1-d and of one length")
    if not 0.0 < precision <= 1.0:
        raise ValueError(f"precision must be in (0, 1], got {precision}")
    out = {"pairs": int(len(sim)), "acceptable": int(ok.sum()),
           "base_rate": float(ok.mean()) if len(sim) else None}
    # min rule
    if ok.any():
        out["min"] = rate_at(sim, ok, float(sim[ok].min()))
    else:
        out["min"] = {**rate_at(sim, ok, never), "note": "no acceptable pair: never skip"}
    # precision rule: the largest top-similarity set (ties kept together) with precision >= p
    order = np.argsort(-sim, kind="stable")
    s_sorted, ok_sorted = sim[order], ok[order]
    cum = np.cumsum(ok_sorted)
    best = None
    for i in range(len(s_sorted)):
        if i + 1 < len(s_sorted) and s_sorted[i + 1] == s_sorted[i]:
            continue  # a threshold cannot split tied similarities
        n = i + 1
        if n >= min_support and cum[i] / n >= precision:
            best = float(s_sorted[i])
    if best is None:
        out["precision"] = {**rate_at(sim, ok, never), "target_precision": precision,
                            "min_support": min_support,
                            "note": f"no threshold reaches precision {precision} over >= {min_support} pairs: never skip"}
    else:
        out["precision"] = {**rate_at(sim, ok, best), "target_precision": precision, "min_support": min_support}
    qs = [0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99, 1.0]
    out["curve"] = [{"quantile": q, **rate_at(sim, ok, float(np.quantile(sim, q)))} for q in qs] if len(sim) else []
    return out


def calibration_pairs(policy, files, first_demo: int, per_file: int, every: int = 1, log=print) -> list[dict]:
    import h5py

    rows = []
    for f in files:
        with h5py.File(f, "r") as h:
            data = h["data"]
            names, instr = demo_names_and_instruction(data, f)
            chosen = names[first_demo:first_demo + per_file] if per_file > 0 else names[first_demo:]
            if not chosen:
                raise ValueError(f"{f}: no demos from index {first_demo} ({len(names)} in the file)")
            for k in chosen:
                frames = data[k]["obs/agentview_rgb"][()]
                # the robot state, read only for a target that takes one
                states = data[k]["obs/gripper_states"][()] if getattr(policy, "proprio_dim", None) else None
                policy.reset()
                n_ok = n = 0
                for t, img in enumerate(frames):
                    kw = proprio_kwargs(policy, lambda t=t: states[t])
                    _, st = policy.act(np.ascontiguousarray(img), instr, step=t, **kw)
                    if t % every:
                        continue
                    pr = pair_from_stats(st)
                    if pr is None:
                        continue
                    rows.append({"file": f.name, "demo": k, "step": t, "similarity": pr[0], "acceptable": pr[1],
                                 "accepted": int(st["accepted_per_round"][0])})
                    n += 1
                    n_ok += pr[1]
                log(f"{f.name[:48]:48s} {k:8s} T={len(frames):3d} pairs {n:3d} acceptable {n_ok:3d}")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="a HeiSD policy config (retrieval or hybrid drafter)")
    p.add_argument("--demos", nargs="+", required=True, help="HDF5 files or directories (wasd_sim.collect layout)")
    p.add_argument("--first-demo", type=int, required=True,
                   help="index of the first demo used in each file (the store's --demos-per-file: demos it does not hold)")
    p.add_argument("--per-file", type=int, default=3, help="demos per file from --first-demo (0 = all the rest)")
    p.add_argument("--every", type=int, default=1, help="use every N-th step's pair (all steps still run, in order)")
    p.add_argument("--rule", choices=("precision", "min"), default="precision")
    p.add_argument("--precision", type=float, default=0.9)
    p.add_argument("--min-support", type=int, default=20)
    p.add_argument("--never", type=float, default=1.01, help="the threshold written when nothing qualifies (never skips)")
    p.add_argument("--out", required=True, help="JSON summary")
    args = p.parse_args(argv)
    if args.first_demo < 0 or args.per_file < 0 or args.every < 1:
        p.error("--first-demo and --per-file must be >= 0, --every >= 1")

    import wasd

    info = load_config(args.config)
    if info.verifier.get("kind") != "heisd" or info.drafter.get("kind") not in ("retrieval", "hybrid"):
        raise SystemExit(f"{args.config}: not a HeiSD config with a retrieval or hybrid drafter")
    policy = wasd.Policy.from_config(str(info.path), overrides=CALIBRATION_OVERRIDES)
    t0 = time.time()
    rows = calibration_pairs(policy, demo_files(args.demos), args.first_demo, args.per_file, args.every)
    if not rows:
        raise SystemExit("no calibration pairs: no verified retrieval round in these demos")
    sim = np.array([r["similarity"] for r in rows])
    ok = np.array([r["acceptable"] for r in rows])
    rules = choose_thresholds(sim, ok, args.precision, args.min_support, args.never)
    chosen = rules[args.rule]["threshold"]
    out = {"format": FORMAT,
           "command": "python -m wasd_eval.calibrate_skip " + " ".join(sys.argv[1:] if argv is None else argv),
           "config": info.as_record(), "overrides": CALIBRATION_OVERRIDES,
           "demos": len({(r["file"], r["demo"]) for r in rows}), "first_demo": args.first_demo,
           "per_file": args.per_file, "every": args.every, "seconds": round(time.time() - t0, 1),
           "rule": args.rule, "threshold": chosen, **rules,
           "per_file_base_rate": {f: float(np.mean([r["acceptable"] for r in rows if r["file"] == f]))
                                  for f in sorted({r["file"] for r in rows})},
           # where the top-1 candidate stops: the first round's accepted draft tokens (with
           # HeiSD's default groups after the prefill token: 0 = xyz rejected, 2 = rotation,
           # 5 = gripper, 6 = all accepted)
           "first_round_accepted": {str(a): sum(r["accepted"] == a for r in rows)
                                    for a in sorted({r["accepted"] for r in rows})},
           "toml": f"[verifier.heisd.skip]\nthreshold = {chosen!r}\n",
           "pairs_list_columns": ["similarity", "acceptable", "first_round_accepted"],
           "pairs_list": [[round(r["similarity"], 7), int(r["acceptable"]), r["accepted"]] for r in rows]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    summary = {k: out[k] for k in ("pairs", "acceptable", "base_rate", "first_round_accepted", "rule", "threshold")}
    print(json.dumps({**summary, "min": rules["min"], "precision": rules["precision"]}, indent=1))
    print(out["toml"], end="")
    return out


if __name__ == "__main__":
    main()
