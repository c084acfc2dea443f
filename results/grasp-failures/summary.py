"""Summarise trace_grasps.py's JSON lines: what becomes of the bowl (or LIBERO-Object's item), and
where the grasp attempts go, successes against failures (trace_report() is also used by
results/object-*/summary.py). Usage: .venv-sim/bin/python results/grasp-failures/summary.py
(from the repo root; reads the *.jsonl beside this file, writes summary.txt beside it)."""
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
LIFT_CM = 2.0


def load(pattern, here=HERE):
    rows = []
    for p in sorted(here.glob(pattern)):
        rows += [json.loads(x) for x in p.read_text().splitlines() if x.startswith("{")]
    return sorted(rows, key=lambda r: (r["task"], r["init_state"]))


def q(v, fmt="{:+.1f}"):
    v = np.asarray(v, float)
    if not len(v):
        return "n/a"
    a, b, c = np.quantile(v, [0.25, 0.5, 0.75])
    return f"median {fmt.format(b)} (quartiles {fmt.format(a)} .. {fmt.format(c)})"


def axes(a):
    """An attempt's two planar offsets' keys: radial / tangential (a bowl's rim point) or along /
    across the expert's grasp yaw (other objects; trace_grasps.py)."""
    return ("radial_cm", "tangential_cm") if "radial_cm" in a else ("along_yaw_cm", "across_yaw_cm")


def planar(a):
    k1, k2 = axes(a)
    return float(np.hypot(a[k1], a[k2]))


def lift(r):
    """The object's highest lift (cm): the bowl's (LIBERO-Spatial) or the item's (LIBERO-Object)."""
    return r["bowl_max_lift_cm"] if "bowl_max_lift_cm" in r else r["object_max_lift_cm"]


