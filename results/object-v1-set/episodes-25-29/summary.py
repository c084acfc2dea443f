"""results/object-v1-set step 7: WA AR and WA-SpecDec rho=10 chain 2 on the unseen init states
25-29 against V1's own closed loop there (results/object-proprio; the bundled AR config executes
V1's actions, step 6), both halves pooled, and every configuration of 45-49 paired with AR episode by
episode (successes shared, its own, AR's own). Fisher's exact test from diagnostics.py.
Run from the repository root: python results/object-v1-set/episodes-25-29/summary.py"""
import glob
import json
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "fitting-single-task"))
from diagnostics import fisher_p  # noqa: E402

HERE = "results/object-v1-set"
V1 = "results/object-proprio/V1-object-o3-press-demos-proprio-ema"


def load(paths):
    return [json.loads(line) for p in paths for line in open(p)]


def by_config(rs):
    out = defaultdict(dict)
    for r in rs:
        out[r["config"]][(r["task"], r["episode"])] = r
    return out


def wins(rs):
    return sum(bool(r["success"]) for r in rs)


def main():
    early = by_config(load(sorted(glob.glob(f"{HERE}/libero_object.shard*-of-2.jsonl"))))
    late = by_config(load(sorted(glob.glob(f"{HERE}/episodes-25-29/shard*.jsonl"))))
    v1 = {(r["task"], r["episode"]): r for r in load([f"{V1}/closed-loop-25-29.jsonl"])}
    ar = early["libero-object-ar"]
    print("# init states 45-49: each configuration paired with AR on the same episodes")
    for c, eps in sorted(early.items()):
        both = sum(bool(eps[k]["success"] and ar[k]["success"]) for k in ar)
        print(f"{c}: {wins(eps.values())}/{len(eps)}; shared with AR {both}, its own {wins(eps.values()) - both}, "
              f"AR's own {wins(ar.values()) - both}")
    print("# init states 25-29 (10 tasks x 5): configuration vs V1 (= the bundled AR config) on the same episodes")
    for c, eps in sorted(late.items()):
        pt = [0] * 10
        for r in eps.values():
            pt[r["task"]] += r["success"]
        print(f"{c}: {wins(eps.values())}/{len(eps)}; AR (V1) {wins(v1[k] for k in eps)}/{len(eps)}; "
              f"per task {' '.join(map(str, pt))}")
    print("# both halves (AR = libero-object-ar on 45-49 + V1 on 25-29)")
    pooled = {c: list(early[c].values()) + list(late[c].values()) for c in late}
    pooled["libero-object-ar"] = list(ar.values()) + list(v1.values())
    pairs = [(c, "libero-object-ar") for c in sorted(late)]
    pairs += [(c, "libero-object-wa-ar") for c in sorted(late) if "wa-specdec" in c]
    for c, base in pairs:
        a, n, b, m = wins(pooled[base]), len(pooled[base]), wins(pooled[c]), len(pooled[c])
        print(f"{c}: {b}/{m} vs {base} {a}/{n}: Fisher two-sided p = {fisher_p(a, n, b, m):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
