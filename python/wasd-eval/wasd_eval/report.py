"""JSONL from ``wasd_eval.run`` -> Markdown tables and a PNG (accepted length vs success).

    python -m wasd_eval.report data/eval/run.jsonl [more.jsonl ...] --out data/eval/report.md \
        [--png data/eval/accepted_vs_success.png] [--baseline tiny-ar]

Tables: main (per suite: success, NCF@2cm, accepted length, target passes per action, latency,
speedup vs the AR configuration measured in the same file(s)), rho sweep, NCF at 1/2/3/4 cm,
ablation (every configuration, mean over suites), lossless check (every lossless speculative
configuration against the AR configuration of the same target and world bias in the same files:
episodes whose executed actions and action tokens are identical), model hashes and the exact
commands that produced the data.

Configurations of different suites that differ only in the suite (``libero-object-ar`` and
``libero-spatial-ar``: the id after the suite prefix, the name after ``LIBERO-<Suite> ``) are one
*method*: the tables "mean over suites" and the plot group by method. The speedup baseline is
chosen per suite (the plain AR target's configuration in that suite).

NCF@delta (docs/specs/ncf.md): among *failed* episodes, the share whose minimum fingertip distance to
the task object or to the receptacle fell below delta. Speedup: mean per-action policy latency of
the baseline over that of the configuration, over the same (suite, task, episode) set.
"""
from __future__ import annotations

import argparse
import math
import re
import shlex
import sys
from collections import OrderedDict, defaultdict
from pathlib import Path

import numpy as np

from . import matched
from .run import read_records

NCF_CM = (1, 2, 3, 4)


def method_of(r) -> str:
    """The configuration id without its suite prefix (``libero-object-ar`` -> ``ar``)."""
    prefix = str(r["suite"]).replace("_", "-") + "-"
    c = str(r["config"])
    return c[len(prefix):] if c.startswith(prefix) and len(c) > len(prefix) else c


def method_name(r) -> str:
    """The configuration name without a leading ``LIBERO-<Suite> `` when the id had a suite prefix."""
    name = str(r.get("config_name", r["config"]))
    if method_of(r) == r["config"]:
        return name
    return re.sub(r"^LIBERO-[A-Za-z0-9]+ ", "", name)


def dedup(records):
    """Last record wins per (suite, task, episode, config, max_steps)."""
    out = OrderedDict()
    for r in records:
        out[(r["suite"], r["task"], r["episode"], r["config"], r.get("max_steps"))] = r
    return list(out.values())


def min_contact(r) -> float:
    vals = [r.get("min_finger_object_m"), r.get("min_finger_receptacle_m")]
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    return min(vals) if vals else math.inf


def ncf(rs, delta_m: float):
    failed = [r for r in rs if not r["success"]]
    if not failed:
        return None
    return 100.0 * sum(min_contact(r) < delta_m for r in failed) / len(failed)


CONTACT_M = 0.01  # a fingertip within 1 cm of the object: the episode reached it
CARRIED_M = 0.05  # the object within 5 cm of the receptacle: it was carried to the goal


def failure_mode(r) -> str:
    """How far a failed episode got: ``no contact`` (the fingers never came within 1 cm of the
    object), ``not carried`` (they did, but the object never came within 5 cm of the receptacle) or
    ``not placed`` (it did, and the episode still failed). NCF saturates on sets whose failures all
    reach the object; this splits those failures by the stage that lost them."""
    obj = r.get("min_finger_object_m")
    if obj is None or not math.isfinite(obj) or obj >= CONTACT_M:
        return "no contact"
    placed = r.get("min_object_receptacle_m")
    if placed is None or not math.isfinite(placed) or placed >= CARRIED_M:
        return "not carried"
    return "not placed"


FAILURE_MODES = ("no contact", "not carried", "not placed")


def failure_modes(rs):
    """Share (%) of failed episodes per failure mode, and the median closest object-to-receptacle
    distance (cm) over the failed episodes; None when nothing failed."""
    failed = [r for r in rs if not r["success"]]
    if not failed:
        return None
    shares = {m: 100.0 * sum(failure_mode(r) == m for r in failed) / len(failed) for m in FAILURE_MODES}
    dists = [r["min_object_receptacle_m"] for r in failed
             if r.get("min_object_receptacle_m") is not None and math.isfinite(r["min_object_receptacle_m"])]
    shares["median_object_receptacle_cm"] = 100.0 * float(np.median(dists)) if dists else None
    return shares


