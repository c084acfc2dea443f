"""Two summaries the README cites that no other tool prints (run by run.sh).

  summaries.py receptacle CLOSED_LOOP.jsonl   # failed episodes: range of the closest object-to-basket distance, those within 10 cm
  summaries.py replay REPLAY.json             # per-axis error and error by tenth of the episode
"""
import json
import sys


def main() -> None:
    kind, path = sys.argv[1], sys.argv[2]
    if kind == "receptacle":
        rows = [json.loads(line) for line in open(path)]
        d = [r["min_object_receptacle_m"] * 100 for r in rows if not r["success"]]
        print(f"{len(d)} failed episodes: min object-receptacle distance {min(d):.1f} ... {max(d):.1f} cm")
        print(f"failed episodes whose object came within 10 cm of the basket: {sum(x < 10 for x in d)} "
              f"({', '.join(f'{x:.1f}' for x in sorted(d) if x < 10) or '-'} cm)")
    elif kind == "replay":
        o = json.load(open(path))["overall"]
        print("mean abs err per axis:", {k: round(v, 3) for k, v in o["mean_abs_err"].items()})
        print("xyz err by tenth of the episode:", [round(v, 3) for v in o["xyz_err_by_tenth_mean"]])
    else:
        sys.exit(f"unknown summary {kind!r}")


if __name__ == "__main__":
    main()
