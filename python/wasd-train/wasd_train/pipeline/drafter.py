"""Stage 4, the drafters: EAGLE-style one-layer drafters distilled by KL from a frozen target
(``drafter_ar`` from the AR target, ``drafter_wa`` from the WA target) on a cache of the target's
teacher-forced outputs."""

from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F

from ..models import Drafter, TinyDims, TinyVLA, causal_bias
from .common import ACTION_DIMS, DRAFTER_CACHE_FRACTION, stage_rng, write_json
from .data import Frames
from .export import export_drafter
from .training import Clock, decoder_forward, seq_batch, set_lr


@torch.no_grad()
def target_cache(model: TinyVLA, data: Frames, idx: np.ndarray, use_wab: bool, bs: int = 32, deadline: float | None = None,
                 window: int | None = None):
    """Teacher-forced target pass for drafter distillation: per example the drafter inputs
    (embeds[1:], hidden[:-1]) and the target logits of the rows that matter for drafting.
    ``window`` (a drafter ``prompt_window``): keep only the last ``window`` of the prompt's rows
    (the drafter's prefill rows), as the Rust drafter feeds them; RoPE sees relative positions only,
    so the kept rows start at position 0."""
    out = []
    for s in range(0, len(idx), bs):
        if deadline is not None and s > 0 and time.time() > deadline:
            break
        ii = idx[s: s + bs]
        x, lab, n_pre, _ = seq_batch(model, data, ii, use_wab)
        logits, hidden = decoder_forward(model.lm, x)
        for b, npre in enumerate(n_pre):
            t = npre + ACTION_DIMS  # real length (prefill + 7 actions)
            s0 = 0 if window is None else max(0, npre - window)  # drafter rows 0..npre-1 are its prefill
            out.append({"embeds": x[b, 1 + s0:t].clone(), "hidden": hidden[b, s0: t - 1].clone(),
                        # drafter row r predicts target logits at r+1; rows npre-2 .. t-2
                        "rows": (npre - 2 - s0, t - 1 - s0), "p": F.softmax(logits[b, npre - 1: t], -1).clone()})
    return out


def drafter_batch(cache, sel):
    t = max(c["embeds"].shape[0] for c in (cache[i] for i in sel))
    e = torch.stack([F.pad(cache[i]["embeds"], (0, 0, 0, t - cache[i]["embeds"].shape[0])) for i in sel])
    h = torch.stack([F.pad(cache[i]["hidden"], (0, 0, 0, t - cache[i]["hidden"].shape[0])) for i in sel])
    return e, h, t


def drafter_forward(drafter: Drafter, d: TinyDims, e, h, t):
    b = e.shape[0]
    emp = torch.zeros(b, d.kv_heads, 0, d.head_dim)
    return drafter(e, h, causal_bias(t, 0, b), torch.arange(t)[None].expand(b, t), emp, emp)[0]


def drafter_kl(drafter, d, cache, sel):
    e, h, t = drafter_batch(cache, sel)
    q = F.log_softmax(drafter_forward(drafter, d, e, h, t), -1)
    loss, agree, n = 0.0, 0.0, 0
    for b, i in enumerate(sel):
        r0, r1 = cache[i]["rows"]
        p = cache[i]["p"]
        qq = q[b, r0:r1]
        loss = loss + (p * (torch.log(p.clamp_min(1e-12)) - qq)).sum(-1).mean()
        # agreement on the action rows that produce drafts (a2..a7): rows r0+1 .. r1-1
        agree += (qq[1:-1].argmax(-1) == p[1:-1].argmax(-1)).float().sum().item()
        n += p.shape[0] - 2
    return loss / len(sel), agree / max(n, 1)