def mean_latency_ms(rs) -> float | None:
    tot = sum(r["latency_ms"].get("sum", 0.0) for r in rs)
    n = sum(r["latency_ms"].get("n", 0) for r in rs)
    return tot / n if n else None


def accepted_length(rs) -> float:
    rounds = sum(r["rounds"] for r in rs)
    acc = sum(r["accepted_tokens"] for r in rs)
    return 1.0 + acc / rounds if rounds else 1.0


def per_action(rs, key) -> float | None:
    n = sum(r["actions"] for r in rs)
    return sum(r[key] for r in rs) / n if n else None


def pct(x):
    return "–" if x is None else f"{x:.1f}"


def fnum(x, nd=2, suffix=""):
    return "–" if x is None else f"{x:.{nd}f}{suffix}"


def is_ar(r) -> bool:
    """Is ``r`` decoded without drafting: no drafter and no prefill draft? (Records written
    before prefill drafting existed say ``autoregressive`` for a drafter-less config that
    drafted in its prefill; its ``drafter`` table tells.)"""
    d = r.get("drafter") if isinstance(r.get("drafter"), dict) else {}
    return bool(r.get("autoregressive")) and d.get("prefill_draft", "none") == "none"


def exact_ar(r) -> bool:
    """Is ``r`` the plain AR decoding of its target: no drafter, no prefill draft and no
    prefill reuse (which approximates the target, so it is never a reference)?"""
    return is_ar(r) and not r.get("prefill_reuse")


def decoding_key(r):
    """What fixes a greedy action stream apart from the decoding scheme: the target and world-bias
    model files (their hashes), the world-bias kind and the episode length."""
    h = r.get("model_hashes") or {}
    return (r.get("world_bias", "none"), h.get("target"), h.get("world_bias"), r.get("max_steps"))


def md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


