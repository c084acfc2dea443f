"""Stage 2, the AR target: the OpenVLA-shaped VLA (patch encoder + GELU projector + Llama decoder,
7 action tokens per step) trained on the action tokens, or taken as is from an earlier export
(``--ar-target-from``/``--targets-from``: ``frozen_ar_result``)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from ..models import TinyVLA
from ..warm_start import load_target_weights, load_widened_weights, saved_dims
from . import common
from .common import sha256_file, stage_rng, write_json
from .data import Frames, pixel_values, random_shift
from .export import export_target
from .training import (Clock, WeightEma, action_loss, action_metrics, autocast, corrupt_action_inputs, decoder_forward,
                       eval_target, seq_batch, set_lr)


def train_ar_target(model: TinyVLA, train: Frames, held: Frames, clock: Clock, log, bs: int, lr: float, shift: int = 0,
                    ema: float = 0.0, amp: str = "off", seed: int = 0):
    """Train the AR target in place (batches, shifts and input noise from ``stage_rng(1, seed)``).
    With ``ema`` > 0 the model ends holding the weights' moving average (``WeightEma``; what gets
    exported as ``ar_target``), and the held-out metrics of the last raw weights go to ``res["ema"]``;
    the returned ``WeightEma``'s ``swap`` brings the raw weights back (None without ``ema``).
    ``amp``: the forward passes' precision (``autocast``)."""
    model.wab.requires_grad_(False)
    params = [p for n, p in model.named_parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.01)
    avg = WeightEma(params, ema) if ema > 0 else None
    rng = stage_rng(1, seed)
    hist, step = [], 0
    model.train()
    while not clock.done(step):
        idx = rng.integers(0, len(train), size=min(bs, len(train)))
        (img,) = random_shift(rng, shift, train.images[idx])
        fed = corrupt_action_inputs(rng, train.tokens[idx], common.INPUT_TOKEN_NOISE)
        with autocast(amp):
            x, lab, _, _ = seq_batch(model, train, idx, use_wab=False, pv=pixel_values(img), inputs=fed)
            logits, _ = decoder_forward(model.lm, x)
        logits = logits.float()
        loss = action_loss(logits, lab)
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if avg is not None:
            avg.update()
        if step % 25 == 0:
            acc, bins = action_metrics(logits.detach(), lab)
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "action_ce": loss.item(),
                         "token_acc": acc, "mean_abs_bin_err": bins, "lr": cur})
            log(f"ar_target step {step:5d} action_ce {loss.item():.4f} acc {acc:.3f} |bin err| {bins:.2f}")
        step += 1
    model.eval()
    model.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist}
    if avg is not None:
        raw = {"heldout": eval_target(model, held, use_wab=False), "train_eval": eval_target(model, train, use_wab=False, max_n=96)}
        log(f"ar_target: {step} steps, raw (last) weights held-out {raw['heldout']}")
        avg.swap()
        res["ema"] = {"decay": avg.decay, "updates": avg.updates, "exported": "the moving average (ar_target_raw: the last weights)",
                      "raw": raw}
    res.update(heldout=eval_target(model, held, use_wab=False), train_eval=eval_target(model, train, use_wab=False, max_n=96))
    log(f"ar_target: {step} steps, held-out {res['heldout']}{' (EMA weights)' if avg is not None else ''}")
    return res, avg


def frozen_ar_result(ar: TinyVLA, train: Frames, held: Frames, src: Path, use_wab: bool = False) -> dict:
    """A target stage's record when the target is taken as is: no steps, its metrics on this run's
    held-out and training frames, and the source export's own training log (its history)."""
    src_log = src / "training_log.json"
    return {"steps": 0, "seconds": 0.0, "history": [], "frozen_from": str(src),
            "source_training_log": json.loads(src_log.read_text()) if src_log.is_file() else None,
            "heldout": eval_target(ar, held, use_wab=use_wab), "train_eval": eval_target(ar, train, use_wab=use_wab, max_n=96)}


def init_ar(ctx) -> TinyVLA:
    """The AR target before training: seeded, its weights from the warm-start export (widened with
    --widen), the robot state's standardization set (from the export when it had one, else from
    this run's training frames); the warm start and the state recorded."""
    args, d, init_dir, log = ctx.args, ctx.d, ctx.init_dir, ctx.log
    common_rec, summary = ctx.common, ctx.summary
    torch.manual_seed(args.seed)
    ar = TinyVLA(d)
    if ctx.targets_dir is not None:
        common_rec["targets_from"] = summary["targets_from"] = {"dir": str(ctx.targets_dir)}
    if init_dir is not None:
        key = "init_from" if ctx.frozen_dir is None else "ar_target_from"
        loaded = (load_widened_weights(ar, init_dir, log, noise=args.widen_noise, seed=args.seed) if ctx.widen
                  else load_target_weights(ar, init_dir, log))
        common_rec[key] = {**loaded, "dir": str(init_dir),
                           "decoder_sha256": sha256_file(init_dir / "decoder_model_merged.onnx"),
                           "norm_stats": ("from the init model's manifest" if ctx.norm_mode == "init"
                                          else "re-fitted on this run's training actions (--norm-stats data)")}
        summary[key] = common_rec[key]
    if d.proprio_dim:  # the state's standardization: from the init export when it had one, else these demos'
        if init_dir is not None and saved_dims(init_dir).proprio_dim:
            src = f"{init_dir} (warm start)"
        else:
            ar.vision.proprio.set_stats(ctx.train.proprio.mean(0), ctx.train.proprio.std(0))
            src = "this run's training frames (mean, std)"
        common_rec["proprio"] = summary["proprio"] = {
            **{k: v for k, v in ctx.pspec.items()}, "dim": d.proprio_dim, "standardization_from": src,
            "center": ar.vision.proprio.center.tolist(), "scale": ar.vision.proprio.scale.tolist()}
        log(f"proprio: {ctx.pspec['hdf5']} [{d.proprio_dim}], center {common_rec['proprio']['center']}, "
            f"scale {common_rec['proprio']['scale']} ({src})")
    return ar


