"""Continuing from exports: warm starts from ONNX weights, --init-from, --widen, --ema,
--ar-target-from, --targets-from, prompt-window drafters, bf16 autocast and the seed."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("peft")
pytest.importorskip("onnx")
h5py = pytest.importorskip("h5py")
ort = pytest.importorskip("onnxruntime")

from wasd_train import pipeline as pl  # noqa: E402
from pipeline_helpers import write_demo_file, tiny_pipeline, finite_losses, tiny_model_and_frames, one_task_demos, initializers, two_task_demos, TASKS, TARGETS, DRAFTERS, SMOKE_SIZE  # noqa: E402


@pytest.mark.parametrize("stage", ["ar_target", "wa_target"])
def test_warm_start_recovers_every_exported_weight(run_dir, stage, tmp_path):
    """An export read back into a differently seeded model and exported again holds the same
    initializers, bit for bit, in every file (the world bias too for the WA target), and the
    loader's own reference check passes with zero error."""
    from wasd_train.models import TinyVLA
    from wasd_train.export_fixtures import export, target_exports
    from wasd_train.warm_start import load_target_weights, saved_dims

    src = run_dir / stage
    torch.manual_seed(123)
    d = saved_dims(src)
    model = TinyVLA(d)
    if stage == "wa_target":  # a WA target's world bias holds the pipeline's VAE encoder
        model.wab.vae = pl.VaeMean(pl.VAE(d.vae_channels))
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    rep = load_target_weights(model, src, log=lambda *_: None, world_bias=stage == "wa_target")
    assert rep["ar_tokens_equal"] and rep["max_abs_prefill_logits"] == 0.0
    assert rep["world_bias_loaded"] == (stage == "wa_target")
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed == {n for n in before if stage == "wa_target" or not n.startswith("wab.")}
    for f in target_exports(model, stage == "wa_target"):
        fname = f.file
        export(f.module, f.args, tmp_path / fname, f.inputs, f.outputs, f.dynamic_axes)
        want, got = initializers(src / fname), initializers(tmp_path / fname)
        assert want.keys() == got.keys(), fname
        for k in want:
            assert np.array_equal(want[k], got[k]), (fname, k)


def test_warm_start_refuses_a_tampered_weight_and_leaves_the_model_as_it_was(run_dir, tmp_path):
    """One decoder weight changed in the ONNX file: the loaded model no longer reproduces the
    export's reference, so loading fails with the measured error and the model keeps its weights."""
    import shutil

    import onnx
    from onnx import numpy_helper

    from wasd_train.models import TinyVLA
    from wasd_train.warm_start import WarmStartError, load_target_weights, saved_dims

    src = tmp_path / "ar_target"
    shutil.copytree(run_dir / "ar_target", src)
    m = onnx.load(str(src / "decoder_model_merged.onnx"))
    t = next(t for t in m.graph.initializer if t.name == "lm.model.layers.1.input_layernorm.weight")
    arr = numpy_helper.to_array(t).copy()
    arr[:4] += 0.5
    t.CopyFrom(numpy_helper.from_array(arr, t.name))
    onnx.save(m, str(src / "decoder_model_merged.onnx"))
    torch.manual_seed(0)
    model = TinyVLA(saved_dims(src))
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    with pytest.raises(WarmStartError, match="do not reproduce reference"):
        load_target_weights(model, src, log=lambda *_: None)
    assert all(torch.equal(p, before[n]) for n, p in model.named_parameters())


def test_warm_start_refuses_other_dimensions_and_missing_files(run_dir, tmp_path):
    import shutil
    from dataclasses import replace

    from wasd_train.models import TinyVLA
    from wasd_train.warm_start import WarmStartError, load_target_weights, saved_dims

    d = saved_dims(run_dir / "ar_target")
    with pytest.raises(WarmStartError, match="hidden: this run 48 vs export 32"):
        load_target_weights(TinyVLA(replace(d, hidden=48, head_dim=12)), run_dir / "ar_target")
    src = tmp_path / "ar_target"
    shutil.copytree(run_dir / "ar_target", src)
    (src / "embed_tokens.onnx").unlink()
    with pytest.raises(WarmStartError, match="missing .*embed_tokens.onnx"):
        load_target_weights(TinyVLA(d), src, log=lambda *_: None)
    with pytest.raises(WarmStartError, match="no training_config.json"):
        load_target_weights(TinyVLA(d), tmp_path, log=lambda *_: None)