class Data:
    def __init__(self, records, baseline=None):
        self.records = dedup(records)
        self.configs = OrderedDict()
        for r in self.records:
            self.configs.setdefault(r["config"], r)
        self.suites = list(OrderedDict.fromkeys(r["suite"] for r in self.records))
        self.by = defaultdict(list)  # (suite, config) -> records
        self.methods = OrderedDict()  # method -> {suite: config}
        for r in self.records:
            self.by[(r["suite"], r["config"])].append(r)
            self.methods.setdefault(method_of(r), {}).setdefault(r["suite"], r["config"])
        if baseline is not None and baseline not in self.configs and baseline not in self.methods:
            raise SystemExit(f"--baseline {baseline}: not among {list(self.configs)} or {list(self.methods)}")
        self.baseline_for = {}  # suite -> config
        for s in self.suites:
            here = [c for c in self.configs if self.by[(s, c)]]
            if baseline is not None:
                pick = [c for c in here if c == baseline or method_of(self.configs[c]) == baseline]
            else:
                # the plain AR target if there is one, else the first AR config (e.g. WA AR)
                ar = [c for c in here if exact_ar(self.configs[c])]
                plain = [c for c in ar if self.configs[c].get("world_bias", "none") == "none"]
                pick = plain or ar
            if pick:
                self.baseline_for[s] = pick[0]
        # one name for the text: the common method of the per-suite baselines
        base_methods = list(OrderedDict.fromkeys(method_of(self.configs[c]) for c in self.baseline_for.values()))
        self.baseline = base_methods[0] if len(base_methods) == 1 else (", ".join(base_methods) or None)

    def episodes(self, suite, config):
        return {(r["task"], r["episode"]): r for r in self.by[(suite, config)]}

    def _paired(self, suite, config):
        """(config's, baseline's) records by (task, episode) and the episodes both ran, or None."""
        b = self.baseline_for.get(suite)
        if b is None:
            return None
        mine, base = self.episodes(suite, config), self.episodes(suite, b)
        common = sorted(set(mine) & set(base))
        return (mine, base, common) if common else None

    def speedup(self, suite, config):
        """Baseline latency / config latency over the episodes both ran in the same run (the same
        ``command``): latencies from different runs saw different machine load, so they are not
        compared (None)."""
        p = self._paired(suite, config)
        if p is None:
            return None
        mine, base, common = p
        common = [k for k in common if mine[k].get("command") == base[k].get("command")]
        if not common:
            return None
        lb = mean_latency_ms([base[k] for k in common])
        lc = mean_latency_ms([mine[k] for k in common])
        return lb / lc if lb and lc else None

    def same_as_baseline(self, suite, config):
        """(episodes with identical actions, episodes compared) vs the baseline."""
        p = self._paired(suite, config)
        if p is None:
            return None
        mine, base, common = p
        same = sum(mine[k]["actions_sha256"] == base[k]["actions_sha256"]
                   and mine[k]["steps"] == base[k]["steps"] for k in common)
        return same, len(common)

    def lossless_reference(self, suite, config):
        """For a lossless speculative configuration: the AR configuration of ``suite`` that decodes
        the same target under the same world bias (``decoding_key``), whose greedy actions it must
        repeat episode for episode; None for AR / lossy configurations or when no such AR ran."""
        r0 = self.configs[config]
        if is_ar(r0) or not r0.get("lossless"):
            return None
        key = decoding_key(r0)
        for c, rc in self.configs.items():
            if c != config and exact_ar(rc) and self.by[(suite, c)] and decoding_key(rc) == key:
                return c
        return None

    def lossless_check(self, suite, config):
        """(reference AR config, episodes compared, identical actions, identical action tokens) or None."""
        ref = self.lossless_reference(suite, config)
        if ref is None:
            return None
        mine, base = self.episodes(suite, config), self.episodes(suite, ref)
        common = sorted(set(mine) & set(base))
        acts = sum(mine[k]["actions_sha256"] == base[k]["actions_sha256"] and mine[k]["steps"] == base[k]["steps"]
                   for k in common)
        toks = sum(mine[k].get("tokens_sha256") is not None and mine[k].get("tokens_sha256") == base[k].get("tokens_sha256")
                   for k in common)
        return ref, len(common), acts, toks

    def row(self, suite, config):
        rs = self.by[(suite, config)]
        succ = 100.0 * sum(r["success"] for r in rs) / len(rs) if rs else None
        return {
            "n": len(rs),
            "success": succ,
            "ncf": {d: ncf(rs, d / 100.0) for d in NCF_CM},
            "accepted_length": accepted_length(rs) if rs else None,
            "passes": per_action(rs, "target_passes") if rs else None,
            "latency": mean_latency_ms(rs) if rs else None,
            "p90": float(np.percentile([x for r in rs for x in r.get("latency_ms_steps", [])], 90))
            if rs and any(r.get("latency_ms_steps") for r in rs) else None,
            "speedup": self.speedup(suite, config),
            "same": self.same_as_baseline(suite, config),
            "errors": sum(1 for r in rs if r.get("error")),
        }

    def mean_over_suites(self, method, key, sub=None):
        """Mean of ``row(suite, config)[key]`` over the suites where ``method`` ran."""
        vals = []
        for s in self.suites:
            config = self.methods.get(method, {}).get(s)
            if config is None or not self.by[(s, config)]:
                continue
            v = self.row(s, config)[key]
            if sub is not None:
                v = v[sub]
            if v is not None:
                vals.append(v)
        return sum(vals) / len(vals) if vals else None


def label(r):
    return f"{r['config_name']} (`{r['config']}`)"


def method_label(d: Data, m: str) -> str:
    r0 = d.configs[next(iter(d.methods[m].values()))]
    return f"{method_name(r0)} (`{m}`)"


def main_table(d: Data) -> str:
    header = ["suite", "config", "lossless", "episodes", "success %", "NCF@2cm %", "accepted length",
              "target passes / action", "latency ms (mean / p90)", "speedup vs AR", "actions = AR", "errors"]
    rows = []
    for s in d.suites:
        for c, r0 in d.configs.items():
            if not d.by[(s, c)]:
                continue
            x = d.row(s, c)
            same = x["same"]
            rows.append([
                s, label(r0), "yes" if r0.get("lossless") else "no", x["n"], pct(x["success"]),
                pct(x["ncf"][2]), fnum(x["accepted_length"]), fnum(x["passes"]),
                f"{fnum(x['latency'], 1)} / {fnum(x['p90'], 1)}", fnum(x["speedup"], 2, "x"),
                "–" if same is None else f"{same[0]}/{same[1]}", x["errors"],
            ])
    return md_table(header, rows)