def train_drafter(drafter: Drafter, target: TinyVLA, use_wab: bool, train: Frames, held: Frames, clock: Clock, log,
                  bs: int, lr: float, name: str, window: int | None = None, seed: int = 0):
    d = target.d
    rng = stage_rng(3, seed)
    t0 = time.time()
    order = stage_rng(4, seed).permutation(len(train))  # random subset if the cache runs out of time
    cache = target_cache(target, train, order, use_wab, deadline=t0 + DRAFTER_CACHE_FRACTION * clock.seconds, window=window)
    n_cache = len(cache)
    log(f"{name}: cached target outputs for {n_cache}/{len(train)} frames in {time.time() - t0:.1f} s")
    res = fit_drafter(drafter, d, cache, clock, rng, bs, lr, log, prefix=f"{name} ") | {"cached_frames": n_cache}
    if len(held):
        hidx = np.linspace(0, len(held) - 1, min(len(held), 128)).astype(np.int64)
        with torch.no_grad():
            hc = target_cache(target, held, hidx, use_wab, window=window)
        res["heldout"] = heldout_kl(drafter, d, hc)
        log(f"{name}: {res['steps']} steps, held-out {res['heldout']}")
    return res


def fit_drafter(drafter: Drafter, d: TinyDims, cache: list[dict], clock: Clock, rng: np.random.Generator, bs: int,
                lr: float, log, prefix: str = "", log_every: int = 25) -> dict:
    """The drafter optimisation on a ready cache of target outputs (``target_cache``'s entries):
    AdamW, warm-up + cosine ``set_lr``, gradient clipping at 1, batches drawn with replacement from
    ``rng``, until ``clock`` is done. The pipeline's drafter stage and ``wasd-distill-drafter``
    (python/wasd-export) both train with it."""
    params = [p for p in drafter.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    hist, step = [], 0
    drafter.train()
    while not clock.done(step):
        sel = rng.integers(0, len(cache), size=min(bs, len(cache)))
        loss, agree = drafter_kl(drafter, d, cache, sel)
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if step % log_every == 0:
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "kl": loss.item(), "top1_agree": agree, "lr": cur})
            log(f"{prefix}step {step:5d} kl {loss.item():.4f} top1 agreement {agree:.3f}")
        step += 1
    drafter.eval()
    drafter.requires_grad_(False)
    return {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist}


@torch.no_grad()
def heldout_kl(drafter: Drafter, d: TinyDims, cache: list[dict], bs: int = 32) -> dict:
    """Held-out KL and top-1 agreement on the action rows that produce drafts, over a cache."""
    kls, ags = [], []
    for s in range(0, len(cache), bs):
        sel = list(range(s, min(s + bs, len(cache))))
        k, a = drafter_kl(drafter, d, cache, sel)
        kls.append(k.item() * len(sel))
        ags.append(a * len(sel))
    return {"kl": sum(kls) / len(cache), "top1_agree_action_rows": sum(ags) / len(cache), "frames": len(cache)}


def run_stage(ctx) -> None:
    """Stage 4 of a run: ``drafter_ar`` on the AR target and ``drafter_wa`` on the WA target, each
    distilled, exported (checked on its target's reference prefill) and recorded."""
    args, d, out, names = ctx.args, ctx.d, ctx.out, ctx.names
    for stage, target, use_wab, texp, tname in (("drafter_ar", ctx.ar, False, ctx.ar_exp, names["ar_target"]),
                                                 ("drafter_wa", ctx.wa, True, ctx.wa_exp, names["wa_target"])):
        torch.manual_seed(args.seed + 20)
        dr = Drafter(d, target.lm)
        window = getattr(args, "drafter_prompt_window", None)
        r_dr = train_drafter(dr, target, use_wab, ctx.train, ctx.held, ctx.stage_clock(stage), ctx.log,
                             args.batch_drafter, args.lr_drafter, stage, window=window, seed=args.seed)
        ddir = out / stage
        r_dr["parity"] = export_drafter(dr, d, ddir, names[stage], tname, texp, ctx.tok, ctx.log, window=window)
        write_json(ddir / "training_config.json", ctx.stage_cfg(stage, {
            "target": tname, "loss": "KL(p_target || q_draft) on the action rows (EAGLE alignment, docs/MODEL_CONTRACT.md 6.6)",
            "lr": args.lr_drafter, "batch": args.batch_drafter, "world_aware_prefill": use_wab,
            "prompt_window": window}))
        write_json(ddir / "training_log.json", {"stage": stage, "name": names[stage], "target": tname,
                                                "data_sha256": ctx.data["data_sha256"], **r_dr})
        ctx.summary["stages"][stage] = {k: v for k, v in r_dr.items() if k != "history"}
