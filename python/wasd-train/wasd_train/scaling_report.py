"""The cost-scaling study's table and plot from `scripts/scaling-study.sh`'s bench runs.

Reads WORK/h*-l*/{scaling_model.json, bench.json} and writes OUT/scaling.json (one summary per
size), OUT/scaling.md (the table, how it was made) and OUT/scaling.png (per-action time and
speedup against decoder parameters).

    python -m wasd_train.scaling_report WORK --rates R1,R2,... --commit SHA --out docs/results
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

DECODE_STEPS = 6  # an action is 7 tokens: the prefill's, then 6 AR decode steps


def stage(row: dict, name: str) -> float:
    return dict(row["stage_median_ms"]).get(name, math.nan)


def paired(row: dict) -> float:
    """The bench's paired speedup (per-frame turns; older bench JSON: the ratio of medians)."""
    return row.get("speedup_paired", row["speedup_vs_baseline"])


def summarize_size(size_dir: Path) -> dict:
    """One size's AR row, its best lossless speculative row, and the cost split of AR."""
    model = json.loads((size_dir / "scaling_model.json").read_text())
    rows = json.loads((size_dir / "bench.json").read_text())
    ar = next(r for r in rows if r["autoregressive"])
    spec = [r for r in rows if not r["autoregressive"]]
    if any(r["tokens_differing_from_baseline"] != 0.0 for r in spec):
        raise ValueError(f"{size_dir}: a lossless config's tokens differ from AR")
    best = max(spec, key=paired)
    decode = DECODE_STEPS * ar["score_ms_per_round"]
    d = model["dims"]
    return {
        "size": size_dir.name, "hidden": d["hidden"], "layers": d["layers"],
        "decoder_parameters": model["decoder_parameters"],
        "ar_ms": ar["median_ms"], "vision_ms": stage(ar, "vision"), "prefill_ms": ar["prefill_ms"],
        "decode_step_ms": ar["score_ms_per_round"],
        # the share of an AR action spent in the 6 decode steps: speculation can only shrink this
        # part, so 1 / (1 - share) bounds any lossless speedup
        "decode_share": decode / ar["median_ms"],
        "speedup_bound": 1.0 / max(1e-9, 1.0 - decode / ar["median_ms"]),
        "configs": {r["name"]: {"ms": r["median_ms"], "speedup": r["speedup_vs_baseline"],
                                "speedup_paired": paired(r),
                                "accepted_length": r["accepted_length"],
                                "target_passes": r["target_passes_per_action"],
                                "verify_ms": r["score_ms_per_round"],
                                "draft_ms": stage(r, "draft"),
                                "agreement_delivered": r.get("agreement_delivered")} for r in spec},
        "best": best["name"], "best_ms": best["median_ms"], "best_speedup": paired(best),
        "best_speedup_of_medians": best["speedup_vs_baseline"],
        "queries": ar["queries"],
        "load_average": (size_dir / "loadavg").read_text().strip() if (size_dir / "loadavg").is_file() else None,
    }


def sizes(work: Path) -> list[dict]:
    out = [summarize_size(p) for p in work.glob("h*-l*") if (p / "bench.json").is_file()]
    return sorted(out, key=lambda s: s["decoder_parameters"])


def first_reaching(rows: list[dict], target: float) -> dict | None:
    return next((r for r in rows if r["best_speedup"] >= target), None)