def rho_table(d: Data) -> str:
    """Rows: rho (0 = exact); columns: per world-bias kind, success / accepted length / speedup
    (mean over suites)."""
    groups = defaultdict(dict)  # world_bias -> rho -> [methods]
    for m, per_suite in d.methods.items():
        r = d.configs[next(iter(per_suite.values()))]
        if is_ar(r) or r.get("rho") is None:
            continue
        groups[r.get("world_bias", "none")].setdefault(float(r["rho"]), []).append(m)
    if not groups:
        return "_no speculative configurations with a rho in the data_"
    wbs = sorted(groups)
    rhos = sorted({rho for g in groups.values() for rho in g})
    header = ["rho"] + [f"{'WA' if wb != 'none' else 'plain'} ({wb}): success % / acc. len / speedup" for wb in wbs]
    rows = []
    for rho in rhos:
        row = [f"{rho:g}" + (" (exact)" if rho == 0 else "")]
        for wb in wbs:
            cs = groups[wb].get(rho, [])
            if not cs:
                row.append("–")
                continue
            cells = []
            for m in cs:
                cells.append(f"{pct(d.mean_over_suites(m, 'success'))} / "
                             f"{fnum(d.mean_over_suites(m, 'accepted_length'))} / "
                             f"{fnum(d.mean_over_suites(m, 'speedup'), 2, 'x')}"
                             + (f" (`{m}`)" if len(cs) > 1 else ""))
            row.append("; ".join(cells))
        rows.append(row)
    return md_table(header, rows)


def ncf_table(d: Data) -> str:
    header = ["suite", "config", "failed episodes"] + [f"NCF@{cm}cm %" for cm in NCF_CM]
    rows = []
    for s in d.suites:
        for c, r0 in d.configs.items():
            rs = d.by[(s, c)]
            if not rs:
                continue
            x = d.row(s, c)
            rows.append([s, label(r0), sum(not r["success"] for r in rs)] + [pct(x["ncf"][cm]) for cm in NCF_CM])
    return md_table(header, rows)


def ablation_table(d: Data) -> str:
    header = ["method", "suites", "world bias", "drafter", "verifier", "success % (mean of suites)", "NCF@2cm %",
              "accepted length", "speedup vs AR"]
    rows = []
    for c, per_suite in d.methods.items():
        r0 = d.configs[next(iter(per_suite.values()))]
        dr = r0.get("drafter", {})
        v = r0.get("verifier", {})
        drs = "none (AR)" if dr.get("kind", "none") == "none" else f"{dr.get('kind')} {dr.get('shape', '')}".strip()
        vs = "–" if is_ar(r0) else (f"rho={v.get('rho')}" if v.get("kind") == "rho" else v.get("kind", "exact"))
        rows.append([method_label(d, c), len(per_suite), r0.get("world_bias", "none"), drs, vs,
                     pct(d.mean_over_suites(c, "success")), pct(d.mean_over_suites(c, "ncf", 2)),
                     fnum(d.mean_over_suites(c, "accepted_length")),
                     fnum(d.mean_over_suites(c, "speedup"), 2, "x")])
    return md_table(header, rows)


def lossless_table(d: Data) -> str:
    """Every lossless speculative configuration against the AR run of its own target and world bias."""
    header = ["suite", "config", "AR reference (same target + world bias)", "episodes compared",
              "identical actions", "identical action tokens"]
    rows = []
    for s in d.suites:
        for c, r0 in d.configs.items():
            if not d.by[(s, c)] or is_ar(r0) or not r0.get("lossless"):
                continue
            chk = d.lossless_check(s, c)
            if chk is None:
                rows.append([s, label(r0), "none in these files", "–", "–", "–"])
            else:
                ref, n, acts, toks = chk
                rows.append([s, label(r0), label(d.configs[ref]), n, f"{acts}/{n}", f"{toks}/{n}"])
    if not rows:
        return "No lossless speculative configuration in these files."
    return md_table(header, rows)