def test_clip_fractions_counts_values_outside_q01_q99_per_dimension():
    """The share of training action values the codec clips to its end bins, per dimension, in the
    dataset convention (gripper masked: never counted)."""
    st = {"q01": [-0.5] * 6 + [0.0], "q99": [0.5] * 6 + [1.0], "mask": [True] * 6 + [False]}
    a = np.zeros((4, 7))
    a[0, 3] = 0.9      # above q99 in roll
    a[1, 3] = -0.6     # below q01 in roll
    a[2, 0] = 0.5      # on the bound: kept
    a[:, 6] = [-1, 1, -1, 1]  # env gripper, masked
    assert pl.clip_fractions(a, st) == [0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]


def test_pipeline_init_from_continues_the_export_with_its_norm_stats(run_dir, tmp_path):
    """``--init-from``: the AR stage starts from the export (recorded, with the reference check),
    the new export keeps the init model's action normalization even though these demos differ, and
    other model dimensions are refused before any demo is read."""
    rng = np.random.default_rng(7)
    demos = tmp_path / "demos"
    demos.mkdir()
    write_demo_file(demos / "task0_demo.hdf5", TASKS[0], n_demos=2, t=6, size=64, rng=rng)
    base = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "1", "--threads", "1",
            "--batch", "4", "--ar-only", "--lr", "1e-9", "--init-from", str(run_dir / "ar_target")]
    out = tmp_path / "models"
    pl.main(base + ["--out", str(out)] + SMOKE_SIZE)
    cfg = json.loads((out / "ar_target" / "training_config.json").read_text())
    assert cfg["init_from"]["ar_tokens_equal"] and cfg["init_from"]["parameters_loaded"] > 0
    init_m = json.loads((run_dir / "ar_target" / "manifest.json").read_text())["action"]["norm_stats"]
    new_m = json.loads((out / "ar_target" / "manifest.json").read_text())["action"]["norm_stats"]
    assert new_m == init_m
    assert cfg["actions"]["norm_stats_source"] == "init model"
    # one step at lr 1e-9: the weights barely move from the init model's
    a, b = initializers(run_dir / "ar_target" / "decoder_model_merged.onnx"), initializers(out / "ar_target" / "decoder_model_merged.onnx")
    assert max(float(np.max(np.abs(a[k] - b[k]))) for k in a) < 1e-5
    # --norm-stats data: the same weights, the bins re-fitted on these demos (what a cold run would use)
    out_d = tmp_path / "models-data-stats"
    pl.main(base + ["--out", str(out_d), "--norm-stats", "data"] + SMOKE_SIZE)
    cfg_d = json.loads((out_d / "ar_target" / "training_config.json").read_text())
    assert cfg_d["init_from"]["ar_tokens_equal"] and cfg_d["init_from"]["parameters_loaded"] > 0
    assert cfg_d["actions"]["norm_stats_source"] == "training actions"
    eps = pl.load_demos([str(demos)], 64, log=lambda *_: None)["episodes"]
    tr_idx, _ = pl.split_episodes(eps, 1)
    own = pl.norm_stats_from(pl.to_dataset_actions(np.concatenate([eps[i]["actions"] for i in tr_idx])))
    data_m = json.loads((out_d / "ar_target" / "manifest.json").read_text())["action"]["norm_stats"]
    assert data_m != init_m and np.allclose(data_m[next(iter(data_m))]["q01"], own["q01"])
    train_env = np.concatenate([eps[i]["actions"] for i in tr_idx])
    assert cfg_d["actions"]["clipped_fraction_per_dim"] == pl.clip_fractions(train_env, own)
    assert cfg["actions"]["clipped_fraction_per_dim"] == pl.clip_fractions(train_env, init_m[next(iter(init_m))])
    b = initializers(out_d / "ar_target" / "decoder_model_merged.onnx")
    assert max(float(np.max(np.abs(a[k] - b[k]))) for k in a) < 1e-5
    from wasd_train.warm_start import WarmStartError

    with pytest.raises(WarmStartError, match="other model dimensions"):
        pl.main(base + ["--out", str(tmp_path / "other")] + SMOKE_SIZE[:-2])
    assert not (tmp_path / "other" / "ar_target").exists()
    wa = [a if a != str(run_dir / "ar_target") else str(run_dir / "wa_target") for a in base]
    with pytest.raises(ValueError, match="world-aware export"):
        pl.main(wa + ["--out", str(tmp_path / "wa")] + SMOKE_SIZE)


