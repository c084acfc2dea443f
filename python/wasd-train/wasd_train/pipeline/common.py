"""What every stage of the pipeline shares: the run-wide constants, the knobs ``run`` sets from the
command line (read by the training loops at call time), the seeded random streams and two small
file helpers."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

ACTION_DIMS = 7
# OpenVLA also trains the EOS after the 7 action tokens. The runtime decodes exactly 7 tokens and
# never needs it, and with short budgets EOS (1/8 of all labels, the most frequent class) is an
# attractor for greedy decoding, so it is off by default (--eos-loss turns it on).
EOS_LOSS = False
# HL-Gauss soft labels: each action token's target is a Gaussian (sigma in bins) over the
# neighbouring action bins instead of a one-hot, so predicting bin 127 for a label of 128 costs
# little and the 256-way CE learns the bins' order (Farebrother et al. 2024, "Stop Regressing").
# 0 = plain one-hot CE. Set from --label-sigma-bins.
LABEL_SIGMA_BINS = 2.0
LAMBDA_VIDEO = 0.1
PARITY_TOL = 1e-4
STAGES = ["vae", "ar_target", "wa_target", "wa_novideo_target", "drafter_ar", "drafter_wa"]
# Share of the budget per training stage; the remaining 0.04 is kept for loading the demos. The
# AR target gets the most: every other model starts from it or imitates it, and it is the one
# whose closed-loop success everything else is measured against. The two WA arms get the same
# share, so the video-loss ablation is compute-matched.
SHARES = {"vae": 0.05, "ar_target": 0.52, "wa_target": 0.13, "wa_novideo_target": 0.13,
          "drafter_ar": 0.065, "drafter_wa": 0.065}
# Within a stage, training stops at this fraction of its share; the rest pays for its held-out
# evaluation and export (and, for the drafters, the target-output cache is capped at
# DRAFTER_CACHE_FRACTION). Time a stage leaves unused goes to the next one (``stage_seconds``).
TRAIN_FRACTION = 0.85
DRAFTER_CACHE_FRACTION = 0.35

WARMUP_STEPS = 50  # set from --warmup-steps
INPUT_TOKEN_NOISE_DEFAULT = 0.6  # the single-task fitting runs A, F, G, H, I (docs/RESULTS.md)
INPUT_TOKEN_NOISE = 0.0  # set from --input-token-noise (AR and WA targets; drafters are distilled on the data's tokens)

# The video-loss ablation pair: both arms train for the same number of seconds.
ABLATION_PAIR = ("wa_target", "wa_novideo_target")

AUTOCAST_CHOICES = ("off", "bf16")

# the streams of the stages' batch order, augmentation and input noise: stream k of a run with
# --seed s is default_rng(k + SEED_STRIDE * s), so seed 0 keeps the streams of every earlier run
SEED_STRIDE = 1000


def stage_rng(stream: int, seed: int = 0) -> np.random.Generator:
    """The numpy generator of a stage's stream ``stream`` under the run's ``--seed`` ``seed``."""
    return np.random.default_rng(stream + SEED_STRIDE * seed)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def write_json(path: Path, obj):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)) + "\n")

