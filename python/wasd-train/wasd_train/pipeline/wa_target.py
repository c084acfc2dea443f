"""Stage 3, the world-aware targets: the AR target frozen, plus the world bias (the frozen VAE's
encoder -> phi_tok -> 4-layer VideoEncoder -> SpatialAlign -> f_bias) and LoRA on the Llama, trained
on ``L_action + lambda * L_video`` through a training-only next-frame latent head (``wa_target``),
or on ``L_action`` alone (``wa_novideo_target``, the ablation)."""

from __future__ import annotations

import copy
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..models import TinyDims, TinyVLA, WabEncoder, spatial_align
from ..warm_start import WarmStartError, load_target_weights
from . import common
from .ar_target import frozen_ar_result
from .common import LAMBDA_VIDEO, sha256_file, stage_rng
from .data import Frames, pixel_values, random_shift
from .training import (Clock, action_loss, action_metrics, autocast, corrupt_action_inputs, decoder_forward, eval_target,
                       seq_batch, set_lr)
from .vae import VAE, VaeMean


class VideoHead(nn.Module):
    """Training-only g_eta: world tokens U_t [B,Hz,Wz,C] -> predicted next latent [B,Hz,Wz,C_vae].
    Residual parameterization: prediction = Z_t + delta(U_t), the last layer zero-initialized, so
    training starts exactly at the predict-the-current-frame baseline."""

    def __init__(self, width: int, c_vae: int):
        super().__init__()
        self.fc1 = nn.Linear(width, 2 * width)
        self.fc2 = nn.Linear(2 * width, c_vae)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, u, z_t_nhwc):
        return z_t_nhwc + self.fc2(F.gelu(self.fc1(u)))


def make_wa(base: TinyVLA, vae: VAE, d: TinyDims, seed: int, lora_r: int):
    """Copy of the frozen base + frozen VAE encoder + fresh WAB (f_bias zero-init) + LoRA."""
    from peft import LoraConfig, get_peft_model

    torch.manual_seed(seed)
    model = copy.deepcopy(base)
    model.requires_grad_(False)
    model.wab.vae = copy.deepcopy(VaeMean(vae)).requires_grad_(False)
    model.wab.encoder = WabEncoder(d)
    nn.init.zeros_(model.wab.head.f_bias.weight)
    nn.init.zeros_(model.wab.head.f_bias.bias)
    model.wab.encoder.requires_grad_(True)
    model.wab.head.requires_grad_(True)
    cfg = LoraConfig(r=lora_r, lora_alpha=2 * lora_r, lora_dropout=0.0, bias="none",
                     target_modules=["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"])
    peft_model = get_peft_model(model.lm, cfg)
    return model, peft_model


def video_losses(model: TinyVLA, head: VideoHead, pv, pv_next):
    with torch.no_grad():
        z_t = model.wab.vae(pv).permute(0, 2, 3, 1)
        z_n = model.wab.vae(pv_next).permute(0, 2, 3, 1)
    u = model.wab.encoder(z_t.permute(0, 3, 1, 2))
    return F.mse_loss(head(u, z_t), z_n), F.mse_loss(z_t, z_n), u