def test_pipeline_widen_starts_a_wider_ar_target_from_the_narrow_export(run_dir, tmp_path):
    """``--init-from --widen``: a 2x wider AR target starts from the narrow export (the widened
    weights reproduce its reference before the noise; recorded with the factor and the noise),
    trains and exports at its own width with the init model's norm_stats; --widen without
    --init-from, a bad noise, and a width that is no integer multiple are refused."""
    rng = np.random.default_rng(7)
    demos = tmp_path / "demos"
    demos.mkdir()
    write_demo_file(demos / "task0_demo.hdf5", TASKS[0], n_demos=2, t=6, size=64, rng=rng)
    wide = ["--image", "32", "--hidden", "64", "--layers", "2", "--heads", "8", "--kv-heads", "4",
            "--intermediate", "128", "--vision-width", "32", "--wab-width", "16", "--token-merge", "2"]
    base = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "2", "--threads", "1",
            "--batch", "4", "--ar-only", "--init-from", str(run_dir / "ar_target"), "--widen"]
    out = tmp_path / "models"
    pl.main(base + ["--out", str(out)] + wide)
    cfg = json.loads((out / "ar_target" / "training_config.json").read_text())
    rec = cfg["init_from"]
    assert rec["factor"] == 2 and rec["widened_from"]["hidden"] == 32 and rec["noise"] == 0.001
    assert rec["ar_tokens_equal"] and rec["max_abs_prefill_logits"] < 1e-4
    assert rec["max_abs_prefill_logits_after_noise"] > rec["max_abs_prefill_logits"]
    assert cfg["dims"]["hidden"] == 64 and cfg["dims"]["kv_heads"] == 4
    m = json.loads((out / "ar_target" / "manifest.json").read_text())
    assert m["hidden_size"] == 64
    init_m = json.loads((run_dir / "ar_target" / "manifest.json").read_text())["action"]["norm_stats"]
    assert m["action"]["norm_stats"] == init_m
    sess = ort.InferenceSession(str(out / "ar_target" / "decoder_model_merged.onnx"))
    assert sess.get_inputs()[0].shape[-1] == 64
    for bad in (["--widen-noise", "-1"], ["--widen-noise", "nan"]):
        with pytest.raises(SystemExit):
            pl.main(base + ["--out", str(tmp_path / "bad")] + wide + bad)
    with pytest.raises(SystemExit):
        pl.main([a for a in base if a not in ("--init-from", str(run_dir / "ar_target"))]
                + ["--out", str(tmp_path / "bad")] + wide)
    from wasd_train.warm_start import WarmStartError

    odd = wide.copy()
    odd[odd.index("--hidden") + 1], odd[odd.index("--heads") + 1], odd[odd.index("--kv-heads") + 1] = "48", "6", "3"
    with pytest.raises(WarmStartError, match="integer multiple"):
        pl.main(base + ["--out", str(tmp_path / "odd")] + odd)
    assert not (tmp_path / "odd" / "ar_target").exists() and not (tmp_path / "bad" / "ar_target").exists()


def test_weight_ema_follows_its_recursion_and_swaps_in_place():
    """``WeightEma``: the shadow is the warmed-up exponential average of the values the parameter
    took after each update; ``swap`` exchanges live and averaged weights, and twice restores both."""
    p = torch.nn.Parameter(torch.tensor([0.0, 10.0]))
    avg = pl.WeightEma([p], 0.5)
    want = p.detach().clone()
    for n, v in enumerate([1.0, 2.0, 4.0, 8.0]):
        with torch.no_grad():
            p.fill_(v)
        r = min(0.5, (1 + n) / (10 + n))
        want = r * want + (1 - r) * torch.full((2,), v)
        avg.update()
        assert torch.allclose(avg.shadow[0], want)
    assert avg.updates == 4 and avg.rate() == pytest.approx(5 / 14)  # still warming up towards 0.5
    avg.swap()
    assert torch.allclose(p.detach(), want) and torch.allclose(avg.shadow[0], torch.full((2,), 8.0))
    avg.swap()
    assert torch.allclose(p.detach(), torch.full((2,), 8.0)) and torch.allclose(avg.shadow[0], want)
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="ema"):
            pl.WeightEma([p], bad)


