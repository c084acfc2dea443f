"""Matched-success speedup: the WA-SpecDec paper's headline metric, computed from closed-loop
records.

For each suite and each family of configurations (``plain``: no world bias; ``WA``: with one), the
operating point reported is the fastest configuration whose success *matches* the AR baseline's
on the same episodes. "Matches" is written down here and nowhere else:

* the point estimate is at most ``MARGIN`` (5 percentage points) below the baseline's, and
* a one-sided exact McNemar test on the paired episodes does not find it worse at ``ALPHA``
  (0.05): with ``b`` episodes only the baseline solved and ``c`` only the config solved,
  ``P(X >= b)`` for ``X ~ Binomial(b + c, 1/2)`` is at least ``ALPHA``.

Speed is the report's speedup (baseline latency / config latency per action over the episodes
both ran in the same run); a config without one cannot be an operating point. The ratio between
the families' operating points says whether the world bias buys speed at matched success.
"""

from __future__ import annotations

import math

MARGIN = 0.05
ALPHA = 0.05


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate ``k / n`` (``(0, 1)`` for ``n = 0``)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def binom_tail(k: int, n: int) -> float:
    """``P(X >= k)`` for ``X ~ Binomial(n, 1/2)``."""
    if k <= 0:
        return 1.0
    return sum(math.comb(n, i) for i in range(k, n + 1)) / 2.0**n


def mcnemar_two_sided(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value from the discordant counts ``b`` and ``c``."""
    n = b + c
    if n == 0:
        return 1.0
    return min(1.0, 2.0 * binom_tail(max(b, c), n))


def paired_counts(mine: dict, base: dict, keys) -> tuple[int, int, int, int]:
    """(episodes, successes of the config, only the baseline solved, only the config solved)."""
    keys = list(keys)
    b = sum(1 for k in keys if base[k]["success"] and not mine[k]["success"])
    c = sum(1 for k in keys if mine[k]["success"] and not base[k]["success"])
    return len(keys), sum(1 for k in keys if mine[k]["success"]), b, c


def family(r) -> str:
    return "plain" if r.get("world_bias", "none") == "none" else "WA"


def matches(n: int, k_cfg: int, k_base: int, b: int, c: int) -> tuple[bool, float]:
    """(does the config match the baseline's success, the one-sided p that it is worse)."""
    p_worse = binom_tail(b, b + c)
    ok = n > 0 and (k_cfg - k_base) / n >= -MARGIN - 1e-12 and p_worse >= ALPHA
    return ok, p_worse


def operating_points(d) -> list[dict]:
    """One row per (suite, family): the fastest matched configuration, or ``config=None``."""
    rows = []
    for s in d.suites:
        base = d.baseline_for.get(s)
        if base is None:
            continue
        for fam in ("plain", "WA"):
            best = None
            for c, r0 in d.configs.items():
                if family(r0) != fam or not d.by[(s, c)]:
                    continue
                p = d._paired(s, c)
                if p is None:
                    continue
                mine, bs, common = p
                n, k, b, cc = paired_counts(mine, bs, common)
                k_base = sum(1 for key in common if bs[key]["success"])
                ok, p_worse = matches(n, k, k_base, b, cc)
                speed = 1.0 if c == base else d.speedup(s, c)
                if not ok or speed is None:
                    continue
                row = {"suite": s, "family": fam, "config": c, "n": n, "k": k, "k_base": k_base,
                       "b": b, "c": cc, "p_worse": p_worse, "speedup": speed}
                if best is None or speed > best["speedup"]:
                    best = row
            rows.append(best or {"suite": s, "family": fam, "config": None})
    return rows


def matched_table(d, label) -> str:
    """The markdown section body: the operating points and the WA / plain ratio per suite."""
    head = ("| suite | family | fastest config at matched success | success (baseline) | "
            "only baseline / only config solved | p (worse, one-sided) | speedup vs baseline |")
    lines = [head, "|" + "---|" * 7]
    by_suite: dict = {}
    for r in operating_points(d):
        if r["config"] is None:
            lines.append(f"| {r['suite']} | {r['family']} | none with a same-run speedup | – | – | – | – |")
            continue
        lo, hi = wilson(r["k"], r["n"])
        lines.append(
            f"| {r['suite']} | {r['family']} | {label(d.configs[r['config']])} | "
            f"{r['k']}/{r['n']} [{100 * lo:.0f}-{100 * hi:.0f} %] ({r['k_base']}/{r['n']}) | "
            f"{r['b']} / {r['c']} | {r['p_worse']:.2f} | {r['speedup']:.2f}x |")
        by_suite.setdefault(r["suite"], {})[r["family"]] = r["speedup"]
    ratios = [f"{s}: {v['WA'] / v['plain']:.2f}" for s, v in by_suite.items() if "WA" in v and "plain" in v]
    lines += ["", "WA / plain operating-point speed: " + (", ".join(ratios) or "– (a family has no operating point)")]
    return "\n".join(lines)


def own_reference(d, suite, config) -> str | None:
    """The plain AR configuration of the same target and world bias (WA AR for a WA config), or
    the suite's baseline when none ran (or ``config`` is that AR itself)."""
    from .report import decoding_key, exact_ar

    key = decoding_key(d.configs[config])
    for c, rc in d.configs.items():
        if c != config and exact_ar(rc) and d.by[(suite, c)] and decoding_key(rc) == key:
            return c
    return d.baseline_for.get(suite)


def paired_rows(d, against: str | None = None) -> list[dict]:
    """Every configuration of every suite against a reference on the episodes both ran: the AR
    run of its own target and world bias (``own_reference``), or ``against`` (a config id) where
    given and present. Rows: discordant counts and the exact two-sided McNemar p."""
    rows = []
    for s in d.suites:
        for c in d.configs:
            ref = against if against is not None and d.by[(s, against)] else own_reference(d, s, c)
            if ref is None or c == ref or not d.by[(s, c)]:
                continue
            base = d.episodes(s, ref)
            mine = d.episodes(s, c)
            common = sorted(set(mine) & set(base))
            if not common:
                continue
            n, k, b, cc = paired_counts(mine, base, common)
            k_ref = sum(1 for key in common if base[key]["success"])
            rows.append({"suite": s, "config": c, "reference": ref, "n": n, "k": k, "k_ref": k_ref,
                         "b": b, "c": cc, "p": mcnemar_two_sided(b, cc)})
    return rows


def paired_table(d, label, against: str | None = None) -> str:
    """The markdown section body: each configuration's success against the reference's on the
    same episodes, with the discordant episodes and the exact two-sided McNemar p (uncorrected
    for the number of rows)."""
    rows = paired_rows(d, against)
    if not rows:
        return "_no configuration shares episodes with a reference_"
    lines = ["| suite | config | reference | episodes | success (reference) | only reference / only config solved | p (two-sided) |",
             "|" + "---|" * 7]
    for r in rows:
        lines.append(f"| {r['suite']} | {label(d.configs[r['config']])} | `{r['reference']}` | {r['n']} | "
                     f"{r['k']} ({r['k_ref']}) | {r['b']} / {r['c']} | {r['p']:.3f} |")
    return "\n".join(lines)
