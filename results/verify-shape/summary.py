"""The tables of README.md from `wasd bench --json` files (run with any python3):

    python3 results/verify-shape/summary.py results/verify-shape/bench-{1,2,3}.json

One row per config: median ms per action in each run, the speedup against the row's lossless
reference (the AR run of the same target and world bias, `deviation_reference`: its median over
this row's, same run), the draft stage's median ms, target passes per action, accepted length and
the share of tokens that differ from the reference (these three are the same in every run:
decoding is deterministic), and the reference's name.
"""
import json
import sys

runs = [json.load(open(p)) for p in sys.argv[1:]]
print("| config | median ms (runs) | vs its AR | draft ms | target passes | accepted length | tokens != AR | reference |")
print("|---|---|---|---|---|---|---|---|")
for i, row in enumerate(runs[0]):
    ref = row["deviation_reference"]
    med = [r[i]["median_ms"] for r in runs]
    ref_med = [next(x for x in r if x["name"] == ref)["median_ms"] for r in runs]
    draft = [dict(r[i]["stage_median_ms"])["draft"] for r in runs]
    j = " / ".join
    print(f"| {row['name']} | {j(f'{m:.3f}' for m in med)} | {j(f'{a / m:.2f}' for a, m in zip(ref_med, med))} | "
          f"{j(f'{d:.2f}' for d in draft)} | {row['target_passes_per_action']:.2f} | {row['accepted_length']:.2f} | "
          f"{100 * row['tokens_differing_from_baseline']:.1f} % | {ref} |")
