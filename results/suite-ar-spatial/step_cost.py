"""Where an AR-target training step's time goes on this CPU (run with .venv-train/bin/python):
the decoder forward+backward+AdamW step at the pipeline's default dims and sequence (batch 32,
BOS + 64 image tokens + prompt + 7 action tokens = 102 rows), with eager attention (what the
pipeline uses), SDPA, and torch.compile; its achieved GFLOP/s against plain MKL GEMMs of the
same shapes. Usage: step_cost.py [--threads 2] [--compile]"""
import argparse
import time

import torch
import torch.nn.functional as F

from wasd_train import models, pipeline


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (slow to build)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    d = pipeline.make_dims(pipeline.parser().parse_args(["--demos", "-", "--out", "-"]))
    b, t = 32, 102
    x = torch.randn(b, t, d.hidden)
    lab = torch.full((b, t), -100)
    lab[:, -8:] = torch.randint(0, d.vocab, (b, 8))
    per_layer = 2 * d.hidden * d.hidden + 2 * d.hidden * d.kv_heads * d.head_dim + 3 * d.hidden * d.intermediate
    flops = 3 * 2 * b * t * (d.layers * per_layer + d.hidden * d.vocab)  # fwd + ~2x for bwd, GEMMs only

    def build(attn):
        m = models.TinyVLA(d)
        m.lm.config._attn_implementation = attn
        return m

    def fwd(m, x):
        return pipeline.decoder_forward(m.lm, x)[0]

    def time_it(name, m, f):
        opt = torch.optim.AdamW(m.parameters(), lr=1e-3)

        def step():
            logits = f(m, x)
            loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), lab.reshape(-1), ignore_index=-100)
            opt.zero_grad()
            loss.backward()
            opt.step()

        for _ in range(3):
            step()
        t0 = time.perf_counter()
        for _ in range(a.steps):
            step()
        dt = (time.perf_counter() - t0) / a.steps
        print(f"{name:28s} {dt * 1000:6.0f} ms/step  {flops / dt / 1e9:5.1f} GFLOP/s (GEMM FLOPs only)")

    print(f"dims: {d.layers} layers x {d.hidden}, MLP {d.intermediate}, vocab {d.vocab}; batch {b} x {t} rows; "
          f"{a.threads} threads; {flops / 1e9:.1f} GFLOP per step")
    time_it("eager attention (pipeline)", build("eager"), fwd)
    time_it("sdpa attention", build("sdpa"), fwd)
    if a.compile:
        time_it("sdpa + torch.compile", build("sdpa"), torch.compile(fwd))
    for m_, k_, n_ in [(b * t, d.hidden, d.intermediate), (b * t, d.intermediate, d.hidden)]:
        p, q = torch.randn(m_, k_), torch.randn(k_, n_)
        for _ in range(3):
            p @ q
        t0 = time.perf_counter()
        for _ in range(50):
            p @ q
        dt = (time.perf_counter() - t0) / 50
        print(f"GEMM {m_}x{k_} @ {k_}x{n_}: {2 * m_ * k_ * n_ / dt / 1e9:5.1f} GFLOP/s")


if __name__ == "__main__":
    main()