def train_wa_target(model: TinyVLA, peft_model, train: Frames, held: Frames, clock: Clock, log, bs: int, lr: float,
                    lam: float, name: str, shift: int = 0, amp: str = "off", seed: int = 0):
    d = model.d
    head = VideoHead(d.wab_width, d.vae_channels)
    params = [p for p in model.parameters() if p.requires_grad]
    if lam > 0:
        params += list(head.parameters())
    n_lora = sum(p.numel() for n, p in model.lm.named_parameters() if p.requires_grad)
    n_wab = sum(p.numel() for p in model.wab.parameters() if p.requires_grad)
    log(f"{name}: trainable LoRA {n_lora} + WAB {n_wab} + video head {sum(p.numel() for p in head.parameters()) if lam > 0 else 0}")
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    rng = stage_rng(2, seed)
    hist, step = [], 0
    model.train()
    while not clock.done(step):
        idx = rng.integers(0, len(train), size=min(bs, len(train)))
        img, img_next = random_shift(rng, shift, train.images[idx], train.next[idx])
        pv = pixel_values(img)
        fed = corrupt_action_inputs(rng, train.tokens[idx], common.INPUT_TOKEN_NOISE)
        with autocast(amp):
            l_video, l_base, u = video_losses(model, head, pv, pixel_values(img_next))
            wb = model.wab.head(spatial_align(u, d.grid))
            x, lab, _, _ = seq_batch(model, train, idx, use_wab=True, world_bias=wb, pv=pv, inputs=fed)
            logits, _ = decoder_forward(model.lm, x)
        l_video, l_base, logits = l_video.float(), l_base.float(), logits.float()
        l_action = action_loss(logits, lab)
        loss = l_action + lam * l_video
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % 25 == 0:
            acc, bins = action_metrics(logits.detach(), lab)
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "loss": loss.item(), "action_ce": l_action.item(),
                         "video": l_video.item(), "video_copy_baseline": l_base.item(), "token_acc": acc,
                         "mean_abs_bin_err": bins, "lr": cur})
            log(f"{name} step {step:5d} action_ce {l_action.item():.4f} video {l_video.item():.5f} "
                f"(copy {l_base.item():.5f}) acc {acc:.3f}")
        step += 1
    model.eval()
    head.eval()
    # merge LoRA into the Llama weights (the exported decoder is one plain Llama)
    model.lm = peft_model.merge_and_unload()
    model.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist, "lambda_video": lam,
           "trainable": {"lora": n_lora, "wab": n_wab}}
    res["heldout"] = eval_target(model, held, use_wab=True)
    res["train_eval"] = eval_target(model, train, use_wab=True, max_n=96)
    if lam > 0:
        res["video_eval"] = {"heldout": eval_video(model, head, held), "train_subset": eval_video(model, head, train, max_n=256)}
    log(f"{name}: {step} steps, held-out {res['heldout']}")
    return res, head


@torch.no_grad()
def eval_video(model: TinyVLA, head: VideoHead, data: Frames, bs: int = 64, max_n: int | None = None) -> dict:
    """Next-frame latent MSE of g_eta vs the predict-the-current-frame baseline (all frames, or
    ``max_n`` evenly spaced ones)."""
    if len(data) == 0:
        return {}
    sel = np.arange(len(data)) if max_n is None or len(data) <= max_n else np.linspace(0, len(data) - 1, max_n).astype(np.int64)
    tot_m, tot_b, n = 0.0, 0.0, 0
    for s in range(0, len(sel), bs):
        sl = sel[s: s + bs]
        lv, lb, _ = video_losses(model, head, pixel_values(data.images[sl]), pixel_values(data.next[sl]))
        k = len(sl)
        tot_m += lv.item() * k
        tot_b += lb.item() * k
        n += k
    m, b = tot_m / n, tot_b / n
    return {"frames": n, "video_mse_model": m, "video_mse_copy_baseline": b, "ratio_model_over_baseline": m / b if b else float("nan"),
            "model_below_baseline": bool(m < b)}



def load_wa_target(d: TinyDims, tdir: Path, log) -> tuple[TinyVLA, dict]:
    """A world-aware export (``wa_target``: LoRA merged into the decoder, the world bias with its
    frozen VAE encoder) read back into a frozen ``TinyVLA`` built like the pipeline's WA targets
    (``make_wa``'s modules), checked against the export's reference."""
    if not (tdir / "world_bias.onnx").is_file():
        raise WarmStartError(f"{tdir}: no world_bias.onnx (not a world-aware export)")
    model = TinyVLA(d)
    model.wab.vae = VaeMean(VAE(d.vae_channels))
    model.wab.encoder = WabEncoder(d)
    report = load_target_weights(model, tdir, log, world_bias=True)
    return model.requires_grad_(False).eval(), report