def test_ema_exports_the_average_and_the_last_weights_beside_it(tmp_path, capsys):
    """``--ema``: ``ar_target`` holds the moving average, ``ar_target_raw`` the same run's last
    weights (the paired control); both pass the export's ONNX Runtime parity check, differ, and say
    which they are. A decay outside (0, 1) is refused before any demo is read."""
    demos = one_task_demos(tmp_path, 2)
    out = tmp_path / "models"
    base = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "3", "--threads", "1", "--batch", "4",
            "--ar-only"] + SMOKE_SIZE
    pl.main(base + ["--out", str(out), "--ema", "0.9"])
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["ar_target", "ar_target_raw"]
    dec = [pl.sha256_file(out / d / "decoder_model_merged.onnx") for d in ("ar_target", "ar_target_raw")]
    assert dec[0] != dec[1]
    cfg, raw_cfg = (json.loads((out / d / "training_config.json").read_text()) for d in ("ar_target", "ar_target_raw"))
    assert cfg["ema"]["decay"] == 0.9 and "NOT averaged" in raw_cfg["ema"]["weights"]
    log, raw_log = (json.loads((out / d / "training_log.json").read_text()) for d in ("ar_target", "ar_target_raw"))
    assert log["parity"]["ar_tokens_equal"] and raw_log["parity"]["ar_tokens_equal"]
    assert log["ema"]["updates"] == 3 and raw_log["steps"] == log["steps"] == 3
    assert raw_log["heldout"] == log["ema"]["raw"]["heldout"]
    summary = json.loads((out / "pipeline_summary.json").read_text())
    assert set(summary["stages"]) == {"ar_target", "ar_target_raw"}
    from wasd_train import summary as summary_cli
    summary_cli.main([str(out)])
    printed = capsys.readouterr().out
    assert "| ar_target (EMA 0.9) | 3 |" in printed and "| ar_target_raw | 3 |" in printed
    with pytest.raises(ValueError, match="--ema"):
        pl.main(base + ["--out", str(tmp_path / "never"), "--ema", "1.0"])
    assert not (tmp_path / "never" / "ar_target").exists()


def test_stage_shares_hand_the_ar_share_to_the_other_stages_when_it_is_frozen():
    """``--ar-target-from``: the AR stage gets no time; the others keep their proportions and the
    loading reserve is unchanged, so the whole budget is still spent."""
    assert pl.stage_shares(False) == pl.SHARES
    fr = pl.stage_shares(True)
    assert fr["ar_target"] == 0.0 and math.isclose(sum(fr.values()), sum(pl.SHARES.values()))
    assert math.isclose(fr["wa_target"] / fr["drafter_ar"], pl.SHARES["wa_target"] / pl.SHARES["drafter_ar"])
    budget = 1000.0
    reserve = (1 - sum(pl.SHARES.values())) * budget
    assert math.isclose(pl.stage_seconds("vae", budget, reserve, shares=fr), pl.TRAIN_FRACTION * fr["vae"] * budget)


