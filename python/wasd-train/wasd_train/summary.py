"""Markdown tables of one pipeline run, from the files it wrote (nothing is re-measured):

    python -m wasd_train.summary models/libero_object

Per stage: steps, seconds, first and last logged training loss, held-out metrics and the worst
ONNX-vs-PyTorch parity; then the held-out next-frame latent loss against the
predict-the-current-frame baseline. Only the standard library is needed.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

TARGETS = ("ar_target", "ar_target_raw", "wa_target", "wa_novideo_target")  # ar_target_raw: --ema runs only
DRAFTERS = ("drafter_ar", "drafter_wa")


def _load(p: Path):
    return json.loads(p.read_text()) if p.is_file() else None


def _f(x, nd=4):
    return "–" if x is None else f"{x:.{nd}f}"


def _loss_key(hist):
    for k in ("action_ce", "recon_mse", "kl"):
        if hist and k in hist[0]:
            return k
    return None


def _first_last(hist):
    k = _loss_key(hist)
    if k is None:
        return "–"
    return f"{k} {hist[0][k]:.4f} → {hist[-1][k]:.4f} (step {hist[-1]['step']})"


def _parity(log):
    vals = [v for k, v in (log.get("parity") or {}).items() if k.startswith("max_abs") and isinstance(v, (int, float))]
    return f"{max(vals):.1e}" if vals else "–"


def _per_dim(h):
    pd = h.get("per_dim")  # pipelines before the per-dimension metrics do not have it
    if not pd:
        return ""
    out = f" (xyz {_f(pd.get('xyz_mean_abs_bin_err'), 1)}), gripper agreement {_f(pd.get('gripper_agreement'), 3)}"
    fr = h.get("free_running")  # greedy after the model's own tokens (pipelines before it do not have it)
    if fr:
        fpd = fr.get("per_dim", {})
        out += (f"; free-running: token acc {_f(fr.get('token_acc'), 3)}, bin err {_f(fr.get('mean_abs_bin_err'), 1)} "
                f"(xyz {_f(fpd.get('xyz_mean_abs_bin_err'), 1)}), gripper agreement {_f(fpd.get('gripper_agreement'), 3)}")
    return out


def stage_table(run: Path) -> str:
    rows = ["| stage | steps | s | training loss (first → last logged) | held-out | ONNX parity (max abs) |",
            "|---|---|---|---|---|---|"]
    vae = _load(run / "vae_training_log.json")
    if vae:
        rows.append(f"| vae | {vae['steps']} | {vae['seconds']} | {_first_last(vae.get('history'))} | "
                    f"recon MSE {_f(vae.get('heldout_recon_mse'))} | – |")
    for st in TARGETS + DRAFTERS:
        log = _load(run / st / "training_log.json")
        if not log:
            continue
        h = log.get("heldout") or {}
        loss = _first_last(log.get("history"))
        if st in DRAFTERS:
            loss += f"; {log.get('cached_frames', 0)} cached target frames"
            held = f"KL {_f(h.get('kl'))}, top-1 agreement with the target {_f(h.get('top1_agree_action_rows'), 3)}"
        else:
            held = (f"CE {_f(h.get('action_ce'))}, token acc {_f(h.get('token_acc'), 3)}, "
                    f"mean abs bin err {_f(h.get('mean_abs_bin_err'), 1)}{_per_dim(h)}")
        held = f"{held} ({h.get('frames', 0)} frames)" if h else "–"
        name = f"{st} (EMA {log['ema']['decay']})" if log.get("ema") else st
        rows.append(f"| {name} | {log['steps']} | {log['seconds']} | {loss} | {held} | {_parity(log)} |")
    return "\n".join(rows)


def video_table(run: Path) -> str:
    log = _load(run / "wa_target" / "training_log.json") or {}
    ve = (log.get("video_eval") or {})
    rows = ["| frames | WA video head g_eta(U_t) | predict the current frame (Z_t) | ratio |", "|---|---|---|---|"]
    for name, v in (("held-out", ve.get("heldout")), ("training subset", ve.get("train_subset"))):
        if v:
            rows.append(f"| {name} ({v['frames']}) | {v['video_mse_model']:.6f} | {v['video_mse_copy_baseline']:.6f} | "
                        f"{v['ratio_model_over_baseline']:.4f} |")
    return "\n".join(rows)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit("usage: python -m wasd_train.summary MODELS_DIR")
    run = Path(argv[0])
    s = _load(run / "pipeline_summary.json")
    if s is None:
        raise SystemExit(f"{run}: no pipeline_summary.json (not a finished wasd_train.pipeline run)")
    cfg = _load(run / "ar_target" / "training_config.json") or {}
    content = f", content `{s['data_content_sha256']}`" if "data_content_sha256" in s else ""
    print(f"data_sha256 `{s['data_sha256']}`{content}; total {s.get('seconds_total')} s; command: `{cfg.get('command', '?')}`")
    data = cfg.get("data", {})
    if data:
        print(f"\ntraining demos {len(data.get('train_demos', []))} ({data.get('train_frames')} frames), "
              f"held-out demos {len(data.get('heldout_demos', []))} ({data.get('heldout_frames')} frames)")
    print("\n" + stage_table(run))
    print("\nNext-frame latent MSE (`wa_target/training_log.json` → `video_eval`):\n")
    print(video_table(run))


if __name__ == "__main__":
    main()
