"""results/seed-spread/summary.txt from run.sh's JSONL files (run from the repository root): F1's
recipe (E2 warm-started on the 200 demos alone, LR 1e-3, --ema 0.999, 4860 steps) with --seed 0
(F1: results/round1-ablation, its episodes on this VM type from results/more-layouts), 1 (F1s1,
45-49 only), 2 and 3 (F1s2, F1s3), and W2 (results/widen-e2: the same recipe at twice the width,
seed 0) on the unseen init states 25-29 and 45-49: tallies per group and per task, Fisher's exact
test (two-sided) and the successes each pair shares, on the same episodes; then the recipe's mean
and spread over its seeds, against the spread one rate alone would give (binomial), with a
chi-square test of one rate for every seed, and the gain a lever would need over the recipe's
pooled rate to be told from it on one 100-episode run (Fisher). Contact: episodes whose minimum finger-to-bowl surface
distance reached 0."""
import math
import pathlib
import sys

sys.path.insert(0, "results/fitting-single-task")
sys.path.insert(0, "results/spatial-more-episodes")
from diagnostics import fisher_p  # noqa: E402
from seen_unseen import episodes, fisher_lines, group_tallies, wins  # noqa: E402

HERE = pathlib.Path("results/seed-spread")
ML = pathlib.Path("results/more-layouts")
W2_DIR = pathlib.Path("results/widen-e2/W2-spatial-e2-widened-x2-f1-recipe-ema")
SEEDS = {
    "F1 (seed 0, the Xeon's demos)": [ML / "F1-closed-loop-45-49.jsonl", ML / "F1-closed-loop-25-29.jsonl"],
    "F1s1 (F1's recipe, --seed 1, session 30's demos)": [HERE / "F1s1-spatial-e2-demos-only-seed1-ema/closed-loop.jsonl"],
    "F1s2 (F1's recipe, --seed 2, session 33's demos)": [HERE / "F1s2-spatial-e2-demos-only-seed2-ema" / f"closed-loop-{g}.jsonl" for g in ("45-49", "25-29")],
    "F1s3 (F1's recipe, --seed 3, session 33's demos)": [HERE / "F1s3-spatial-e2-demos-only-seed3-ema" / f"closed-loop-{g}.jsonl" for g in ("45-49", "25-29")],
}
RUNS = {**SEEDS, "W2 (F1's recipe at 2x width, seed 0, session 30's demos)": [W2_DIR / "closed-loop-45-49.jsonl",
                                                                             W2_DIR / "closed-loop-25-29.jsonl"]}
GROUPS = {"45-49": range(45, 50), "25-29": range(25, 30)}
POOLED = {**GROUPS, "both": [*range(25, 30), *range(45, 50)]}


def part(run, inits):
    return {k: r for k, r in run.items() if k[1] in inits}


def chi2_sf(x, df):
    """P(chi-square with DF degrees of freedom >= X): the regularized upper incomplete gamma
    Q(df/2, x/2), by Q(a + 1, y) = Q(a, y) + y^a e^-y / Gamma(a + 1) from Q(1/2) or Q(1)."""
    y = x / 2
    a, q = (0.5, math.erfc(math.sqrt(y))) if df % 2 else (1.0, math.exp(-y))
    while a < df / 2:
        q += math.exp(a * math.log(y) - y - math.lgamma(a + 1)) if y > 0 else 0.0
        a += 1
    return min(1.0, q)


def homogeneity(counts):
    """Pearson's chi-square test that every (successes, episodes) pair in COUNTS shares one rate:
    (statistic, degrees of freedom, p)."""
    s, n = sum(c for c, _ in counts), sum(m for _, m in counts)
    rate = s / n
    if rate in (0.0, 1.0):
        return 0.0, len(counts) - 1, 1.0
    stat = sum((c - m * rate) ** 2 / (m * rate) + ((m - c) - m * (1 - rate)) ** 2 / (m * (1 - rate))
               for c, m in counts)
    return stat, len(counts) - 1, chi2_sf(stat, len(counts) - 1)


runs = {name: part(episodes(paths), POOLED["both"]) for name, paths in RUNS.items()}
group_tallies(runs, GROUPS, 5)
print()
print("# Fisher's exact test (two-sided) and shared successes, on the episodes both runs have")
fisher_lines(runs, GROUPS, all_pairs=True)
print()
print("# F1's recipe over its seeds (F1, F1s1, F1s2, F1s3; W2 left out): per group, each seed's rate,")
print("# their mean and sample standard deviation, the standard deviation one binomial rate alone would")
print("# give a run of that many episodes, and Pearson's chi-square test that every seed has one rate")
for g, inits in POOLED.items():
    counts = [(wins(p), len(p)) for p in (part(runs[name], inits) for name in SEEDS) if len(p) == 10 * len(inits)]
    if len(counts) < 2:
        print(f"{g}: fewer than 2 seeds with all {10 * len(inits)} episodes")
        continue
    rates = [c / m for c, m in counts]
    mean = sum(rates) / len(rates)
    sd = math.sqrt(sum((r - mean) ** 2 for r in rates) / (len(rates) - 1))
    m = counts[0][1]
    binom = math.sqrt(mean * (1 - mean) / m)
    stat, df, p = homogeneity(counts)
    print(f"{g}: {len(counts)} seeds with all {m} episodes: {' '.join(f'{c}/{n}' for c, n in counts)}; "
          f"mean {100 * mean:.1f} %, sd {100 * sd:.1f} points (binomial alone {100 * binom:.1f}); "
          f"chi-square {stat:.2f}, df {df}, p = {p:.3f}")

print()
print("# What a lever must gain to be told from the recipe on one 100-episode run: Fisher's exact test")
print("# (two-sided) of the recipe's pooled rate over its complete seeds, as a 100-episode tally, against")
print("# the same plus each gain")
full = [part(runs[name], POOLED["both"]) for name in SEEDS]
full = [p for p in full if len(p) == 100]
base = round(100 * sum(wins(p) for p in full) / (100 * len(full)))
print(f"recipe {base}/100 (pooled over {len(full)} seeds): "
      + "; ".join(f"+{d}: {base + d}/100 p = {fisher_p(base, 100, base + d, 100):.3f}" for d in (5, 10, 15, 20)))