def table(rows: list[dict]) -> list[str]:
    lines = ["| target (hidden x layers) | decoder params | AR ms/action | vision | prefill | decode step | "
             "decode share | bound 1/(1-share) | best lossless | its ms | speedup (paired) | of medians | accepted length | "
             "verify pass / AR step |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b = r["configs"][r["best"]]
        lines.append(
            f"| {r['hidden']} x {r['layers']} | {r['decoder_parameters'] / 1e6:.1f}M | {r['ar_ms']:.2f} | "
            f"{r['vision_ms']:.2f} | {r['prefill_ms']:.2f} | {r['decode_step_ms']:.2f} | "
            f"{100 * r['decode_share']:.0f}% | {r['speedup_bound']:.2f}x | {r['best'].split(' ', 1)[1]} | "
            f"{r['best_ms']:.2f} | **{r['best_speedup']:.2f}x** | {r['best_speedup_of_medians']:.2f}x | "
            f"{b['accepted_length']:.2f} | {b['verify_ms'] / r['decode_step_ms']:.2f} |")
    return lines


def config_table(rows: list[dict]) -> list[str]:
    """Every lossless config's paired speedup and accepted length per size."""
    shapes = sorted({n.split(" ", 1)[1] for r in rows for n in r["configs"]})
    lines = ["| target | " + " | ".join(shapes) + " |", "|---|" + "---|" * len(shapes)]
    for r in rows:
        by_shape = {n.split(" ", 1)[1]: c for n, c in r["configs"].items()}
        cells = [f"{by_shape[s]['speedup_paired']:.2f}x ({by_shape[s]['accepted_length']:.2f})" if s in by_shape else "-"
                 for s in shapes]
        lines.append(f"| {r['hidden']} x {r['layers']} | " + " | ".join(cells) + " |")
    return lines


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["decoder_parameters"] / 1e6 for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(x, [r["ar_ms"] for r in rows], "o-", label="AR")
    a.plot(x, [r["best_ms"] for r in rows], "s-", label="best lossless speculation")
    a.plot(x, [r["prefill_ms"] for r in rows], ":", label="AR prefill alone")
    a.set(xscale="log", yscale="log", xlabel="decoder parameters (M)", ylabel="ms per action (median)",
          title="per-action time, 1 intra-op thread")
    a.legend()
    b.plot(x, [r["best_speedup"] for r in rows], "s-", label="measured (best lossless / AR)")
    b.plot(x, [r["speedup_bound"] for r in rows], "--", label="bound: decoding free")
    b.axhline(1.5, color="grey", lw=0.8)
    b.axhline(1.0, color="black", lw=0.8)
    b.set(xscale="log", xlabel="decoder parameters (M)", ylabel="speedup over AR", title="lossless speedup")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def report(rows: list[dict], rates: str, commit: str) -> str:
    hit = first_reaching(rows, 1.5)
    biggest = rows[-1]
    reach = (f"first at {hit['hidden']} x {hit['layers']} ({hit['decoder_parameters'] / 1e6:.0f}M)" if hit else
             f"not reached up to {biggest['decoder_parameters'] / 1e6:.0f}M decoder parameters "
             f"(best {max(r['best_speedup'] for r in rows):.2f}x)")
    return "\n".join([
        "# How the cost grows with the target (scaling study)",
        "",
        f"Made by `./scripts/scaling-study.sh` at {commit} (one `wasd bench` run per size, configs side by side "
        "and interleaved; ratios within a row are the measurement, absolute times depend on the machine's load). "
        "Targets: random weights (`python -m wasd_train.scaling_models`), the bundled contract and vision encoder, "
        "decoder width x depth as listed (head width 32, grouped-query KV heads, MLP 3x), graphs rewritten "
        "as the bundled ones are; each with an EAGLE drafter head at its width (one layer, 8-row prompt window). "
        f"Acceptance is held at the bundled drafter's measured agreement with its target, per action position "
        f"1..6: `{rates}` (`wasd bench --agreement`, see `crates/cli/src/bench/agreement.rs`): the real drafter "
        "runs and is paid for, its proposal is replaced by the AR token with that probability, exact "
        "verification decides every token (tokens differing from AR: 0 at every size). 30 recorded "
        "LIBERO-Object frames, ONNX Runtime CPU, 1 intra-op thread.",
        "",
        *table(rows),
        "",
        "Every lossless config, paired speedup over AR (accepted length):",
        "",
        *config_table(rows),
        "",
        "decode share: the 6 AR decode steps' part of an AR action (prefill and vision are the rest); "
        "speculation can only shrink that part, so `1 / (1 - share)` bounds any lossless speedup at that size. "
        "verify pass / AR step: what one target pass over the draft costs against one AR decode step (1 would "
        "mean scoring the extra tokens is free). With about 2 tokens decided per round and a verify pass "
        "costing more than a step, decoding gets well under 2x faster, and prefill (which speculation "
        "cannot touch and which grows with the model as fast as decoding on a CPU) keeps the whole action "
        "further from it.",
        "",
        "Load average (1, 5, 15 min) at the end of each size's run: "
        + "; ".join(f"{r['hidden']} x {r['layers']}: {r['load_average'] or 'not recorded'}" for r in rows)
        + f" ({os.cpu_count()} CPUs).",
        "",
        f"Speculation reaching 1.5x over AR: **{reach}**.",
        "",
        "![per-action time and speedup against decoder parameters](scaling.png)",
        "",
    ])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path)
    ap.add_argument("--rates", required=True)
    ap.add_argument("--commit", required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    rows = sizes(a.work)
    if not rows:
        raise SystemExit(f"no h*-l*/bench.json under {a.work}")
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "scaling.json").write_text(json.dumps({"rates": a.rates, "commit": a.commit, "sizes": rows}, indent=2) + "\n")
    plot(rows, a.out / "scaling.png")
    (a.out / "scaling.md").write_text(report(rows, a.rates, a.commit))
    print(f"wrote {a.out}/scaling.md, scaling.png, scaling.json ({len(rows)} sizes)")


if __name__ == "__main__":
    main()
