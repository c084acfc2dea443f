"""Smoke test of the training pipeline (``wasd_train.pipeline``): every stage for a few steps on a
tiny HDF5 written here in ``wasd_sim.collect``'s layout, then the exports are loaded in ONNX
Runtime and checked against their manifests; and the data stage's pieces. Skipped where torch is
not installed; ~1 min. (Model-level tests: test_pipeline_model.py; continuing from exports:
test_pipeline_continue.py; the shared tiny run is conftest.py's ``run_dir``.)
"""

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
from pipeline_helpers import write_demo_file, finite_losses, check_against_manifest, TASKS, TARGETS, DRAFTERS  # noqa: E402


def test_manifests_count_the_merged_image_tokens(run_dir):
    """The smoke run merges 2x2 patches (image 32, patch 4: 8x8 patches -> 4x4 = 16 tokens); every
    target's manifest says so, and the world bias is resized to that grid."""
    for stage in TARGETS:
        m = json.loads((run_dir / stage / "manifest.json").read_text())
        assert m["num_image_tokens"] == 16 and m["patch_grid"] == [4, 4], stage
        if "world_bias" in m:
            assert m["world_bias"]["spatial_align"]["to"] == [4, 4], stage


def test_every_stage_ran_with_finite_losses(run_dir):
    summary = json.loads((run_dir / "pipeline_summary.json").read_text())
    assert set(pl.STAGES) <= set(summary["stages"])
    finite_losses(json.loads((run_dir / "vae_training_log.json").read_text())["history"])
    for stage in TARGETS + list(DRAFTERS):
        log = json.loads((run_dir / stage / "training_log.json").read_text())
        assert 1 <= log["steps"] <= 3
        finite_losses(log["history"])
    for stage in TARGETS:  # per-dimension held-out metrics: 7 bin errors, gripper agreement in [0, 1]
        pd = json.loads((run_dir / stage / "training_log.json").read_text())["heldout"]["per_dim"]
        assert len(pd["mean_abs_bin_err"]) == 7 and all(0 <= e <= 255 for e in pd["mean_abs_bin_err"])
        assert 0.0 <= pd["gripper_agreement"] <= 1.0
    wa = json.loads((run_dir / "wa_target" / "training_log.json").read_text())
    ve = wa["video_eval"]["heldout"]
    assert math.isfinite(ve["video_mse_model"]) and math.isfinite(ve["video_mse_copy_baseline"])


def test_model_dirs_are_complete_and_load_in_onnxruntime(run_dir):
    names = {}
    for stage in TARGETS:
        d = run_dir / stage
        m = json.loads((d / "manifest.json").read_text())
        cfg = json.loads((d / "training_config.json").read_text())
        assert m["format"] == "wasd-model/1" and m["kind"] == "target"
        assert len(cfg["data"]["data_sha256"]) == 64
        assert (d / m["files"]["tokenizer"]).is_file()
        assert (stage != "ar_target") == ("world_bias" in m["files"])
        st = m["action"]["norm_stats"][m["action"]["default_unnorm_key"]]
        assert st["mask"] == [True] * 6 + [False]
        assert m["image"]["height"] == 32
        for rel, spec in m["tensors"].items():
            check_against_manifest(d / rel, spec)
        ref = json.loads((d / "reference.json").read_text())
        assert ref["parity"]["ar_tokens_equal"]
        names[stage] = (m["name"], m["hidden_size"], m["decoder"]["vocab_size"])
    for stage, tgt in DRAFTERS.items():
        d = run_dir / stage
        m = json.loads((d / "manifest.json").read_text())
        assert m["kind"] == "drafter" and m["target"] == names[tgt][0]
        assert (m["hidden_size"], m["vocab_size"]) == names[tgt][1:]
        check_against_manifest(d / m["files"]["drafter"], m["tensors"]["drafter.onnx"])
        assert (d / "training_config.json").is_file()