def test_pipeline_ar_target_from_keeps_the_ar_target_and_trains_the_rest_on_it(run_dir, tmp_path):
    """``--ar-target-from``: the exported AR target is the run's AR target bit for bit (same ONNX
    weights, same norm_stats, zero AR steps, its source recorded); the WA arms and drafters are
    trained and exported on it; flags that would train it are refused before anything is written."""
    rng = np.random.default_rng(11)
    demos = tmp_path / "demos"
    demos.mkdir()
    for i, ins in enumerate(TASKS):
        write_demo_file(demos / f"task{i}_demo.hdf5", ins, n_demos=2, t=6, size=64, rng=rng)
    src = run_dir / "ar_target"
    base = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "2", "--threads", "1", "--batch", "4",
            "--batch-vae", "4", "--batch-drafter", "4", "--lora-r", "2", "--ar-target-from", str(src)] + SMOKE_SIZE
    out = tmp_path / "models"
    pl.main(base + ["--out", str(out)])
    a, b = initializers(src / "decoder_model_merged.onnx"), initializers(out / "ar_target" / "decoder_model_merged.onnx")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    va, vb = initializers(src / "vision_encoder.onnx"), initializers(out / "ar_target" / "vision_encoder.onnx")
    assert all(np.array_equal(va[k], vb[k]) for k in va)
    m_src = json.loads((src / "manifest.json").read_text())["action"]["norm_stats"]
    assert json.loads((out / "ar_target" / "manifest.json").read_text())["action"]["norm_stats"] == m_src
    cfg = json.loads((out / "ar_target" / "training_config.json").read_text())
    assert cfg["ar_target_from"]["dir"] == str(src) and cfg["ar_target_from"]["ar_tokens_equal"]
    assert cfg["source_training_config"] == json.loads((src / "training_config.json").read_text())
    tlog = json.loads((out / "ar_target" / "training_log.json").read_text())
    assert tlog["steps"] == 0 and tlog["source_training_log"]["steps"] == json.loads((src / "training_log.json").read_text())["steps"]
    summary = json.loads((out / "pipeline_summary.json").read_text())
    assert "ar_target" not in summary["stage_train_seconds"] and "source_training_log" not in summary["stages"]["ar_target"]
    for stage in ("wa_target", "wa_novideo_target", "drafter_ar", "drafter_wa"):
        assert (out / stage / "manifest.json").is_file(), stage
        assert json.loads((out / stage / "training_config.json").read_text())["ar_target_from"]["dir"] == str(src)
    for extra in (["--ar-only"], ["--ema", "0.999"], ["--norm-stats", "data"], ["--init-from", str(src)]):
        bad = tmp_path / ("bad" + extra[0].replace("-", "_"))
        with pytest.raises(SystemExit):
            pl.main(base + ["--out", str(bad)] + extra)
        assert not bad.exists(), extra


def test_stage_shares_give_the_drafters_the_whole_budget_when_every_target_is_frozen():
    """``--targets-from``: only the drafters get time, in their own proportion, and the loading
    reserve is unchanged."""
    fr = pl.stage_shares(True, drafters_only=True)
    assert {k for k, v in fr.items() if v > 0} == {"drafter_ar", "drafter_wa"}
    assert math.isclose(sum(fr.values()), sum(pl.SHARES.values())) and math.isclose(fr["drafter_ar"], fr["drafter_wa"])
    budget, reserve = 1000.0, (1 - sum(pl.SHARES.values())) * 1000.0
    assert math.isclose(pl.stage_seconds("drafter_ar", budget, reserve, shares=fr), pl.TRAIN_FRACTION * fr["drafter_ar"] * budget)


def test_pipeline_targets_from_trains_only_the_drafters_on_the_targets_as_they_are(run_dir, tmp_path):
    """``--targets-from``: the AR and WA targets are the source run's bit for bit (zero steps, the
    world bias read back from its ONNX file and checked against the reference), the ablation is
    copied, the two drafters are trained on them; what cannot mean anything is refused first."""
    import shutil

    from wasd_train.warm_start import WarmStartError

    demos = two_task_demos(tmp_path, seed=12)
    base = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "2", "--threads", "1", "--batch", "4",
            "--batch-drafter", "4", "--lora-r", "2", "--targets-from", str(run_dir)] + SMOKE_SIZE
    out = tmp_path / "models"
    pl.main(base + ["--out", str(out)])
    for stage, files in (("ar_target", ["decoder_model_merged.onnx", "vision_encoder.onnx"]),
                         ("wa_target", ["decoder_model_merged.onnx", "world_bias.onnx"])):
        for f in files:
            a, b = initializers(run_dir / stage / f), initializers(out / stage / f)
            assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a), (stage, f)
        tlog = json.loads((out / stage / "training_log.json").read_text())
        assert tlog["steps"] == 0 and tlog["source_training_log"]["steps"] > 0, stage
    logged = (out / "pipeline.log").read_text()
    for f in ("decoder_model_merged.onnx", "world_bias.onnx"):
        assert f"{f} byte-identical to the source: True" in logged, f
    cfg = json.loads((out / "wa_target" / "training_config.json").read_text())
    assert cfg["targets_from"]["dir"] == str(run_dir / "wa_target") and cfg["targets_from"]["world_bias_loaded"]
    assert cfg["targets_from"]["ar_tokens_equal"]
    for f in (run_dir / "wa_novideo_target").iterdir():
        assert (out / "wa_novideo_target" / f.name).read_bytes() == f.read_bytes(), f.name
    summary = json.loads((out / "pipeline_summary.json").read_text())
    assert set(summary["stage_train_seconds"]) == {"drafter_ar", "drafter_wa"}
    for stage, target in DRAFTERS.items():
        assert summary["stages"][stage]["steps"] == 2
        m = json.loads((out / stage / "manifest.json").read_text())
        assert m["target"] == json.loads((out / target / "manifest.json").read_text())["name"]
    for extra in (["--ar-only"], ["--ema", "0.999"], ["--init-from", str(run_dir / "ar_target")],
                  ["--ar-target-from", str(run_dir / "ar_target")]):
        bad = tmp_path / ("bad" + extra[0].replace("-", "_"))
        with pytest.raises(SystemExit):
            pl.main(base + ["--out", str(bad)] + extra)
        assert not bad.exists(), extra
    with pytest.raises(SystemExit):
        pl.main(base + ["--out", str(run_dir)])
    half = tmp_path / "ar-only-set"
    shutil.copytree(run_dir / "ar_target", half / "ar_target")
    with pytest.raises(WarmStartError, match="wa_target"):
        pl.main([*base[:-len(SMOKE_SIZE) - 2], "--targets-from", str(half), *SMOKE_SIZE, "--out", str(tmp_path / "half")])
    assert not (tmp_path / "half" / "ar_target").exists()


