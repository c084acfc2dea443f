"""Per (config, task, episode): do this directory's episodes repeat the grid's (results/e2-set
shard files; for wa-heisd, the calibrated config's heisd-calibrated/ rows) action for action?"""
import collections, glob, json, pathlib

here = pathlib.Path(__file__).parent
rows = [json.loads(l) for f in sorted(here.glob("*.jsonl")) for l in open(f)]
grid = {}
for f in glob.glob(str(here.parent / "libero_spatial.shard*-of-2.jsonl")):
    for r in map(json.loads, open(f)):
        if r["config"] != "libero-spatial-wa-heisd":  # the grid's wa-heisd rows are the old 0.95 threshold
            grid[(r["config"], r["task"], r["episode"])] = r
for r in map(json.loads, open(here.parent / "heisd-calibrated" / "closed-loop.jsonl")):
    grid[(r["config"], r["task"], r["episode"])] = r
same = collections.Counter()
n = collections.Counter()
for r in rows:
    k = (r["config"], r["task"], r["episode"])
    if k in grid:
        n[r["config"]] += 1
        same[r["config"]] += grid[k]["actions_sha256"] == r["actions_sha256"]
print("# config: episodes also in the grid, identical executed actions (sha256)")
for c in n:
    print(f"{c}: {n[c]} in both, {same[c]} identical")
print(f"all: {sum(n.values())} in both, {sum(same.values())} identical")
