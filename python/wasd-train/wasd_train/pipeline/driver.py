"""The driver: one pipeline run as a sequence of stage calls on a ``RunContext``.

``run`` = ``prepare_run`` (the knobs, the budget split, the warm-start directories checked before
any demo is read) -> ``load_data`` -> ``start_records`` -> ``vae.run_stage`` ->
``ar_target.run_stage`` -> (``--ar-only`` ends here) ``wa_target.run_stage`` ->
``drafter.run_stage`` -> ``RunContext.finish_run`` (``pipeline_summary.json``)."""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from ..onnx_contract import versions
from ..tiny_tokenizer import VOCAB_BASE, build_tokenizer, encode_prompt
from ..warm_start import WarmStartError, check_dims, manifest_norm_stats, saved_dims, widen_factor
from . import ar_target, common, drafter, vae, wa_target
from .common import STAGES
from .context import RunContext
from .data import (Frames, clip_fractions, load_demos, make_dims, norm_stats_from, proprio_spec, roundtrip_report,
                   split_episodes, to_dataset_actions)
from .training import WeightEma, stage_shares


def check_run_args(args) -> None:
    """Option values and combinations that cannot mean anything, refused before anything is read or
    written (``main`` turns the ``ValueError`` into a usage error)."""
    if getattr(args, "seed", 0) < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    n = getattr(args, "dagger_fail_max_steps", None)
    if n is not None and n < 1:
        raise ValueError(f"--dagger-fail-max-steps must be >= 1, got {n}")
    w = getattr(args, "drafter_prompt_window", None)
    if w is not None and w < 1:
        raise ValueError(f"--drafter-prompt-window must be >= 1, got {w}")
    if getattr(args, "widen", False) and not getattr(args, "init_from", None):
        raise ValueError("--widen widens the --init-from export: give --init-from")
    noise = getattr(args, "widen_noise", 0.001)
    if not (noise >= 0 and math.isfinite(noise)):
        raise ValueError(f"--widen-noise must be a finite number >= 0, got {noise}")
    if getattr(args, "autocast", "off") != "off" and getattr(args, "targets_from", None):
        raise ValueError("--targets-from trains only the drafters, which --autocast does not cover: it does not apply")
    trains_ar = (("--init-from", getattr(args, "init_from", None)), ("--ar-only", args.ar_only),
                 ("--ema", args.ema), ("--norm-stats data", getattr(args, "norm_stats", "init") == "data"))
    if getattr(args, "targets_from", None):
        if Path(args.out).resolve() == Path(args.targets_from).resolve():
            raise ValueError("--targets-from: --out must be another directory (the targets are exported again there)")
        for flag, bad in (("--ar-target-from", getattr(args, "ar_target_from", None)),) + trains_ar:
            if bad:
                raise ValueError(f"--targets-from takes every target as is (only the drafters are trained): {flag} does not apply")
    if getattr(args, "ar_target_from", None):
        for flag, bad in trains_ar:
            if bad:
                raise ValueError(f"--ar-target-from takes the AR target as is (no AR training): {flag} does not apply")


def set_knobs(args) -> None:
    """The run-wide knobs the training loops read (``common``), from the command line."""
    if not 0.0 <= float(args.input_token_noise) <= 1.0:
        raise ValueError(f"--input-token-noise must be a probability in [0, 1], got {args.input_token_noise}")
    common.INPUT_TOKEN_NOISE = float(args.input_token_noise)
    if args.ema:  # refused before any demo is read
        WeightEma.check_decay(args.ema)
    common.EOS_LOSS = bool(args.eos_loss)
    common.LABEL_SIGMA_BINS = float(args.label_sigma_bins)
    common.WARMUP_STEPS = int(args.warmup_steps)


