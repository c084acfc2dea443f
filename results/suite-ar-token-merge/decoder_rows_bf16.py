"""Decoder-only step cost (forward + backward + AdamW on random inputs, batch 32, the pipeline's
default dims) at 64 vs 16 image tokens (--token-merge 1 / 2: 102 vs 54 rows), in float32 and
under bfloat16 autocast (AMX on this VM). Run with .venv-train/bin/python; output in
decoder-rows-bf16.txt."""
import time, torch, torch.nn.functional as F
from wasd_train import models, pipeline
torch.set_num_threads(2); torch.manual_seed(0)
for merge in (1, 2):
    d = pipeline.make_dims(pipeline.parser().parse_args(["--demos", "-", "--out", "-", "--token-merge", str(merge)]))
    b, t = 32, 38 + d.num_patches
    x = torch.randn(b, t, d.hidden); lab = torch.full((b, t), -100); lab[:, -8:] = torch.randint(0, d.vocab, (b, 8))
    for bf in (False, True):
        m = models.TinyVLA(d); opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
        def step():
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf):
                logits = pipeline.decoder_forward(m.lm, x)[0]
            loss = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), lab.reshape(-1), ignore_index=-100)
            opt.zero_grad(); loss.backward(); opt.step()
        for _ in range(3): step()
        t0 = time.time()
        for _ in range(10): step()
        print(f"merge {merge} rows {t} bf16 {bf}: {(time.time()-t0)/10*1000:.0f} ms/step")