def test_drafter_prompt_window_trains_and_exports_drafters_that_prefill_the_last_rows_only(run_dir, tmp_path):
    """``--drafter-prompt-window K``: the drafters' manifests say ``prompt_window: K``, their
    reference prefill (checked against ONNX Runtime at export) covers the last K rows, the
    training cache keeps K prefill rows per frame; K < 1 is refused before anything is written."""
    demos = two_task_demos(tmp_path, seed=13)
    base = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "2", "--threads", "1", "--batch", "4",
            "--batch-drafter", "4", "--targets-from", str(run_dir)] + SMOKE_SIZE
    out = tmp_path / "models"
    pl.main(base + ["--out", str(out), "--drafter-prompt-window", "3"])
    for stage in DRAFTERS:
        m = json.loads((out / stage / "manifest.json").read_text())
        ref = json.loads((out / stage / "reference.json").read_text())
        assert m["prompt_window"] == 3 and ref["prefill_len"] == 3 and ref["metadata"]["prompt_window"] == "3", stage
        assert m["requires"] == ["prompt_window"], stage
        assert max(v for k, v in ref["parity"].items() if k.startswith("max_abs")) <= pl.PARITY_TOL
        assert json.loads((out / stage / "training_config.json").read_text())["prompt_window"] == 3
    unwindowed = json.loads((run_dir / "drafter_ar" / "manifest.json").read_text())
    assert "prompt_window" not in unwindowed
    assert json.loads((run_dir / "drafter_ar" / "reference.json").read_text())["prefill_len"] > 3
    with pytest.raises(SystemExit):
        pl.main(base + ["--out", str(tmp_path / "bad"), "--drafter-prompt-window", "0"])
    assert not (tmp_path / "bad").exists()


def test_target_cache_keeps_the_last_window_rows_of_the_prefill_and_every_action_row(run_dir):
    """The drafter's training rows under a prompt window are the unwindowed rows minus the first
    ``npre - K``: same embeddings, hidden states and target distributions, shifted row indices."""
    import tempfile
    from pathlib import Path

    from wasd_train.warm_start import saved_dims

    d = saved_dims(run_dir / "ar_target")
    ar = pl.TinyVLA(d)
    pl.load_target_weights(ar, run_dir / "ar_target", log=lambda *_: None)
    rng = np.random.default_rng(14)
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "t_demo.hdf5"
        write_demo_file(f, TASKS[0], n_demos=1, t=6, size=64, rng=rng)
        data = pl.load_demos([f], d.image, log=lambda *_: None)
    eps = data["episodes"]
    st = pl.norm_stats_from(pl.to_dataset_actions(np.concatenate([e["actions"] for e in eps])))
    frames = pl.Frames(eps, [0], pl.build_tokenizer(), st)
    idx = np.arange(min(3, len(frames)))
    full = pl.target_cache(ar, frames, idx, use_wab=False)
    win = pl.target_cache(ar, frames, idx, use_wab=False, window=4)
    for a, b in zip(full, win):
        skip = a["embeds"].shape[0] - b["embeds"].shape[0]
        npre = a["rows"][0] + 2
        assert skip == npre - 4 > 0
        assert torch.equal(a["embeds"][skip:], b["embeds"]) and torch.equal(a["hidden"][skip:], b["hidden"])
        assert b["rows"] == (a["rows"][0] - skip, a["rows"][1] - skip) and torch.equal(a["p"], b["p"])


