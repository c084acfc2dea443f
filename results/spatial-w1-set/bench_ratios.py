"""results/spatial-w1-set: the speedups of every `wasd bench` run here (bench.txt: run.sh step 7,
right after the closed loop; bench-2..4.txt: the same command again, machine idle), each fast
configuration against its own lossless reference in the same run (Spec-VLA against AR, WA-SpecDec
against WA AR), from the median ms column. Run from the repository root."""
import glob
import re
import statistics

PAIRS = [("Spec-VLA rho=10 (lossy)", "AR"), ("Spec-VLA rho=10 chain2 (lossy)", "AR"),
         ("WA-SpecDec exact", "WA AR"), ("WA-SpecDec rho=10 (lossy)", "WA AR"),
         ("WA-SpecDec rho=10 chain2 (lossy)", "WA AR")]


def medians(path):
    out = {}
    for line in open(path):
        m = re.match(r"LIBERO-Spatial (.+?)\s{2,}([\d.]+)\s+[\d.]+\s+[\d.]+\s+[\d.]+x", line)
        if m and m.group(1) not in out:
            out[m.group(1)] = float(m.group(2))
    return out


runs = {p: medians(p) for p in ["results/spatial-w1-set/bench.txt"] + sorted(glob.glob("results/spatial-w1-set/bench-[0-9].txt"))}
print("config vs reference: speedup per run (" + ", ".join(runs) + "); median of runs")
for fast, ref in PAIRS:
    xs = [r[ref] / r[fast] for r in runs.values()]
    print(f"{fast} vs {ref}: " + " ".join(f"{x:.2f}x" for x in xs) + f"; median {statistics.median(xs):.2f}x")