def prepare_run(args, log) -> RunContext:
    """Seeds, threads, the budget split and the warm-start directories, each checked (dimensions,
    norm stats, kind) before the demos are read."""
    set_knobs(args)
    t_start = time.time()
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    torch.set_num_threads(args.threads)
    check_run_args(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    budget = args.budget_minutes * 60.0
    targets_dir = Path(args.targets_from) if getattr(args, "targets_from", None) else None
    if targets_dir is not None:  # every target as is: the AR target by --ar-target-from's path
        for stage in ("ar_target", "wa_target"):
            if not (targets_dir / stage / "manifest.json").is_file():
                raise WarmStartError(f"--targets-from {targets_dir}: no {stage}/manifest.json (not a pipeline output)")
        frozen_dir = targets_dir / "ar_target"
    else:
        frozen_dir = Path(args.ar_target_from) if getattr(args, "ar_target_from", None) else None
    shares = stage_shares(frozen_ar=frozen_dir is not None, drafters_only=targets_dir is not None)
    stage_s = {k: budget * v for k, v in shares.items()}
    d = make_dims(args)
    init_dir = Path(args.init_from) if getattr(args, "init_from", None) else frozen_dir
    flag = "--init-from" if frozen_dir is None else "--ar-target-from" if targets_dir is None else "--targets-from"
    norm_mode = getattr(args, "norm_stats", "init")
    widen = bool(getattr(args, "widen", False))
    if init_dir is not None:  # refuse before the demos are read: same dimensions, a readable export
        if widen:  # or a narrower one, by one integer factor
            widen_factor(saved_dims(init_dir), d)
        else:
            check_dims(d, init_dir)
        manifest_norm_stats(init_dir, args.unnorm_key)
        if (init_dir / "world_bias.onnx").exists():
            raise WarmStartError(f"{flag} {init_dir}: a world-aware export; the AR stage starts from an AR target")
    if targets_dir is not None:
        check_dims(d, targets_dir / "wa_target")
        if manifest_norm_stats(targets_dir / "wa_target", args.unnorm_key)[1] != manifest_norm_stats(init_dir, args.unnorm_key)[1]:
            raise WarmStartError(f"--targets-from {targets_dir}: wa_target and ar_target have different norm_stats "
                                 "(not one pipeline run's targets)")
    tok = build_tokenizer()
    return RunContext(args=args, log=log, t_start=t_start, out=out, budget=budget, shares=shares, stage_s=stage_s, d=d,
                      tok=tok, targets_dir=targets_dir, frozen_dir=frozen_dir, init_dir=init_dir, flag=flag,
                      norm_mode=norm_mode, widen=widen)


def load_data(ctx: RunContext) -> None:
    """The demos, the train/held-out split, the action norm stats (the warm-start export's unless
    --norm-stats data) and the frames."""
    args, log, tok, init_dir = ctx.args, ctx.log, ctx.tok, ctx.init_dir
    ctx.pspec = pspec = proprio_spec(ctx.d)
    ctx.data = data = load_demos(args.demos, ctx.d.image, log, labels=args.labels,
                                 dagger_fail_max_steps=args.dagger_fail_max_steps, proprio=pspec["hdf5"] if pspec else None)
    ctx.eps = eps = data["episodes"]
    ctx.suite = suite = args.unnorm_key or data["suite"]
    ctx.tr_idx, ctx.ho_idx = tr_idx, ho_idx = split_episodes(eps, args.heldout_per_task)
    train_actions_env = np.concatenate([eps[i]["actions"] for i in tr_idx])
    st = norm_stats_from(to_dataset_actions(train_actions_env))
    if init_dir is not None:
        key, st_init = manifest_norm_stats(init_dir, suite)
        if ctx.norm_mode == "init":  # keep the warm-start model's bins: its tokens keep their meaning
            log(f"warm start: norm_stats[{key}] from {init_dir}/manifest.json {st_init} (these demos' own: {st})")
            st = st_init
        else:  # --norm-stats data: the weights start from the export, the bins are re-fitted
            log(f"warm start: weights only; norm_stats[{suite}] re-fitted on these demos {st} "
                f"(the init model's norm_stats[{key}] {st_init} are not used: its action tokens change meaning)")
    ctx.st = st
    ctx.clipped = clip_fractions(train_actions_env, st)
    log(f"training action values outside the q01/q99 in use (clipped to the end bins), per dimension: {ctx.clipped}")
    ctx.train = train = Frames(eps, tr_idx, tok, st)
    ctx.held = held = Frames(eps, ho_idx, tok, st)
    ctx.rt = rt = roundtrip_report(np.concatenate([e["actions"] for e in eps]), st)
    log(f"data sha256 {data['data_sha256']}, content sha256 {data['data_content_sha256']}; {len(eps)} demos -> train {len(tr_idx)} ({len(train)} frames), "
        f"held-out {len(ho_idx)} ({len(held)} frames); norm_stats[{suite}] {st}")
    log(f"action round trip: {rt}")
    unk = [i for i in train.instructions + held.instructions if 0 in encode_prompt(tok, i)]
    if unk:
        log(f"warning: instructions with <unk> pieces: {unk}")


def start_records(ctx: RunContext) -> None:
    """The run's record every model directory's ``training_config.json`` starts with, the summary,
    the models' names and the reference frame their exports are checked on."""
    args, data, eps, d, st, suite = ctx.args, ctx.data, ctx.eps, ctx.d, ctx.st, ctx.suite
    tr_idx, ho_idx = ctx.tr_idx, ctx.ho_idx
    ctx.common = {
        "pipeline": "wasd_train.pipeline", "command": args.command_line, "seed": args.seed,
        "budget_minutes": args.budget_minutes, "stage_budget_seconds": ctx.stage_s, "threads": args.threads,
        "dims": asdict(d), "data": {"data_sha256": data["data_sha256"], "data_content_sha256": data["data_content_sha256"], "files": data["files"], "suite": data["suite"],
                                     "dagger_fail_max_steps": data["dagger_fail_max_steps"], "dagger_truncated": data["dagger_truncated"],
                                     "train_demos": [f"{eps[i]['file']}/{eps[i]['demo']}" for i in tr_idx],
                                     "heldout_demos": [f"{eps[i]['file']}/{eps[i]['demo']}" for i in ho_idx],
                                     "train_frames": len(ctx.train), "heldout_frames": len(ctx.held), "image_size": d.image,
                                     "resize": "integer box (area) average from the stored frame size to image_size (none when equal)",
                                     "frames_rotated_180": "by wasd_sim.collect (image_rotated_180 attr); rotated here otherwise"},
        "actions": {"norm_stats_key": suite, "norm_stats": st, "normalization": "OpenVLA BOUNDS_Q99 (q01/q99 of the training actions), gripper masked",
                    "gripper": "demos: env -1 open / +1 close; trained on OpenVLA dataset convention g=(1-g_env)/2 (1 open, 0 close); "
                               "at run time decode -> un-normalize -> libero_gripper (2g-1, sign, flip) gives the env command",
                    "roundtrip": ctx.rt, "codec": "openvla_bins", "vocab_base": VOCAB_BASE,
                    "clipped_fraction_per_dim": ctx.clipped,
                    "norm_stats_source": ("init model" if ctx.init_dir is not None and ctx.norm_mode == "init" else "training actions"),
                    "labels": {"requested": args.labels, "hdf5_keys": data["label_keys"]}},
        "augmentation": {"random_shift_px": args.augment_shift, "applies_to": "ar_target, wa_target, wa_novideo_target (I_t and I_t+1 shifted alike)"},
        "warmup_steps": args.warmup_steps,
        "label_sigma_bins": common.LABEL_SIGMA_BINS,
        "versions": versions(),
    }
    ctx.summary = {"data_sha256": data["data_sha256"], "data_content_sha256": data["data_content_sha256"], "norm_stats": st, "stages": {}}
    ctx.stage_train_s = {}
    ctx.names = {k: f"wasd-{suite}-{k.replace('_', '-')}" for k in STAGES}


def set_reference_frame(ctx: RunContext) -> None:
    """The frame every export's reference cases run on: the middle of the first held-out demo."""
    eps, ho_idx = ctx.eps, ctx.ho_idx
    ref_ep = eps[ho_idx[0]] if ho_idx else eps[0]
    ctx.ref_image, ctx.ref_instr = ref_ep["frames"][len(ref_ep["frames"]) // 2], ref_ep["instruction"]
    ctx.ref_proprio = ref_ep["proprio"][len(ref_ep["frames"]) // 2] if ctx.d.proprio_dim else None


def run(args, log=print) -> dict:
    """Every stage of one run (see the module's docstring); returns ``pipeline_summary.json``'s content."""
    ctx = prepare_run(args, log)
    load_data(ctx)
    start_records(ctx)
    vae.run_stage(ctx)
    set_reference_frame(ctx)
    ar_target.run_stage(ctx)
    if args.ar_only:
        return ctx.finish_run(ar_only=True)
    wa_target.run_stage(ctx)
    drafter.run_stage(ctx)
    return ctx.finish_run(video_heldout=ctx.video_heldout)
