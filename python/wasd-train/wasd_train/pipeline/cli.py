"""The command line of ``python -m wasd_train.pipeline``: its options grouped by the stage they
configure, and ``main`` (usage errors before anything is written, the run's log in
``--out/pipeline.log``)."""

from __future__ import annotations

import argparse
import importlib
import time
from pathlib import Path

from . import common
from .common import AUTOCAST_CHOICES, INPUT_TOKEN_NOISE_DEFAULT
from .data import PROPRIO_INPUTS, make_dims
from .driver import check_run_args, run


def parser():
    """The options of a run, by stage; the help's text is the package's docstring."""
    doc = importlib.import_module(__package__).__doc__
    ap = argparse.ArgumentParser(prog="python -m wasd_train.pipeline", description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_argument_group('run', 'where the run writes, its budget, its seed')
    g.add_argument("--out", required=True)
    g.add_argument("--budget-minutes", type=float, default=180.0, help="total wall-clock budget (default ~3 h on 2 cores)")
    g.add_argument("--seed", type=int, default=0,
                    help="seeds the models' initialisation and every stage's batch order, augmentation and "
                         "input noise (stage_rng); 0 reproduces every committed run")
    g.add_argument("--threads", type=int, default=2)
    g.add_argument("--max-steps", type=int, default=None, help="cap steps per stage (smoke tests)")
    g.add_argument("--ar-only", action="store_true",
                    help="train and export only the AR target, with the whole budget (fitting experiments)")
    g = ap.add_argument_group('data', 'the demonstrations (wasd_sim.collect / wasd_eval.dagger HDF5) and their labels')
    g.add_argument("--demos", nargs="+", required=True, help="HDF5 files or directories (searched recursively)")
    g.add_argument("--unnorm-key", default=None, help="norm_stats key (default: the suite name in the demos)")
    g.add_argument("--heldout-per-task", type=int, default=1, help="demos held out per task file")
    g.add_argument("--labels", choices=["expert", "executed"], default="expert",
                   help="expert: the noise-free expert_actions where the demos have them (DART); executed: actions")
    g.add_argument("--dagger-fail-max-steps", type=int, default=None, metavar="N",
                   help="keep only the first N steps of each failed DAgger rollout (wasd_eval.dagger files)")
    g = ap.add_argument_group('warm start', 'where stage 2 (the AR target) or every target comes from')
    g.add_argument("--init-from", default=None, metavar="DIR",
                    help="warm start: an exported target directory (e.g. a previous run's ar_target) whose "
                         "weights start the AR stage, read from its ONNX files and checked against its "
                         "reference; its model dimensions are kept, and its action norm_stats unless --norm-stats data")
    g.add_argument("--ar-target-from", default=None, metavar="DIR",
                    help="the AR target is this exported AR target as is (no AR training; weights read from its "
                         "ONNX files and checked against its reference, its norm_stats kept): the run trains the "
                         "VAE, the WA arms and the drafters on it, the AR stage's budget share split among them")
    g.add_argument("--targets-from", default=None, metavar="DIR",
                    help="every target is taken as is from DIR, a pipeline output (DIR/ar_target, DIR/wa_target; "
                         "weights read from their ONNX files and checked against their references, exported again "
                         "into --out; DIR/wa_novideo_target copied): the run trains only the two drafters, which "
                         "share the whole budget (e.g. a drafter that got too few steps in its set's run)")
    g.add_argument("--widen", action="store_true",
                    help="with --init-from: the init export may be narrower, by one integer factor in hidden size, "
                         "MLP width, heads and key/value heads (head size, depth, vision encoder equal): its weights "
                         "are tiled so the wide model starts with the same logits (checked against its reference), "
                         "then perturbed by --widen-noise to break the copies' symmetry")
    g.add_argument("--widen-noise", type=float, default=0.001, metavar="R",
                    help="with --widen: Gaussian noise of R times each tiled tensor's standard deviation (default 0.001; the log and training_config.json record how far it moved the reference logits)")
    g.add_argument("--norm-stats", choices=["init", "data"], default="init",
                    help="with --init-from: init keeps the init model's q01/q99 (its action tokens keep their "
                         "meaning; actions outside clip to the end bins); data re-fits them on this run's "
                         "training actions (e.g. DAgger labels with a wider range than the demos)")
    g = ap.add_argument_group('model size', "the targets' dimensions (every warm start keeps them)")
    g.add_argument("--image", type=int, default=128)
    g.add_argument("--patch", type=int, default=None,
                   help="vision patch size (default image/8: 64 image tokens); image/patch squared image tokens")
    g.add_argument("--token-merge", type=int, default=1,
                   help="merge k x k neighbouring patches into one image token after the vision block "
                        "(2: 16 image tokens instead of 64, a decoder step ~half as long)")
    g.add_argument("--hidden", type=int, default=128)
    g.add_argument("--layers", type=int, default=6)
    g.add_argument("--heads", type=int, default=4)
    g.add_argument("--kv-heads", type=int, default=2)
    g.add_argument("--intermediate", type=int, default=384)
    g.add_argument("--vision-width", type=int, default=96)
    g.add_argument("--proprio", choices=list(PROPRIO_INPUTS), default="none",
                   help="robot state given to the target beside the image (added to every image token by a "
                        "zero-initialized MLP; vision_encoder.onnx gets a 'proprio' input, the manifest a 'proprio' "
                        "key): gripper = the two finger joint positions (obs/gripper_states, robosuite "
                        "robot0_gripper_qpos); none = image only (every model before it)")
    g.add_argument("--vision-stem", choices=["patch", "conv"], default="patch",
                   help="patch: one 16x16 conv per patch (ViT); conv: 3x3 stride-2 conv stack to the same grid")
    g.add_argument("--vae-channels", type=int, default=4)
    g.add_argument("--wab-width", type=int, default=32)
    g = ap.add_argument_group('every stage')
    g.add_argument("--warmup-steps", type=int, default=50, help="linear LR warm-up per stage")
    g = ap.add_argument_group('stage 1: VAE')
    g.add_argument("--batch-vae", type=int, default=32)
    g.add_argument("--lr-vae", type=float, default=2e-3)
    g = ap.add_argument_group('stages 2-3: the targets', "the AR target's optimizer; the WA targets share the batch and these loss and input options")
    g.add_argument("--batch", type=int, default=32)
    g.add_argument("--lr", type=float, default=2e-3)
    g.add_argument("--ema", type=float, default=0.0, metavar="DECAY",
                   help="export the AR target as an exponential moving average of its weights with this decay "
                        "(e.g. 0.999; 0 = off, the last weights); the last weights go to ar_target_raw/ beside it")
    g.add_argument("--autocast", choices=AUTOCAST_CHOICES, default="off",
                   help="precision of the target stages' training forward passes: bf16 = torch.autocast with bfloat16 "
                        "(faster on CPUs with AMX / AVX-512 BF16; weights, optimizer, losses, evaluation and export stay "
                        "float32; the VAE and drafters always train in float32)")
    g.add_argument("--augment-shift", type=int, default=4,
                   help="random image translation (pixels) while training the targets; 0 = off")
    g.add_argument("--eos-loss", action="store_true", help="also train the EOS label after the 7 action tokens")
    g.add_argument("--label-sigma-bins", type=float, default=common.LABEL_SIGMA_BINS,
                   help="HL-Gauss soft action labels: Gaussian width in bins (0 = one-hot token CE)")
    g.add_argument("--input-token-noise", type=float, default=INPUT_TOKEN_NOISE_DEFAULT,
                   help="AR and WA targets: replace each fed-back action token (decoder input, not label) "
                        "by a random action token with this probability")
    g = ap.add_argument_group('stage 3: WA targets')
    g.add_argument("--lr-wa", type=float, default=2e-3)
    g.add_argument("--lora-r", type=int, default=8)
    g = ap.add_argument_group('stage 4: drafters')
    g.add_argument("--batch-drafter", type=int, default=32)
    g.add_argument("--lr-drafter", type=float, default=2e-3)
    g.add_argument("--drafter-prompt-window", type=int, default=None, metavar="K",
                   help="the drafters attend to the last K rows of the prompt only (manifest prompt_window): "
                        "their prefill per action costs K rows instead of the whole prompt's (default: the whole prompt)")
    return ap


def main(argv=None):
    import sys

    ap = parser()
    args = ap.parse_args(argv)
    try:
        make_dims(args)
    except ValueError as e:  # before anything is written
        ap.error(str(e))
    try:
        check_run_args(args)
    except ValueError as e:
        ap.error(str(e))
    args.command_line = "python -m wasd_train.pipeline " + " ".join(sys.argv[1:] if argv is None else argv)
    logf = Path(args.out) / "pipeline.log"
    logf.parent.mkdir(parents=True, exist_ok=True)
    fh = open(logf, "w")  # this run's log only: every other file of --out is rewritten too

    def log(msg):
        line = f"[{time.strftime('%H:%M:%S')}] {msg}"
        print(line, flush=True)
        fh.write(line + "\n")
        fh.flush()

    run(args, log)