def test_gripper_convention_round_trips():
    a_env = np.array([[0.5, -0.2, 0.1, 0.01, -0.02, 0.0, -1.0], [0.0, 0.3, -0.4, 0.0, 0.01, 0.005, 1.0]])
    st = pl.norm_stats_from(pl.to_dataset_actions(np.concatenate([a_env, -a_env * [1, 1, 1, 1, 1, 1, -1]])))
    assert pl.gripper_env_to_openvla(-1.0) == 1.0 and pl.gripper_env_to_openvla(1.0) == 0.0
    rt = pl.roundtrip_report(a_env, st)
    assert rt["gripper_exact_fraction"] == 1.0


def test_labels_come_from_expert_actions_where_present(run_dir):
    cfg = json.loads((run_dir / "ar_target" / "training_config.json").read_text())
    assert cfg["actions"]["labels"] == {"requested": "expert", "hdf5_keys": ["actions", "expert_actions"]}
    assert cfg["augmentation"]["random_shift_px"] == 4


def test_random_shift_translates_pairs_alike():
    rng = np.random.default_rng(0)
    a = np.arange(2 * 8 * 8 * 3, dtype=np.int64).reshape(2, 8, 8, 3) % 251
    a = a.astype(np.uint8)
    b = (255 - a).astype(np.uint8)
    assert all(x is y for x, y in zip(pl.random_shift(rng, 0, a, b), (a, b)))
    sa, sb = pl.random_shift(np.random.default_rng(3), 2, a, b)
    assert sa.shape == a.shape and sb.shape == b.shape
    np.testing.assert_array_equal(sb, 255 - sa)  # the same shift for both batches
    pad = np.pad(a, ((0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
    for i in range(len(a)):  # every output is one 8x8 window of the edge-padded image
        hits = [(dy, dx) for dy in range(5) for dx in range(5)
                if np.array_equal(pad[i, dy:dy + 8, dx:dx + 8], sa[i])]
        assert hits, i


def test_summary_tables_cover_every_stage(run_dir, capsys):
    from wasd_train import summary

    summary.main([str(run_dir)])
    out = capsys.readouterr().out
    for stage in pl.STAGES:
        assert f"| {stage} |" in out, stage
    assert "| held-out (" in out and "data_sha256" in out and "gripper agreement" in out


def test_content_digest_ignores_the_file_layout_and_sees_every_training_value(tmp_path):
    """The same demos written twice with another HDF5 layout (chunking, compression, an extra
    attribute) share the content digest while their file bytes differ; one changed label,
    frame or instruction changes it."""
    def write(path, layout=False, label=None, pixel=None, instruction=TASKS[0]):
        write_demo_file(path, instruction, n_demos=2, t=4, size=8, rng=np.random.default_rng(3), expert_labels=True)
        if layout or label or pixel:
            with h5py.File(path, "a") as f:
                g = f["data/demo_1"]
                if layout:
                    f["data"].attrs["collected_at"] = "another day"
                    frames = g["obs/agentview_rgb"][()]
                    del g["obs/agentview_rgb"]
                    g["obs"].create_dataset("agentview_rgb", data=frames, chunks=(1, 8, 8, 3), compression="gzip")
                if label:
                    a = g["expert_actions"][()]
                    a[1, 0] += 1e-3
                    g["expert_actions"][...] = a
                if pixel:
                    frames = g["obs/agentview_rgb"][()]
                    frames[2, 3, 4, 1] ^= 1
                    g["obs/agentview_rgb"][...] = frames

    def digests(name, **kw):
        d = tmp_path / name
        d.mkdir()
        write(d / "task0_demo.hdf5", **kw)
        r = pl.load_demos([str(d)], 8, log=lambda *_: None)
        return r["data_sha256"], r["data_content_sha256"], r["files"][0]["content_sha256"]

    base = digests("base")
    again = digests("again")
    assert again == base  # written the same way: everything equal
    relaid = digests("relaid", layout=True)
    assert relaid[0] != base[0] and relaid[1:] == base[1:]
    for name, kw in {"label": {"label": True}, "pixel": {"pixel": True}, "instruction": {"instruction": TASKS[1]}}.items():
        assert digests(name, **kw)[1] != base[1], name


def test_two_rounds_with_one_file_name_are_both_read_and_counted_per_file(tmp_path):
    """DAgger rounds write one file name per task (``<task>_dagger.hdf5``) into their own
    directories: both files' demos are read, grouped under the name (one held-out demo per task,
    the last round's), and each file's log line and record count only its own demos."""
    for r, n in (("round-1", 2), ("round-2", 3)):
        (tmp_path / r).mkdir()
        write_demo_file(tmp_path / r / "task0_dagger.hdf5", TASKS[0], n_demos=n, t=4, size=8,
                        rng=np.random.default_rng(n), expert_labels=True)
    lines = []
    r = pl.load_demos([str(tmp_path / "round-1"), str(tmp_path / "round-2")], 8, log=lines.append)
    assert [f["demos"] for f in r["files"]] == [2, 3]
    assert [ln.split(": ")[2].split(",")[0] for ln in lines] == ["2 demos", "3 demos"]
    assert len(r["episodes"]) == 5 and {e["file"] for e in r["episodes"]} == {"task0_dagger.hdf5"}
    train, held = pl.split_episodes(r["episodes"], 1)
    assert len(train) == 4 and held == [4]  # the last demo of the second round


def test_dagger_fail_max_steps_cuts_only_failed_rollouts(tmp_path):
    """--dagger-fail-max-steps N: failed wasd_eval.dagger rollouts keep their first N steps (frames,
    next frames and labels alike); successful rollouts and demonstrations stay whole; the content
    digest is the whole file's either way."""
    (tmp_path / "demos").mkdir()
    (tmp_path / "dagger").mkdir()
    write_demo_file(tmp_path / "demos" / "task0_demo.hdf5", TASKS[0], n_demos=2, t=6, size=8,
                    rng=np.random.default_rng(1), expert_labels=True)
    write_demo_file(tmp_path / "dagger" / "task0_dagger.hdf5", TASKS[0], n_demos=2, t=6, size=8,
                    rng=np.random.default_rng(2), expert_labels=True)
    with h5py.File(tmp_path / "dagger" / "task0_dagger.hdf5", "a") as f:
        f["data"].attrs["source"] = "wasd_eval.dagger"
        f["data/demo_0"].attrs["success"] = False
        f["data/demo_1"].attrs["success"] = True
    dirs = [str(tmp_path / "demos"), str(tmp_path / "dagger")]
    whole = pl.load_demos(dirs, 8, log=lambda *_: None)
    cut = pl.load_demos(dirs, 8, log=lambda *_: None, dagger_fail_max_steps=4)
    lengths = {(e["file"], e["demo"]): len(e["actions"]) for e in cut["episodes"]}
    assert lengths == {("task0_demo.hdf5", "demo_0"): 6, ("task0_demo.hdf5", "demo_1"): 6,
                       ("task0_dagger.hdf5", "demo_0"): 4, ("task0_dagger.hdf5", "demo_1"): 6}
    assert all(len(e["actions"]) == 6 for e in whole["episodes"])
    i = [(e["file"], e["demo"]) for e in cut["episodes"]].index(("task0_dagger.hdf5", "demo_0"))
    failed_whole, failed_cut = whole["episodes"][i], cut["episodes"][i]
    for k in ("frames", "next", "actions"):
        assert len(failed_cut[k]) == 4 and np.array_equal(failed_cut[k], failed_whole[k][:4]), k
    assert cut["dagger_truncated"] == {"rollouts": 1, "frames_dropped": 2}
    assert cut["data_content_sha256"] == whole["data_content_sha256"]
    with pytest.raises(ValueError, match="dagger_fail_max_steps"):
        pl.load_demos(dirs, 8, log=lambda *_: None, dagger_fail_max_steps=0)
    # on the command line: a usage error before the output directory or its log exists
    bad = tmp_path / "bad"
    with pytest.raises(SystemExit):
        pl.main(["--demos", *dirs, "--out", str(bad), "--dagger-fail-max-steps", "0"])
    assert not bad.exists()


def test_soft_action_labels_are_ordinal_and_reduce_to_token_ce():
    """HL-Gauss labels: sigma 0 is exactly the one-hot token CE; with sigma > 0 a prediction one
    bin off costs less than one 40 bins off, the target mass stays on action tokens, and EOS
    labels stay one-hot."""
    v, lab_tok = pl.VOCAB_BASE, 400
    labels = torch.tensor([[-100, lab_tok, pl.EOS]])
    logits = torch.randn(1, 3, v)
    assert torch.allclose(pl.action_loss(logits, labels, 0.0),
                          torch.nn.functional.cross_entropy(logits[0], labels[0], ignore_index=-100))

    def peaked(tok):
        lg = torch.full((1, 1, v), -10.0)
        lg[0, 0, tok] = 10.0
        return lg

    one = torch.tensor([[lab_tok]])
    near, far = pl.action_loss(peaked(lab_tok + 1), one, 2.0), pl.action_loss(peaked(lab_tok + 40), one, 2.0)
    hard_near, hard_far = pl.action_loss(peaked(lab_tok + 1), one, 0.0), pl.action_loss(peaked(lab_tok + 40), one, 0.0)
    assert near < 0.9 * far  # ordinal: one bin off is cheaper than 40 bins off ...
    assert math.isclose(hard_near.item(), hard_far.item(), rel_tol=1e-6)  # ... which one-hot CE cannot see
    assert pl.action_loss(peaked(lab_tok), one, 2.0) < near
    # EOS is not an action token: one-hot whatever sigma is
    # the soft target lives on the 256 action ids only: for the lowest action id, one id below
    # (a text token) gets no target mass and costs more than one id above (an action token)
    lowest = torch.tensor([[pl.VOCAB_BASE - 256]])
    off_range, in_range = (pl.action_loss(peaked(pl.VOCAB_BASE - k), lowest, 2.0) for k in (257, 255))
    assert off_range > in_range + 3.0  # ~20.0 (no mass on the peak) vs ~14.1 (the peak holds ~30 %)
    eos = torch.tensor([[pl.EOS]])
    lg = torch.randn(1, 1, v)
    assert torch.allclose(pl.action_loss(lg, eos, 2.0), torch.nn.functional.cross_entropy(lg[0], eos[0]))


def test_unused_stage_time_goes_to_the_next_stage():
    budget = 1000.0
    on_time = {}
    elapsed = 0.0
    for stage in pl.STAGES:  # every stage takes exactly its slot: each gets its own share's training time
        on_time[stage] = pl.stage_seconds(stage, budget, elapsed + (1 - sum(pl.SHARES.values())) * budget)
        elapsed += pl.SHARES[stage] * budget
        assert math.isclose(on_time[stage], pl.TRAIN_FRACTION * pl.SHARES[stage] * budget)
    # the VAE finished 30 s early: the AR target gets those 30 s
    early = pl.stage_seconds("ar_target", budget, (1 - sum(pl.SHARES.values()) + pl.SHARES["vae"]) * budget - 30)
    assert math.isclose(early, on_time["ar_target"] + 30)
    # the AR target left 100 s: the two WA arms share them, 50 s each (the ablation stays matched)
    wa_start = (1 - sum(pl.SHARES.values()) + pl.SHARES["vae"] + pl.SHARES["ar_target"]) * budget - 100
    first = pl.stage_seconds("wa_target", budget, wa_start)
    assert math.isclose(first, on_time["wa_target"] + 50)
    assert pl.stage_seconds("wa_novideo_target", budget, wa_start + 500, paired_s=first) == first
    # far behind schedule: still half of its own share
    late = pl.stage_seconds("drafter_wa", budget, budget)
    assert math.isclose(late, 0.5 * pl.TRAIN_FRACTION * pl.SHARES["drafter_wa"] * budget)


def test_free_running_metrics_are_logged(run_dir):
    """Every target logs free-running (greedy after its own tokens) metrics beside the
    teacher-forced ones, and the summary prints them."""
    for stage in TARGETS:
        fr = json.loads((run_dir / stage / "training_log.json").read_text())["heldout"]["free_running"]
        assert 0.0 <= fr["token_acc"] <= 1.0 and 0.0 <= fr["mean_abs_bin_err"] <= 255
        assert len(fr["per_dim"]["mean_abs_bin_err"]) == 7 and 0.0 <= fr["per_dim"]["gripper_agreement"] <= 1.0