def portable_path(path) -> str:
    """A recorded path as a reader of the report can use it: relative to the working directory
    when it lies below it, else from its last ``configs/`` component on (the evaluator records
    absolute paths of the machine it ran on)."""
    if not path:
        return "–"
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except (ValueError, OSError):
        parts = p.parts
        if "configs" in parts:
            i = len(parts) - 1 - parts[::-1].index("configs")
            return str(Path(*parts[i:]))
        return str(path)


def hashes_table(d: Data) -> str:
    header = ["config", "config path", "target sha256", "drafter sha256", "world bias sha256"]
    rows = []
    for c, r in d.configs.items():
        h = r.get("model_hashes", {})
        if "world_bias" in h:
            wb = f"`{h['world_bias']}`"
        else:
            wb = "none" if r.get("world_bias", "none") == "none" else "in the target's dir"
        rows.append([f"`{c}`", f"`{portable_path(r.get('config_path'))}`", f"`{h.get('target', '–')}`",
                     f"`{h['drafter']}`" if "drafter" in h else "–", wb])
    return md_table(header, rows)


def plot(d: Data, png: Path, caption: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=120)
    for m, per_suite in d.methods.items():
        xs, ys, ss = [], [], []
        for s in d.suites:
            c = per_suite.get(s)
            if c is not None and d.by[(s, c)]:
                x = d.row(s, c)
                xs.append(x["accepted_length"])
                ys.append(x["success"])
                ss.append(s)
        if not xs:
            continue
        ax.scatter(xs, ys, label=f"{method_name(d.configs[next(iter(per_suite.values()))])} ({m})", s=40)
        if len(d.suites) > 1:
            for s, x, y in zip(ss, xs, ys):
                ax.annotate(s.replace("libero_", ""), (x, y), fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("mean accepted length (tokens per verification round)")
    ax.set_ylabel("task success (%)")
    ax.set_ylim(-5, 105)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title("accepted length vs success (one point per config and suite)", fontsize=9)
    fig.text(0.01, 0.005, caption, fontsize=5, family="monospace")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    plt.close(fig)


def failure_table(d: Data) -> str:
    header = ["suite", "config", "failed episodes"] + [f"{m} %" for m in FAILURE_MODES] + [
        "median closest object-receptacle cm (failed)"]
    rows = []
    for s in d.suites:
        for c, r0 in d.configs.items():
            rs = d.by[(s, c)]
            if not rs:
                continue
            f = failure_modes(rs)
            n_failed = sum(not r["success"] for r in rs)
            if f is None:
                rows.append([s, label(r0), 0] + ["-"] * (len(FAILURE_MODES) + 1))
                continue
            rows.append([s, label(r0), n_failed] + [pct(f[m]) for m in FAILURE_MODES]
                        + [fnum(f["median_object_receptacle_cm"], 1)])
    return md_table(header, rows)


def render(d: Data, sources, report_cmd, png_rel=None) -> str:
    cmds = list(OrderedDict.fromkeys(r.get("command", "?") for r in d.records))
    hosts = sorted({r.get("host", "?") for r in d.records})
    overridden = [r["executed_action_override"] for r in d.records if r.get("executed_action_override")]
    overrides = sorted(set(overridden))
    parts = [
        "# wasd closed-loop evaluation",
        "",
    ]
    if overrides:
        parts += [
            f"**Diagnostic run**: {len(overridden)} of {len(d.records)} episodes executed the policy's actions with the "
            f"override {', '.join(f'`{o}`' for o in overrides)} (`wasd_eval.run --diagnostic-*`): "
            "their success is not the policy's own.",
            "",
        ]
    parts += [
        f"Data: {', '.join(f'`{s}`' for s in sources)} — {len(d.records)} episodes, "
        f"{len(d.configs)} configurations, suites {', '.join(d.suites)}; hosts {', '.join(hosts)}. "
        "Speedup baseline per suite: "
        + (", ".join(f"`{c}`" for c in d.baseline_for.values()) or "none")
        + " (latency = wall time of `policy.act` per action, compared only over episodes that the config and "
        "the baseline ran in the same run; – where they ran in different runs).",
        "",
        "Produced by:",
        "",
        "```sh",
        *cmds,
        report_cmd,
        "```",
        "",
        "## Main table",
        "",
        main_table(d),
        "",
        "## rho sweep (mean over suites)",
        "",
        rho_table(d),
        "",
        "## Near-contact failure at 1-4 cm",
        "",
        "Among failed episodes, % whose minimum fingertip distance to the task object or the "
        "receptacle fell below the threshold.",
        "",
        ncf_table(d),
        "",
        "## Failure modes",
        "",
        f"How far failed episodes got (docs/specs/ncf.md): no contact (no fingertip within "
        f"{CONTACT_M * 100:.0f} cm of the object), not carried (contact, but the object never within "
        f"{CARRIED_M * 100:.0f} cm of the receptacle), not placed (carried there, still failed).",
        "",
        failure_table(d),
        "",
        "## Paired success against AR",
        "",
        "Each configuration against the AR run of its own target and world bias (WA AR for a WA "
        "configuration; the baseline for an AR one, or where none ran) on the episodes both ran: the "
        "episodes only one of them solved, and the exact two-sided McNemar p (`wasd_eval/matched.py`; "
        "uncorrected for the number of rows, so read a small p among many rows with care).",
        "",
        matched.paired_table(d, label),
        "",
        "## Matched-success speedup",
        "",
        f"Per suite and family, the fastest configuration whose success matches the baseline's on the "
        f"same episodes: at most {100 * matched.MARGIN:.0f} points below it and not worse by a one-sided "
        f"exact McNemar test at {matched.ALPHA} (`wasd_eval/matched.py`). Speed is the speedup column "
        "above (same-run latencies only).",
        "",
        matched.matched_table(d, label),
        "",
        "## Ablation (mean over suites)",
        "",
        ablation_table(d),
        "",
        "## Lossless check",
        "",
        "Exact verification must reproduce the AR target's greedy decoding: each lossless speculative "
        "configuration against the AR configuration with the same target and world-bias files (sha256) "
        "in these files, per episode (sha256 of the executed actions and of the action tokens). The "
        "main table's `actions = AR` column compares with the speedup baseline instead.",
        "",
        lossless_table(d),
        "",
        "## Model hashes",
        "",
        "sha256 over each model directory's `manifest.json` and `*.onnx` files.",
        "",
        hashes_table(d),
        "",
    ]
    if png_rel:
        parts += ["## Accepted length vs success", "", f"![accepted length vs success]({png_rel})", ""]
    return "\n".join(parts)


def main(argv=None):
    p = argparse.ArgumentParser(description="wasd-eval JSONL -> Markdown report + PNG")
    p.add_argument("jsonl", nargs="+")
    p.add_argument("--out", required=True, help="Markdown file")
    p.add_argument("--png", default=None, help="accepted length vs success plot")
    p.add_argument("--baseline", default=None, help="config id for speedups (default: the first AR config)")
    a = p.parse_args(argv)
    records = [r for j in a.jsonl for r in read_records(j)]
    if not records:
        raise SystemExit(f"no wasd-eval records in {a.jsonl}")
    d = Data(records, a.baseline)
    report_cmd = " ".join(shlex.quote(x) for x in [Path(sys.executable).name, "-m", "wasd_eval.report",
                                                   *(argv if argv is not None else sys.argv[1:])])
    out = Path(a.out)
    png_rel = None
    if a.png:
        png = Path(a.png)
        hashes = "; ".join(f"{c}: " + ", ".join(f"{k} {v[:12]}" for k, v in r.get("model_hashes", {}).items())
                           for c, r in d.configs.items())
        plot(d, png, f"{report_cmd}\n{hashes}")
        try:
            png_rel = str(png.resolve().relative_to(out.resolve().parent))
        except ValueError:
            png_rel = str(png.resolve())
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(d, a.jsonl, report_cmd, png_rel), encoding="utf-8")
    print(f"[wasd-eval] report -> {out}" + (f", plot -> {a.png}" if a.png else ""), file=sys.stderr)


if __name__ == "__main__":
    main()