def block(name, rows):
    out = [f"# {name}: {len(rows)} episodes"]
    bowl = all("bowl_max_lift_cm" in r for r in rows)
    noun = "bowl" if bowl else "object"
    k1, k2 = ("radial_cm", "tangential_cm") if bowl else ("along_yaw_cm", "across_yaw_cm")
    n1, n2 = ("radial", "tangential") if bowl else ("along yaw", "across yaw")
    same = sum(r["success"] == r["recorded_success"] for r in rows)
    out.append(f"replayed outcome = the recorded run's: {same}/{len(rows)}")
    s = [r for r in rows if r["success"]]
    f = [r for r in rows if not r["success"]]
    never = [r for r in f if lift(r) <= LIFT_CM]
    lifted = [r for r in f if lift(r) > LIFT_CM]
    out.append(f"successes {len(s)}, failures {len(f)}: {noun} never lifted more than {LIFT_CM:.0f} cm in {len(never)}, "
               f"lifted in {len(lifted)} (of which it fell back {sum(r['drops'] > 0 for r in lifted)}; "
               f"still up or carried at the end {sum(r['drops'] == 0 for r in lifted)})")
    na = lambda rs: [len(r["attempts"]) for r in rs]  # noqa: E731
    out.append(f"grasp attempts (close commands) per episode: successes {q(na(s), '{:.0f}')}; never-lifted failures {q(na(never), '{:.0f}')}")
    out.append(f"episodes with no grasp attempt: successes {sum(not r['attempts'] for r in s)}, failures {sum(not r['attempts'] for r in f)}")
    out.append("")
    out.append("first grasp attempt, end effector minus the expert's grasp point (cm; "
               + ("radial + = outside the rim point, tangential along the rim" if bowl else
                  "along the expert's grasp yaw and across it") + ", dz + = above):")
    for label, rs in (("successes", s), ("never-lifted failures", never)):
        fa = [r["attempts"][0] for r in rs if r["attempts"]]
        out.append(f"  {label} ({len(fa)}): {n1} {q([a[k1] for a in fa])}; {n2} {q([a[k2] for a in fa])}; "
                   f"dz {q([a['dz_cm'] for a in fa])}")
        out.append(f"  {' ' * len(label)}   planar distance {q([planar(a) for a in fa], '{:.1f}')}; within 1 cm: "
                   f"{sum(planar(a) <= 1.0 for a in fa)}/{len(fa)}, within 2 cm: {sum(planar(a) <= 2.0 for a in fa)}/{len(fa)}; "
                   f"fingers open (aperture >= 0.07) {sum(a['aperture'] >= 0.07 for a in fa)}/{len(fa)}")
    out.append("")
    # the attempt that lifted the bowl in a success: the last one before the first lift
    lift_att = []
    for r in s:
        if r["first_lift_t"] is not None:
            before = [a for a in r["attempts"] if a["t"] <= r["first_lift_t"]]
            if before:
                lift_att.append(before[-1])
    out.append(f"the attempt that lifted the {noun} in a success ({len(lift_att)}; the last close before the first lift), "
               f"with the fingers open when it began ({sum(a['aperture'] >= 0.07 for a in lift_att)}): "
               f"planar {q([planar(a) for a in lift_att], '{:.1f}')}; dz {q([a['dz_cm'] for a in lift_att])}")
    # never-lifted failures: every attempt begun with the fingers open (a real grasp, not a re-close)
    allf = [a for r in never for a in r["attempts"] if a["aperture"] >= 0.07]
    out.append(f"never-lifted failures, every attempt begun with open fingers ({len(allf)} in {len(never)} episodes): "
               f"{n1} {q([a[k1] for a in allf])}; {n2} {q([a[k2] for a in allf])}; "
               f"dz {q([a['dz_cm'] for a in allf])}; planar {q([planar(a) for a in allf], '{:.1f}')}, "
               f"within 1 cm {sum(planar(a) <= 1.0 for a in allf)}/{len(allf)}")
    best = [min(planar(a) for a in r["attempts"] if a["aperture"] >= 0.07) for r in never
            if any(a["aperture"] >= 0.07 for a in r["attempts"])]
    out.append(f"never-lifted failures, their closest open-finger attempt: planar {q(best, '{:.1f}')}; "
               f"within 1 cm in {sum(b <= 1.0 for b in best)}/{len(best)} episodes")
    # per attempt: did the bowl come up before the next attempt? (the episode's first lift only)
    out.append("")
    out.append(f"every attempt begun with open fingers, by where it began: attempts, and how many lifted the {noun} "
               "(its first lift above 2 cm before the next attempt)")
    cells = {}
    for r in rows:
        att = r["attempts"]
        for k, a in enumerate(att):
            if a["aperture"] < 0.07:
                continue
            nxt = att[k + 1]["t"] if k + 1 < len(att) else r["steps"]
            lifted = r["first_lift_t"] is not None and a["t"] <= r["first_lift_t"] < nxt
            pb = next(lbl for lim, lbl in PLANAR_BINS if planar(a) <= lim)
            hb = "dz <= 1 cm" if a["dz_cm"] <= 1.0 else "dz > 1 cm"
            c = cells.setdefault((pb, hb), [0, 0])
            c[0] += 1
            c[1] += int(lifted)
    for hb in ("dz <= 1 cm", "dz > 1 cm"):
        parts = [f"{pb}: {cells.get((pb, hb), [0, 0])[1]}/{cells.get((pb, hb), [0, 0])[0]}" for _, pb in PLANAR_BINS]
        out.append(f"  {hb:10s}  " + "  ".join(parts))
    return out


def trace_report(name, here, pattern, group="45-49"):
    """The traces of NAME's run on init states GROUP (here/PATTERN), as block() and holding() print
    them, preceded by a blank line; "" where there are none (used by results/object-*/summary.py)."""
    rows = load(pattern, here)
    if not rows:
        return ""
    return "\n" + "\n".join(block(f"Grasp traces (results/grasp-failures/trace_grasps.py) of {name}'s run, "
                                    f"init states {group}", rows) + holding(rows))


PLANAR_BINS = [(1.0, "planar <= 1 cm"), (2.0, "1-2 cm"), (3.0, "2-3 cm"), (np.inf, "> 3 cm")]


