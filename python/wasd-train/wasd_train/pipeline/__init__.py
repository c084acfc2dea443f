"""Train every model of the WA-SpecDec experiment from LIBERO demonstrations and export them.

    python -m wasd_train.pipeline --demos data/libero/libero_object --out models/libero_object \
        --budget-minutes 180 --seed 0

Stages (each gets a share of ``--budget-minutes`` and stops on time, see ``SHARES``), one module each:

0. ``data``              the HDF5 demos read, split (the last demo of each task file held out),
                         actions converted and normalized, flattened into ``Frames``;
1. ``vae``               small conv VAE on the training frames (latent [C_vae, S/8, S/8]), then frozen;
2. ``ar_target``         OpenVLA-shaped VLA: patch encoder + GELU projector + transformers Llama
                         decoder, 7 action tokens per step (OpenVLA 256-bin codec), token CE;
3. ``wa_target``         base (= the AR target) frozen; WAB (frozen VAE -> phi_tok -> 4-layer
                         VideoEncoder -> SpatialAlign -> f_bias) + LoRA (peft) on the Llama +
                         training-only next-frame latent head; ``L_action + 0.1 * L_video``;
   ``wa_novideo_target`` the same without the video loss (ablation);
4. ``drafter_ar``, ``drafter_wa``  EAGLE-style drafters distilled by KL from each frozen target
                         (module ``drafter``);
5. ``export``            every model in the ONNX contract (docs/MODEL_CONTRACT.md) with an ONNX Runtime
                         parity check, plus ``training_config.json`` (arguments, dims, data hash) and
                         ``training_log.json`` (losses, held-out metrics, parity) in each model directory.

The rest of the package: ``common`` (constants, the knobs set from the command line, seeded
streams), ``training`` (what the training stages share: batches, losses, evaluation, schedule),
``context`` (one run's state, passed from stage to stage), ``driver`` (``run``: the stages in
order), ``cli`` (the options, grouped by stage, and ``main``).

``--ar-target-from DIR`` takes stage 2's AR target from an earlier export as is (e.g. a
closed-loop-tested one): it is evaluated on these demos and exported again, and the other stages
share the whole budget and build the WA arms and drafters on it.
``--targets-from DIR`` takes every target of an earlier run (``DIR/ar_target``, ``DIR/wa_target``)
as is and trains only stage 4, the drafters, with the whole budget (e.g. a set whose drafter got
too few steps because the cores were shared); the targets are exported again into ``--out``
(checked byte-identical) and ``DIR/wa_novideo_target`` is copied, so ``--out`` is a whole set.

Actions: the demos store the env convention (gripper -1 open / +1 close). The pipeline converts
the gripper to OpenVLA's dataset convention ``g = (1 - g_env) / 2`` (1 = open, 0 = close), computes
q01/q99 over the training actions (norm_stats key = the suite name) with the gripper masked
(not normalized), and tokenizes with ``openvla_bins``. Decoding + un-normalizing + LIBERO's
post-processing (``2g - 1``, binarize, sign flip; ``libero_gripper`` in the Rust codec) gives the
env action back; the round trip is measured on the data and logged (``action_roundtrip``).
"""

# The names below were the flat ``wasd_train.pipeline`` module's; they stay importable from the
# package. The knobs ``run`` sets (EOS_LOSS, LABEL_SIGMA_BINS, WARMUP_STEPS, INPUT_TOKEN_NOISE)
# live in ``common`` and are read there.
from ..models import TinyVLA  # noqa: F401
from ..tiny_tokenizer import EOS, VOCAB_BASE, build_tokenizer  # noqa: F401
from ..warm_start import load_target_weights  # noqa: F401
from .common import (  # noqa: F401
    ACTION_DIMS, LAMBDA_VIDEO, PARITY_TOL, STAGES, SHARES, TRAIN_FRACTION, DRAFTER_CACHE_FRACTION,
    sha256_file, INPUT_TOKEN_NOISE_DEFAULT, ABLATION_PAIR, SEED_STRIDE, stage_rng, AUTOCAST_CHOICES,
    write_json,
)
from .data import (  # noqa: F401
    update_content_hash, expand_demo_paths, resize_box, load_demos, split_episodes,
    gripper_env_to_openvla, libero_gripper, to_dataset_actions, clip_fractions, norm_stats_from,
    normalize_actions, roundtrip_report, Frames, random_shift, pixel_values, PROPRIO_INPUTS,
    proprio_spec, make_dims,
)
from .training import (  # noqa: F401
    Clock, stage_shares, stage_seconds, set_lr, proprio_rows, image_rows, seq_batch,
    decoder_forward, action_loss, action_metrics, per_dim_metrics, action_rows,
    greedy_action_tokens, eval_target, corrupt_action_inputs, WeightEma, autocast,
)
from .vae import (  # noqa: F401
    VAE, VaeMean, train_vae,
)
from .ar_target import (  # noqa: F401
    train_ar_target, frozen_ar_result,
)
from .wa_target import (  # noqa: F401
    VideoHead, make_wa, video_losses, train_wa_target, eval_video, load_wa_target,
)
from .drafter import (  # noqa: F401
    target_cache, drafter_batch, drafter_forward, drafter_kl, train_drafter,
)
from .export import (  # noqa: F401
    target_manifest, export_target, export_drafter,
)
from .context import RunContext  # noqa: F401
from .driver import (  # noqa: F401
    check_run_args, run,
)
from .cli import (  # noqa: F401
    parser, main,
)

__all__ = [
    "TinyVLA",
    "EOS",
    "VOCAB_BASE",
    "build_tokenizer",
    "load_target_weights",
    "ACTION_DIMS",
    "LAMBDA_VIDEO",
    "PARITY_TOL",
    "STAGES",
    "SHARES",
    "TRAIN_FRACTION",
    "DRAFTER_CACHE_FRACTION",
    "sha256_file",
    "INPUT_TOKEN_NOISE_DEFAULT",
    "ABLATION_PAIR",
    "SEED_STRIDE",
    "stage_rng",
    "AUTOCAST_CHOICES",
    "write_json",
    "update_content_hash",
    "expand_demo_paths",
    "resize_box",
    "load_demos",
    "split_episodes",
    "gripper_env_to_openvla",
    "libero_gripper",
    "to_dataset_actions",
    "clip_fractions",
    "norm_stats_from",
    "normalize_actions",
    "roundtrip_report",
    "Frames",
    "random_shift",
    "pixel_values",
    "PROPRIO_INPUTS",
    "proprio_spec",
    "make_dims",
    "Clock",
    "stage_shares",
    "stage_seconds",
    "set_lr",
    "proprio_rows",
    "image_rows",
    "seq_batch",
    "decoder_forward",
    "action_loss",
    "action_metrics",
    "per_dim_metrics",
    "action_rows",
    "greedy_action_tokens",
    "eval_target",
    "corrupt_action_inputs",
    "WeightEma",
    "autocast",
    "VAE",
    "VaeMean",
    "train_vae",
    "train_ar_target",
    "frozen_ar_result",
    "VideoHead",
    "make_wa",
    "video_losses",
    "train_wa_target",
    "eval_video",
    "load_wa_target",
    "target_cache",
    "drafter_batch",
    "drafter_forward",
    "drafter_kl",
    "train_drafter",
    "target_manifest",
    "export_target",
    "export_drafter",
    "RunContext",
    "check_run_args",
    "run",
    "parser",
    "main",
]