def test_autocast_runs_the_forward_passes_in_bfloat16_and_nothing_else():
    """--autocast bf16: matmuls inside the context come out bfloat16, the module's weights stay
    float32 (so do its gradients); off is float32 throughout; an unknown kind is refused."""
    lin = torch.nn.Linear(4, 3)
    x = torch.randn(2, 4)
    with pl.autocast("bf16"):
        y = lin(x)
    assert y.dtype == torch.bfloat16 and lin.weight.dtype == torch.float32
    y.float().sum().backward()
    assert lin.weight.grad.dtype == torch.float32
    with pl.autocast("off"):
        assert lin(x).dtype == torch.float32
    with pytest.raises(ValueError, match="--autocast"):
        pl.autocast("fp16")


def test_autocast_bf16_pipeline_trains_and_exports_float32_targets(tmp_path):
    """The tiny pipeline with --autocast bf16: every target stage records it, trains with finite
    losses, and exports float32 ONNX that passes the pipeline's own parity check; the drafters
    (always float32) record nothing of it. --targets-from (drafters only) refuses the flag."""
    import onnx

    out = tiny_pipeline(tmp_path, "--autocast", "bf16", steps=2)
    for stage in TARGETS:
        cfg = json.loads((out / stage / "training_config.json").read_text())
        assert cfg["autocast"] == "bf16", stage
        log = json.loads((out / stage / "training_log.json").read_text())
        assert 1 <= log["steps"] <= 2
        finite_losses(log["history"])
        assert log["parity"]["ar_tokens_equal"], stage
        assert max(v for k, v in log["parity"].items() if k.startswith("max_abs")) <= pl.PARITY_TOL, stage
        for f in (out / stage).glob("*.onnx"):  # float32 weights, as the contract has them
            assert all(t.data_type == 1 for t in onnx.load(str(f)).graph.initializer
                       if t.data_type in (1, 10, 16)), f
    for stage in DRAFTERS:
        assert "autocast" not in json.loads((out / stage / "training_config.json").read_text())
    bad = tmp_path / "bad"
    with pytest.raises(SystemExit):
        pl.main(["--demos", str(tmp_path / "demos"), "--out", str(bad), "--targets-from", str(out), "--autocast", "bf16"])
    assert not bad.exists()


def test_seed_sets_the_ar_stage_batches_and_seed_0_keeps_the_earlier_streams():
    """``--seed`` reaches the stages' numpy streams (``stage_rng``): the same seed trains the same
    weights, another seed other weights from the same start; seed 0 is the stream every committed
    run used (``default_rng(1)`` for the AR target)."""
    assert np.array_equal(pl.stage_rng(1, 0).integers(0, 1000, 8), np.random.default_rng(1).integers(0, 1000, 8))
    assert not np.array_equal(pl.stage_rng(1, 1).integers(0, 1000, 8), pl.stage_rng(1, 0).integers(0, 1000, 8))

    def trained(seed):
        model, data = tiny_model_and_frames()
        pl.train_ar_target(model, data, data, pl.Clock(1e6, 3), lambda *_: None, 1, 1e-2, shift=2, seed=seed)
        return {n: p.detach().clone() for n, p in model.named_parameters() if not n.startswith("wab.")}

    start = {n: p for n, p in tiny_model_and_frames()[0].named_parameters() if not n.startswith("wab.")}
    a, again, other = trained(0), trained(0), trained(1)
    assert any(not torch.equal(a[n], start[n]) for n in a)  # it trained
    assert all(torch.equal(a[n], again[n]) for n in a)
    assert any(not torch.equal(a[n], other[n]) for n in a)


def test_a_negative_seed_is_refused_before_anything_runs(tmp_path):
    args = pl.parser().parse_args(["--demos", str(tmp_path), "--out", str(tmp_path / "out"), "--seed", "-1"])
    with pytest.raises(ValueError, match="--seed must be >= 0"):
        pl.check_run_args(args)
    args.seed = 0
    pl.check_run_args(args)
    assert not (tmp_path / "out").exists()
