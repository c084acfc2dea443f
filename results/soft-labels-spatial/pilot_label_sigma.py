"""Pilot that chose --label-sigma-bins: the AR target alone, one-hot CE vs HL-Gauss soft labels,
same data / seconds / core. Usage (what produced pilot.log, on the first two LIBERO-Spatial task files):
    .venv-train/bin/python results/soft-labels-spatial/pilot_label_sigma.py DEMO_DIR 330 0,2,4
"""
import sys, json, time, numpy as np, torch
from types import SimpleNamespace as NS
from wasd_train import pipeline as P
from wasd_train.models import TinyVLA
from wasd_train.tiny_tokenizer import build_tokenizer
torch.set_num_threads(1)
demo_dir, seconds = sys.argv[1], float(sys.argv[2])
sigmas = [float(x) for x in sys.argv[3].split(",")]
a = NS(hidden=128, layers=6, heads=4, kv_heads=2, intermediate=384, image=128, vision_width=96, vae_channels=4, wab_width=32)
d = P.make_dims(a); tok = build_tokenizer()
data = P.load_demos([demo_dir], d.image, log=lambda m: None)
eps = data["episodes"]; tr, ho = P.split_episodes(eps, 1)
st = P.norm_stats_from(P.to_dataset_actions(np.concatenate([eps[i]["actions"] for i in tr])))
train, held = P.Frames(eps, tr, tok, st), P.Frames(eps, ho, tok, st)
print(f"train {len(train)} frames, held {len(held)}", flush=True)
for s in sigmas:
    P.LABEL_SIGMA_BINS = s
    torch.manual_seed(0)
    m = TinyVLA(d)
    r, _ = P.train_ar_target(m, train, held, P.Clock(seconds, None), lambda msg: None, 32, 2e-3, 4)
    print(json.dumps({"sigma": s, "steps": r["steps"], "heldout": r["heldout"], "train": r["train_eval"]}), flush=True)