def fit_ar(ctx, ar: TinyVLA):
    """Train the AR target (or, taken as is, evaluate it): its record, its config and the moving
    average (None without --ema)."""
    args, log, train, held, frozen_dir = ctx.args, ctx.log, ctx.train, ctx.held, ctx.frozen_dir
    if frozen_dir is not None:  # the AR target as is: evaluated on this run's data, exported again, not trained
        log(f"ar_target: {frozen_dir} as is ({ctx.flag}): no AR training; its budget share goes to the other stages")
        ar.requires_grad_(False)
        r_ar, ar_avg = frozen_ar_result(ar, train, held, frozen_dir), None
        log(f"ar_target: held-out {r_ar['heldout']}")
        ar_cfg = {"trainable": "none: the exported AR target of --ar-target-from, unchanged",
                  "source_training_config": json.loads((frozen_dir / "training_config.json").read_text())}
    else:
        r_ar, ar_avg = train_ar_target(ar, train, held, ctx.stage_clock("ar_target"), log, args.batch, args.lr,
                                       args.augment_shift, ema=args.ema, amp=args.autocast, seed=args.seed)
        ar_cfg = {"trainable": "vision encoder + projector + Llama (all)",
                  "lr": args.lr, "batch": args.batch, "loss": "L_action (CE on the 7 action tokens, HL-Gauss soft labels when label_sigma_bins > 0; + EOS with --eos-loss)",
                  "eos_loss": common.EOS_LOSS, "label_sigma_bins": common.LABEL_SIGMA_BINS,
                  "input_token_noise": common.INPUT_TOKEN_NOISE, "autocast": args.autocast,
                  "ema": ({"decay": args.ema, "weights": "exponential moving average of the trainable weights (WeightEma)"}
                          if ar_avg is not None else None)}
    return r_ar, ar_cfg, ar_avg


def export_raw(ctx, ar: TinyVLA, r_ar: dict, ar_cfg: dict, ar_avg: WeightEma) -> None:
    """With --ema: the paired control, the same run's last weights unaveraged, to ``out/ar_target_raw``."""
    args, out, names = ctx.args, ctx.out, ctx.names
    ar_avg.swap()
    raw = {k: v for k, v in r_ar.items() if k not in ("heldout", "train_eval", "ema")} | r_ar["ema"]["raw"]
    raw_exp = export_target(ar, False, out / "ar_target_raw", names["ar_target"] + "-raw", ctx.tok, ctx.st, ctx.suite,
                            ctx.ref_image, ctx.ref_instr, ctx.log, ctx.ref_proprio)
    raw["parity"] = raw_exp["parity"]
    write_json(out / "ar_target_raw" / "training_config.json",
               ctx.stage_cfg("ar_target", {**ar_cfg, "name": names["ar_target"] + "-raw",
                                           "ema": {"decay": args.ema, "weights": "the last weights, NOT averaged: "
                                                   "the paired control of ar_target (same run, same steps)"}}))
    write_json(out / "ar_target_raw" / "training_log.json",
               {"stage": "ar_target", "name": names["ar_target"] + "-raw", "data_sha256": ctx.data["data_sha256"], **raw})
    ctx.summary["stages"]["ar_target_raw"] = {k: v for k, v in raw.items() if k != "history"}
    ar_avg.swap()


def run_stage(ctx) -> None:
    """Stage 2 of a run: the AR target initialized, trained (or taken as is), exported (with the
    raw-weights control under --ema) and recorded."""
    ar = init_ar(ctx)
    r_ar, ar_cfg, ar_avg = fit_ar(ctx, ar)
    if ar_avg is not None:  # the paired control first: the same run's last weights, unaveraged
        export_raw(ctx, ar, r_ar, ar_cfg, ar_avg)
    ctx.ar = ar
    ctx.ar_exp = ctx.finish_target("ar_target", ar, False, r_ar, ar_cfg)
    if ctx.frozen_dir is not None:
        same = sha256_file(ctx.out / "ar_target" / "decoder_model_merged.onnx") == ctx.common["ar_target_from"]["decoder_sha256"]
        ctx.log(f"ar_target: exported again from {ctx.frozen_dir}; decoder_model_merged.onnx byte-identical to the source: {same}")
