"""results/object-v1-set step 7: WA AR and WA-SpecDec rho=10 chain 2 on the unseen init states
25-29 against V1's own closed loop there (results/object-proprio; the bundled AR config executes
V1's actions, step 6), and both halves of the episodes pooled with Fisher's exact test.
Run from the repository root: python results/object-v1-set/episodes-25-29/summary.py"""
import glob
import json
import sys
from collections import defaultdict
from math import comb

HERE = "results/object-v1-set"
V1 = "results/object-proprio/V1-object-o3-press-demos-proprio-ema"


def load(paths):
    return [json.loads(line) for p in paths for line in open(p)]


def fisher(a, n, b, m):
    """Two-sided Fisher exact p for a/n vs b/m successes."""
    k, total = a + b, n + m

    def pr(x):
        return comb(n, x) * comb(m, k - x) / comb(total, k)

    p0 = pr(a)
    return min(1.0, sum(pr(x) for x in range(max(0, k - m), min(k, n) + 1) if pr(x) <= p0 * (1 + 1e-9)))


def main():
    late = load(sorted(glob.glob(f"{HERE}/episodes-25-29/shard*.jsonl")))
    early = load(sorted(glob.glob(f"{HERE}/libero_object.shard*-of-2.jsonl")))
    v1 = {(r["task"], r["episode"]): r for r in load([f"{V1}/closed-loop-25-29.jsonl"])}
    by = defaultdict(list)
    for r in late:
        by[r["config"]].append(r)
    print("# init states 25-29 (10 tasks x 5): configuration vs V1 (= the bundled AR config) on the same episodes")
    for c, rs in sorted(by.items()):
        pt = [0] * 10
        for r in rs:
            pt[r["task"]] += r["success"]
        ar = sum(v1[(r["task"], r["episode"])]["success"] for r in rs)
        print(f"{c}: {sum(r['success'] for r in rs)}/{len(rs)}; AR (V1) {ar}/{len(rs)}; per task {' '.join(map(str, pt))}")
    print("# both halves (45-49 from the shard files above, 25-29 here; AR = libero-object-ar on 45-49 + V1 on 25-29)")
    ar_all = [r for r in early if r["config"] == "libero-object-ar"] + [v1[k] for k in sorted(v1)]
    a, n = sum(r["success"] for r in ar_all), len(ar_all)
    for c in sorted(by):
        rs = [r for r in early if r["config"] == c] + by[c]
        b, m = sum(r["success"] for r in rs), len(rs)
        print(f"{c}: {b}/{m} vs AR {a}/{n}: Fisher two-sided p = {fisher(a, n, b, m):.3f}")
    wa = [r for r in early if r["config"] == "libero-object-wa-ar"] + by.get("libero-object-wa-ar", [])
    sd = [r for r in early if r["config"] == "libero-object-wa-specdec-rho10-chain2"] + by.get("libero-object-wa-specdec-rho10-chain2", [])
    if wa and sd:
        a2, n2, b2, m2 = sum(r["success"] for r in wa), len(wa), sum(r["success"] for r in sd), len(sd)
        print(f"wa-specdec-rho10-chain2 {b2}/{m2} vs wa-ar {a2}/{n2}: Fisher two-sided p = {fisher(a2, n2, b2, m2):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
