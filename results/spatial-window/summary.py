"""results/spatial-window/summary.txt from run.sh's JSONL files (run from the repository root):
1. success of the windowed-drafter chains on the 50 unseen episodes against the bundled grid's
   configurations on the same episodes (results/e2-set: Fisher's exact test), and the lossless
   check (exact verification with the w8 chain vs AR: identical executed actions per episode);
2. the side-by-side run (init state 45 of every task, every config in one run): latency per action
   (mean over every step of every episode, and the mean of the episodes' p90), speedup against
   AR and against WA AR, accepted length, target passes and per-stage ms per action; and every
   side-by-side episode against the same config's 50-episode run (determinism across runs)."""
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
from diagnostics import decoding_line, fisher_p, rows  # noqa: E402

HERE = pathlib.Path("results/spatial-window")
GRID = sorted(pathlib.Path("results/e2-set").glob("libero_spatial.shard*-of-2.jsonl"))
KEY = lambda r: (r["task"], r["episode"])  # noqa: E731


def by_config(paths):
    out = {}
    for r in rows([p for p in paths if pathlib.Path(p).exists()]):
        out.setdefault(r["config"], {})[KEY(r)] = r
    return out


def success(run):
    return sum(bool(r["success"]) for r in run.values())


def same_actions(a, b):
    keys = sorted(set(a) & set(b))
    return sum(a[k]["actions_sha256"] == b[k]["actions_sha256"] for k in keys), len(keys)


grid = by_config(GRID)
new = by_config([HERE / "closed-loop/libero_spatial.jsonl"])
print("# 1. success on LIBERO-Spatial, 10 tasks x init states 45-49, against the bundled grid (results/e2-set)")
# each windowed-chain config against the grid's configs of the same target and verifier (its
# 10-node-tree counterpart, its target's AR run) and the plain AR target
pairs = [("specvla-rho10-chain2-w8", ["libero-spatial-specvla-rho10", "libero-spatial-ar"]),
         ("wa-specdec-rho10-chain2-w8", ["libero-spatial-wa-specdec-rho10", "libero-spatial-wa-ar", "libero-spatial-ar"]),
         ("exact-chain2-w8", ["libero-spatial-ar"])]
ar = grid["libero-spatial-ar"]
for mine, refs in pairs:
    if mine not in new:
        print(f"{mine}: not run")
        continue
    a, n = success(new[mine]), len(new[mine])
    print(decoding_line(mine, list(new[mine].values()), actions=False))
    print("   vs " + "; ".join(f"{ref} (grid) {success(grid[ref])}/{len(grid[ref])}: p = "
                              f"{fisher_p(a, n, success(grid[ref]), len(grid[ref])):.3f}" for ref in refs))
if "exact-chain2-w8" in new:
    s, n = same_actions(new["exact-chain2-w8"], ar)
    print(f"lossless check: exact-chain2-w8 vs the grid's AR, identical executed actions in {s}/{n} episodes"
          f" ({'PASS' if s == n else 'FAIL'})")

sbs = by_config([HERE / "side-by-side/libero_spatial.jsonl"])
if sbs:
    print("\n# 2. side by side: init state 45 of every task, every config in one run (two shards)")
    print("# ms per action: mean over every step; p90: mean of the episodes' p90; stages: ms per action")

    def mean_ms(run):
        return sum(r["latency_ms"]["sum"] for r in run.values()) / sum(r["latency_ms"]["n"] for r in run.values())

    base = {"AR": mean_ms(sbs["libero-spatial-ar"])} if "libero-spatial-ar" in sbs else {}
    if "libero-spatial-wa-ar" in sbs:
        base["WA AR"] = mean_ms(sbs["libero-spatial-wa-ar"])
    for c, run in sbs.items():
        ms = mean_ms(run)
        p90 = sum(r["latency_ms"]["p90"] for r in run.values()) / len(run)
        steps = sum(r["steps"] for r in run.values())
        st = {}
        for r in run.values():
            for k, v in (r.get("stage_us_sum") or {}).items():
                st[k] = st.get(k, 0) + v
        speed = ", ".join(f"{b / ms:.2f}x of {name}" for name, b in base.items())
        print(f"{c}: {ms:.2f} / {p90:.2f} ms ({speed}); "
              + decoding_line("", list(run.values()), actions=False).split(": ", 1)[1])
        print("   stages " + ", ".join(f"{k} {v / steps / 1000:.2f}" for k, v in
                                      sorted(st.items(), key=lambda kv: -kv[1]) if v and k != "total"))
    print("\n# determinism: each side-by-side episode against the same config's 50-episode run")
    for c, run in sbs.items():
        ref = new.get(c) or grid.get(c)
        if ref:
            s, n = same_actions(run, ref)
            print(f"{c}: identical executed actions {s}/{n} ({'closed-loop/' if c in new else 'e2-set grid'})")