def take_wa_as_is(ctx) -> None:
    """--targets-from: the WA target of the earlier run as is, exported again (the WA drafter's
    reference cases need it) and checked byte-identical; its no-video ablation copied."""
    log, out, src = ctx.log, ctx.out, ctx.targets_dir / "wa_target"
    wa, wa_load = load_wa_target(ctx.d, src, log)
    r_wa = frozen_ar_result(wa, ctx.train, ctx.held, src, use_wab=True)
    log(f"wa_target: {src} as is (--targets-from): held-out {r_wa['heldout']}")
    ctx.video_heldout = ((r_wa["source_training_log"] or {}).get("video_eval") or {}).get("heldout", {})
    ctx.wa_exp = ctx.finish_target("wa_target", wa, True, r_wa, {
        "trainable": "none: the exported WA target of --targets-from, unchanged", "targets_from": {**wa_load, "dir": str(src)},
        "source_training_config": json.loads((src / "training_config.json").read_text())})
    ctx.wa = wa
    for f in ("decoder_model_merged.onnx", "world_bias.onnx"):
        same = sha256_file(out / "wa_target" / f) == sha256_file(src / f)
        log(f"wa_target: exported again from {src}; {f} byte-identical to the source: {same}")
    ab = ctx.targets_dir / "wa_novideo_target"
    if ab.is_dir():  # no drafter uses it: copied
        shutil.rmtree(out / "wa_novideo_target", ignore_errors=True)
        shutil.copytree(ab, out / "wa_novideo_target")
        log(f"wa_novideo_target: copied from {ab} (--targets-from)")


def train_wa_pair(ctx, wa_cfg: dict) -> None:
    """The two WA arms on the AR target, compute-matched: ``wa_target`` with the video loss, then
    ``wa_novideo_target`` without it."""
    args, log, d, train, held = ctx.args, ctx.log, ctx.d, ctx.train, ctx.held
    wa, wa_peft = make_wa(ctx.ar, ctx.vae, d, args.seed + 10, args.lora_r)
    r_wa, _ = train_wa_target(wa, wa_peft, train, held, ctx.stage_clock("wa_target"), log, args.batch,
                              args.lr_wa, LAMBDA_VIDEO, "wa_target", args.augment_shift, amp=args.autocast,
                              seed=args.seed)
    ve = r_wa.get("video_eval", {}).get("heldout", {})
    if ve:
        log(f"HELD-OUT next-frame latent MSE: WA video head {ve['video_mse_model']:.6f} vs predict-current-frame "
            f"{ve['video_mse_copy_baseline']:.6f} (ratio {ve['ratio_model_over_baseline']:.4f}, below baseline: {ve['model_below_baseline']})")
    ctx.video_heldout = ve
    ctx.wa = wa
    ctx.wa_exp = ctx.finish_target("wa_target", wa, True, r_wa, {**wa_cfg, "loss": f"L_action + {LAMBDA_VIDEO} * L_video"})
    wn, wn_peft = make_wa(ctx.ar, ctx.vae, d, args.seed + 10, args.lora_r)
    r_wn, _ = train_wa_target(wn, wn_peft, train, held, ctx.stage_clock("wa_novideo_target"), log, args.batch,
                              args.lr_wa, 0.0, "wa_novideo_target", args.augment_shift, amp=args.autocast,
                              seed=args.seed)
    ctx.finish_target("wa_novideo_target", wn, True, r_wn, {**wa_cfg, "loss": "L_action only (ablation: WAB without the video loss)",
                                                             "video_head": None})


def run_stage(ctx) -> None:
    """Stage 3 of a run: the WA target and its no-video ablation (or, with --targets-from, the
    earlier run's as they are)."""
    args = ctx.args
    wa_cfg = {"base": ctx.names["ar_target"], "trainable": "WAB (phi_tok, 4-layer VideoEncoder, f_bias; VAE frozen) + LoRA",
              "lora": {"r": args.lora_r, "alpha": 2 * args.lora_r, "targets": "q,k,v,o,gate,up,down", "merged_for_export": True},
              "lr": args.lr_wa, "batch": args.batch, "video_head": "residual MLP: Z_t + MLP(U_t), last layer zero-init (training only)",
              "input_token_noise": common.INPUT_TOKEN_NOISE, "autocast": args.autocast}
    if ctx.targets_dir is not None:  # the WA target as is (exported again: the drafter's reference needs it)
        take_wa_as_is(ctx)
    else:
        train_wa_pair(ctx, wa_cfg)