def holding(rows):
    """How the attempts went on: the close command's length and the arm's motion while closing."""
    out = ["", "how each attempt begun with open fingers went on: steps the close command lasted before the policy "
           f"opened again, and the end effector's motion over its first {HOLD} close actions (cm; the expert holds "
           "still for 15 steps while its fingers close)"]
    took = "lifted the bowl" if all("bowl_max_lift_cm" in r for r in rows) else "lifted the object"
    groups = {took: [], "did not": []}
    for r in rows:
        att = r["attempts"]
        for k, a in enumerate(att):
            if a["aperture"] < 0.07 or "close_steps" not in a:
                continue
            nxt = att[k + 1]["t"] if k + 1 < len(att) else r["steps"]
            lifted = r["first_lift_t"] is not None and a["t"] <= r["first_lift_t"] < nxt
            groups[took if lifted else "did not"].append(a)
    for name, aa in groups.items():
        if not aa:
            continue
        short = sum(a["close_steps"] < HOLD for a in aa)
        out.append(f"  {name} ({len(aa)}): close lasted {q([a['close_steps'] for a in aa], '{:.0f}')} steps, under {HOLD} in "
                   f"{short}; rose {q([a['moved_z_cm'] for a in aa])}, moved in x-y {q([a['moved_xy_cm'] for a in aa], '{:.1f}')}")
    near = [a for a in groups["did not"] if planar(a) <= 2.0 and a["dz_cm"] <= 1.0]
    if near:
        out.append(f"  of those that did not, begun within 2 cm and at most 1 cm high ({len(near)}): close lasted "
                   f"{q([a['close_steps'] for a in near], '{:.0f}')} steps, rose {q([a['moved_z_cm'] for a in near])}")
    return out


HOLD = 8


def closed_loop_lines(name="F1s2", plain_dir=HERE.parent / "seed-spread" / "F1s2-spatial-e2-demos-only-seed2-ema"):
    """NAME's close-hold diagnostic (NAME-close-hold10-G.jsonl here) against its plain run
    (PLAIN_DIR/closed-loop-G.jsonl), from the committed JSONL files."""
    out = []
    tot = {"plain": [0, 0], "hold": [0, 0]}
    for g in ("45-49", "25-29"):
        hp = HERE / f"{name}-close-hold10-{g}.jsonl"
        if not hp.is_file():
            continue
        hold = {(r["task"], r["init_state"]): r for r in map(json.loads, hp.read_text().splitlines())}
        plain = {(r["task"], r["init_state"]): r
                 for r in map(json.loads, (plain_dir / f"closed-loop-{g}.jsonl").read_text().splitlines())}
        keys = sorted(set(hold) & set(plain))
        ps, hs = sum(plain[k]["success"] for k in keys), sum(hold[k]["success"] for k in keys)
        both = sum(plain[k]["success"] and hold[k]["success"] for k in keys)
        ov = {str(hold[k]["executed_action_override"]) for k in keys}
        out.append(f"init states {g}: plain {ps}/{len(keys)}, close_hold=10 {hs}/{len(keys)} (override {', '.join(sorted(ov))}); "
                   f"succeed in both {both}, plain only {ps - both}, hold only {hs - both}")
        tot["plain"][0] += ps
        tot["hold"][0] += hs
        tot["plain"][1] += len(keys)
        tot["hold"][1] += len(keys)
    if tot["plain"][1]:
        sys.path.insert(0, str(HERE.parent / "fitting-single-task"))
        from diagnostics import fisher_p
        (a, n), (b, m) = tot["plain"], tot["hold"]
        out.append(f"both groups: plain {a}/{n}, close_hold=10 {b}/{m}; Fisher's exact test (two-sided) p = {fisher_p(a, n, b, m):.3f}")
    return out


def main():
    lines = ["# Closed loop: F1s2 as it is against F1s2 with the arm held still for 10 steps whenever the gripper",
             "# closes (wasd_eval.run --diagnostic-action-filter close_hold=10); same tasks, init states and env seeds"]
    lines += closed_loop_lines() + [""]
    rows = load("F1s2-45-49.trace.jsonl")
    if rows:
        lines += block("Grasp traces (trace_grasps.py) of F1s2's plain run, init states 45-49", rows) + holding(rows)
    # session 35: P1s1, the press recipe's seed 1 (results/press-demos), the same two ways
    p1 = closed_loop_lines("P1s1", HERE.parent / "press-demos" / "P1s1-spatial-e2-press-demos-seed1-ema")
    rows = load("P1s1-45-49.trace.jsonl")
    if p1 or rows:
        lines += ["", "", "# Closed loop: P1s1 (results/press-demos: F1's recipe on press-expert demos, seed 1) as it is",
                  "# against P1s1 with close_hold=10, as above"] + p1 + [""]
    if rows:
        lines += block("Grasp traces (trace_grasps.py) of P1s1's plain run, init states 45-49", rows) + holding(rows)
    text = "\n".join(lines).rstrip() + "\n"
    (HERE / "summary.txt").write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
