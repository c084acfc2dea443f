"""One pipeline run's state, handed from stage to stage (``driver.run``): the arguments, the data, the
records every stage adds to, and the steps each stage ends with (its clock, its config, its export
and logs)."""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..models import TinyDims, TinyVLA
from .common import ABLATION_PAIR, TRAIN_FRACTION, write_json
from .data import Frames
from .export import export_target
from .training import Clock, stage_seconds


@dataclass
class RunContext:
    """Everything a stage reads or adds to. Set by ``driver.prepare_run`` (arguments, budget, warm-start
    directories, dimensions, tokenizer), ``driver.load_data`` (demos, norm stats, frames) and
    ``driver.start_records`` (``common``: the config every model directory records; ``summary``:
    ``pipeline_summary.json``); the stages add their models and exports."""

    args: argparse.Namespace
    log: Callable[[str], None]
    t_start: float
    out: Path
    budget: float
    shares: dict
    stage_s: dict
    d: TinyDims
    tok: Any
    targets_dir: Path | None  # --targets-from: every target as is
    frozen_dir: Path | None  # the AR target as is (--ar-target-from, or --targets-from's ar_target)
    init_dir: Path | None  # the export the AR target's weights come from (--init-from or frozen_dir)
    flag: str  # the option that named init_dir, for messages
    norm_mode: str  # --norm-stats
    widen: bool
    # run.load_data
    pspec: dict | None = None
    data: dict = field(default_factory=dict)
    eps: list = field(default_factory=list)
    suite: str = ""
    tr_idx: list = field(default_factory=list)
    ho_idx: list = field(default_factory=list)
    st: dict = field(default_factory=dict)
    clipped: list = field(default_factory=list)
    rt: dict = field(default_factory=dict)
    train: Frames | None = None
    held: Frames | None = None
    # run.start_records
    common: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    stage_train_s: dict = field(default_factory=dict)
    names: dict = field(default_factory=dict)
    ref_image: Any = None
    ref_instr: str = ""
    ref_proprio: Any = None
    # the stages
    r_vae: dict | None = None
    vae: Any = None
    ar: TinyVLA | None = None
    ar_exp: dict | None = None
    wa: TinyVLA | None = None
    wa_exp: dict | None = None
    video_heldout: dict | None = None

    def stage_clock(self, stage: str) -> Clock:
        """The stage's training seconds (``stage_seconds``; with --ar-only the whole budget less the
        loading reserve and the AR stage's own slack), logged and recorded."""
        args, budget, shares = self.args, self.budget, self.shares
        if args.ar_only:  # the whole budget less the loading reserve and the AR stage's own slack
            reserve = 1.0 - sum(shares.values())
            sec = max(1.0, budget * (1.0 - reserve) - (1.0 - TRAIN_FRACTION) * shares[stage] * budget - (time.time() - self.t_start))
        else:
            sec = stage_seconds(stage, budget, time.time() - self.t_start, self.stage_train_s.get(ABLATION_PAIR[0]), shares)
        self.stage_train_s[stage] = round(sec, 1)
        self.log(f"{stage}: {sec:.0f} s of training (share {shares[stage] * budget:.0f} s)")
        return Clock(sec, args.max_steps)

    def stage_cfg(self, stage: str, extra: dict) -> dict:
        """A model directory's ``training_config.json``: the run's record plus the stage's own."""
        return {**self.common, "stage": stage, "name": self.names.get(stage), **extra}

    def finish_target(self, stage: str, model: TinyVLA, use_wab: bool, res: dict, extra_cfg: dict) -> dict:
        """Export a target into ``out/stage`` (with its parity check), write its config and log, and
        record it in the summary; returns the export (the drafters' reference cases come from it)."""
        tdir = self.out / stage
        exp = export_target(model, use_wab, tdir, self.names[stage], self.tok, self.st, self.suite, self.ref_image,
                            self.ref_instr, self.log, self.ref_proprio)
        res["parity"] = exp["parity"]
        write_json(tdir / "training_config.json", self.stage_cfg(stage, extra_cfg))
        write_json(tdir / "training_log.json", {"stage": stage, "name": self.names[stage], "data_sha256": self.data["data_sha256"],
                                                **res, "vae": self.r_vae if use_wab else None})
        exp["embed_table"] = model.lm.model.embed_tokens.weight.detach().numpy().copy()
        self.summary["stages"][stage] = {k: v for k, v in res.items() if k not in ("history", "source_training_log")}
        return exp

    def finish_run(self, **extra) -> dict:
        """Write ``pipeline_summary.json`` (the stages' records, their training seconds, the total)."""
        summary = self.summary
        summary.update(stage_train_seconds=self.stage_train_s, seconds_total=round(time.time() - self.t_start, 1), **extra)
        write_json(self.out / "pipeline_summary.json", summary)
        self.log(f"pipeline{' (--ar-only)' if self.args.ar_only else ''} done in {summary['seconds_total']:.0f} s (budget {self.budget:.0f} s)")
        return summary
