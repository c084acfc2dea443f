"""Stage 1, the VAE: a small conv VAE trained on the training frames (I_t and I_t+1 alike), then
frozen; its encoder half (``VaeMean``, ``vae_encoder.onnx``) lives inside the WA targets."""

from __future__ import annotations

import json
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .common import stage_rng, write_json
from .data import Frames, pixel_values
from .training import Clock, set_lr


class VAE(nn.Module):
    """Small conv VAE: [B,3,S,S] -> (mean, logvar) [B,C,S/8,S/8] -> reconstruction."""

    def __init__(self, c: int, width: int = 32):
        super().__init__()
        w = width
        self.c = c
        self.enc = nn.Sequential(
            nn.Conv2d(3, w, 4, 2, 1), nn.SiLU(), nn.Conv2d(w, 2 * w, 4, 2, 1), nn.SiLU(),
            nn.Conv2d(2 * w, 2 * w, 4, 2, 1), nn.SiLU(), nn.Conv2d(2 * w, 2 * c, 3, 1, 1))
        self.dec = nn.Sequential(
            nn.Conv2d(c, 2 * w, 3, 1, 1), nn.SiLU(), nn.ConvTranspose2d(2 * w, 2 * w, 4, 2, 1), nn.SiLU(),
            nn.ConvTranspose2d(2 * w, w, 4, 2, 1), nn.SiLU(), nn.ConvTranspose2d(w, 3, 4, 2, 1))

    def forward(self, x):
        mu, logvar = self.enc(x).chunk(2, dim=1)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar.clamp(-10, 10))
        return self.dec(z), mu, logvar


class VaeMean(nn.Module):
    """Frozen encoder half (``vae_encoder.onnx``): pixel_values -> latent mean [B,C,S/8,S/8]."""

    def __init__(self, vae: VAE):
        super().__init__()
        self.enc = vae.enc
        self.c = vae.c

    def forward(self, x):
        return self.enc(x)[:, : self.c]


def train_vae(vae: VAE, train: Frames, held: Frames, clock: Clock, log, bs: int, lr: float, beta: float = 1e-3,
              seed: int = 0):
    opt = torch.optim.AdamW(vae.parameters(), lr=lr, weight_decay=0.0)
    rng = stage_rng(0, seed)
    hist, step = [], 0
    vae.train()
    while not clock.done(step):
        idx = rng.integers(0, len(train), size=min(bs, len(train)))
        # both I_t and I_{t+1} frames are training images for the compressor
        imgs = np.where(rng.random(len(idx))[:, None, None, None] < 0.5, train.images[idx], train.next[idx])
        x = pixel_values(imgs)
        rec, mu, logvar = vae(x)
        l_rec = F.mse_loss(rec, x)
        l_kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).mean()
        loss = l_rec + beta * l_kl
        cur = set_lr(opt, lr, step, clock.frac())
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 0:
            hist.append({"step": step, "t": round(time.time() - clock.t0, 1), "recon_mse": l_rec.item(), "kl": l_kl.item(), "lr": cur})
            log(f"vae step {step:5d} recon {l_rec.item():.4f} kl {l_kl.item():.3f}")
        step += 1
    vae.eval()
    vae.requires_grad_(False)
    res = {"steps": step, "seconds": round(time.time() - clock.t0, 1), "history": hist}
    ev = held if len(held) else train
    with torch.no_grad():
        x = pixel_values(ev.images[:: max(1, len(ev) // 256)])
        mu = vae.enc(x)[:, : vae.c]
        res["heldout_recon_mse"] = F.mse_loss(vae.dec(mu), x).item()
        res["latent_mean"] = mu.mean().item()
        res["latent_std"] = mu.std().item()
    log(f"vae: {step} steps, held-out recon mse (posterior mean) {res['heldout_recon_mse']:.4f}")
    return res


def run_stage(ctx) -> None:
    """Stage 1 of a run: train the VAE (not with --ar-only; with --targets-from its record comes from
    the WA target's log, the VAE being inside it); its log goes to ``out/vae_training_log.json``."""
    args = ctx.args
    ctx.r_vae = None
    if ctx.targets_dir is not None:  # inside the WA target taken as is: its record comes from its log
        ctx.r_vae = json.loads((ctx.targets_dir / "wa_target" / "training_log.json").read_text()).get("vae")
    elif not args.ar_only:
        torch.manual_seed(args.seed)
        ctx.vae = VAE(ctx.d.vae_channels)
        r_vae = train_vae(ctx.vae, ctx.train, ctx.held, ctx.stage_clock("vae"), ctx.log, args.batch_vae, args.lr_vae,
                          seed=args.seed)
        ctx.r_vae = r_vae
        ctx.summary["stages"]["vae"] = {k: v for k, v in r_vae.items() if k != "history"}
        # the VAE lives inside the WA targets (vae_encoder.onnx); its log goes to out/vae_training_log.json
        write_json(ctx.out / "vae_training_log.json", {"stage": "vae", "data_sha256": ctx.data["data_sha256"], **r_vae})
