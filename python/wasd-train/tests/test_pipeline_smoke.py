"""Smoke test of the training pipeline (``wasd_train.pipeline``): every stage for a few steps on a
tiny HDF5 written here in ``wasd_sim.collect``'s layout, then the exports are loaded in ONNX
Runtime and checked against their manifests. Skipped where torch is not installed; ~1 min.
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

TASKS = ["pick up the alphabet soup and place it in the basket", "pick up the ketchup and place it in the basket"]
TARGETS = ["ar_target", "wa_target", "wa_novideo_target"]
DRAFTERS = {"drafter_ar": "ar_target", "drafter_wa": "wa_target"}
DT = {"tensor(float)": "float32", "tensor(int64)": "int64"}


def write_demo_file(path, instruction, n_demos, t, size, rng, expert_labels=False, gripper_states=False):
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update({"suite": "libero_object", "instruction": instruction, "language": instruction,
                           "image_rotated_180": True})
        for k in range(n_demos):
            g = data.create_group(f"demo_{k}")
            a = rng.uniform(-1, 1, size=(t, 7)).astype(np.float32)
            a[:, 3:6] *= 0.05
            a[:, 6] = np.where(np.arange(t) < t // 2, -1.0, 1.0)  # env convention: -1 open, +1 close
            g.create_dataset("actions", data=a)
            if expert_labels:  # wasd_sim.collect with --noise: the noise-free labels beside them
                g.create_dataset("expert_actions", data=np.clip(a * 0.5, -1, 1))
            frames = rng.integers(0, 256, size=(t + 1, size, size, 3), dtype=np.uint8)
            obs = g.create_group("obs")
            obs.create_dataset("agentview_rgb", data=frames[:t])
            if gripper_states:  # wasd_sim.collect's obs/gripper_states: the finger qpos, open then closing
                q = np.where(np.arange(t)[:, None] < t // 2, 0.039, 0.01) * np.array([1.0, -1.0])
                obs.create_dataset("gripper_states", data=(q + rng.normal(0, 1e-3, size=(t, 2))).astype(np.float32))
            g.create_group("final_obs").create_dataset("agentview_rgb", data=frames[t:])
            g.attrs["complete"] = True


def tiny_pipeline(root, *extra, steps=3):
    """The whole pipeline on two tiny demo files (2 demos of 6 frames each) with tiny dims: ROOT/models."""
    rng = np.random.default_rng(0)
    demos = root / "demos"
    demos.mkdir()
    for i, ins in enumerate(TASKS):
        write_demo_file(demos / f"task{i}_demo.hdf5", ins, n_demos=2, t=6, size=64, rng=rng, expert_labels=i == 0)
    out = root / "models"
    pl.main(["--demos", str(demos), "--out", str(out), "--budget-minutes", "1", "--max-steps", str(steps), "--seed", "0",
             "--threads", "1", "--image", "32", "--hidden", "32", "--layers", "2", "--heads", "4", "--kv-heads", "2",
             "--intermediate", "64", "--vision-width", "32", "--wab-width", "16", "--lora-r", "2",
             "--batch", "4", "--batch-vae", "4", "--batch-drafter", "4", "--token-merge", "2", *extra])
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return tiny_pipeline(tmp_path_factory.mktemp("pipeline"))


def test_manifests_count_the_merged_image_tokens(run_dir):
    """The smoke run merges 2x2 patches (image 32, patch 4: 8x8 patches -> 4x4 = 16 tokens); every
    target's manifest says so, and the world bias is resized to that grid."""
    for stage in TARGETS:
        m = json.loads((run_dir / stage / "manifest.json").read_text())
        assert m["num_image_tokens"] == 16 and m["patch_grid"] == [4, 4], stage
        if "world_bias" in m:
            assert m["world_bias"]["spatial_align"]["to"] == [4, 4], stage


def finite_losses(history):
    assert history, "no logged steps"
    for row in history:
        for k, v in row.items():
            if k not in ("step", "t", "lr") and isinstance(v, float):
                assert math.isfinite(v), (k, row)


def check_against_manifest(path, spec):
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for got, want in ((s.get_inputs(), spec["inputs"]), (s.get_outputs(), spec["outputs"])):
        assert [g.name for g in got] == [w["name"] for w in want], path
        for g, w in zip(got, want):
            assert DT[g.type] == w["dtype"], (path, g.name)
            assert len(g.shape) == len(w["shape"]), (path, g.name)
            for a, b in zip(g.shape, w["shape"]):
                assert (isinstance(a, str) and isinstance(b, str)) or a == b, (path, g.name, g.shape, w["shape"])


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


def tiny_model_and_frames(seed=0):
    from types import SimpleNamespace as NS

    from wasd_train.models import TinyVLA
    from wasd_train.tiny_tokenizer import build_tokenizer

    rng = np.random.default_rng(seed)
    a = NS(hidden=32, layers=2, heads=4, kv_heads=2, intermediate=64, image=32, vision_width=32, vae_channels=4, wab_width=16)
    d = pl.make_dims(a)
    eps = [{"file": "f.hdf5", "demo": f"demo_{k}", "instruction": TASKS[k % 2], "suite": "libero_object",
            "frames": rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8), "next": np.zeros((5, 32, 32, 3), np.uint8),
            "actions": np.concatenate([rng.uniform(-1, 1, (5, 6)), rng.choice([-1.0, 1.0], (5, 1))], 1)}
           for k in range(2)]
    st = pl.norm_stats_from(pl.to_dataset_actions(np.concatenate([e["actions"] for e in eps])))
    torch.manual_seed(seed)
    model = TinyVLA(d).eval()
    return model, pl.Frames(eps, [0, 1], build_tokenizer(), st)


def test_greedy_action_tokens_are_a_fixed_point_of_the_teacher_forced_pass():
    """Free-running decoding: fed back as inputs, every action position's argmax is the token
    itself; and it is not the teacher-forced argmax (which sees the data's tokens), at least on
    one row of an untrained model — else the metric could not tell the two apart."""
    model, data = tiny_model_and_frames()
    idx = np.arange(len(data))
    free = pl.greedy_action_tokens(model, data, idx, use_wab=False)
    with torch.no_grad():
        x, _, n_pre, _ = pl.seq_batch(model, data, idx, False, inputs=free)
        logits, _ = pl.decoder_forward(model.lm, x)
        again = logits.argmax(-1).gather(1, pl.action_rows(n_pre)).numpy()
        x_tf, _, _, _ = pl.seq_batch(model, data, idx, False)
        tf = pl.decoder_forward(model.lm, x_tf)[0].argmax(-1).gather(1, pl.action_rows(n_pre)).numpy()
    assert np.array_equal(again, free)
    assert np.array_equal(tf[:, 0], free[:, 0])  # the first token sees no action tokens either way
    assert not np.array_equal(tf, free)


def one_task_demos(root, seed):
    """``root``/demos with one task file of two 6-step demos."""
    demos = root / "demos"
    demos.mkdir()
    write_demo_file(demos / "task0_demo.hdf5", TASKS[0], n_demos=2, t=6, size=64, rng=np.random.default_rng(seed))
    return demos


def test_ar_only_trains_and_exports_just_the_ar_target(tmp_path):
    """``--ar-only``: one model directory; with the conv vision stem, whose export must pass the
    same ONNX Runtime parity check (export_target raises otherwise)."""
    demos = one_task_demos(tmp_path, 1)
    out = tmp_path / "models"
    args = ["--demos", str(demos), "--out", str(out), "--budget-minutes", "1", "--max-steps", "2", "--threads", "1",
            "--image", "32", "--hidden", "32", "--layers", "2", "--heads", "4", "--kv-heads", "2", "--intermediate", "64",
            "--vision-width", "32", "--wab-width", "16", "--batch", "4", "--ar-only", "--vision-stem", "conv"]
    pl.main(args)
    pl.main(args)  # again into the same directory (a retrained DAgger round): its log is this run's only
    assert (out / "pipeline.log").read_text().count("pipeline (--ar-only) done in") == 1
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["ar_target"]
    summary = json.loads((out / "pipeline_summary.json").read_text())
    assert summary["ar_only"] and list(summary["stages"]) == ["ar_target"]
    assert json.loads((out / "ar_target" / "manifest.json").read_text())["kind"] == "target"
    cfg = json.loads((out / "ar_target" / "training_config.json").read_text())
    assert cfg["dims"]["vision_stem"] == "conv"
    log = json.loads((out / "ar_target" / "training_log.json").read_text())
    assert log["parity"]["ar_tokens_equal"]


def test_conv_vision_stem_keeps_the_patch_grid():
    from wasd_train.models import TinyDims, VisionEncoder

    for image, patch in ((32, 4), (128, 16)):
        d = TinyDims(hidden=32, image=image, patch=patch, vision_width=32, vision_stem="conv")
        enc = VisionEncoder(d)
        assert enc(torch.zeros(2, 3, image, image)).shape == (2, d.num_patches, 32)
        assert sum(isinstance(m, torch.nn.Conv2d) for m in enc.patchify) == int(math.log2(patch))
    with pytest.raises(ValueError, match="power-of-two"):
        VisionEncoder(TinyDims(image=48, patch=6, vision_stem="conv"))
    with pytest.raises(ValueError, match="unknown vision stem"):
        VisionEncoder(TinyDims(vision_stem="resnet"))


def test_input_token_noise_corrupts_inputs_not_labels():
    """``--input-token-noise``: fed-back action tokens are replaced by random action tokens at the
    given rate; the labels the loss sees stay the data's; 0 leaves the inputs (and the RNG) alone."""
    rng = np.random.default_rng(0)
    tokens = np.full((2000, 7), 400, np.int64)
    assert pl.corrupt_action_inputs(rng, tokens, 0.0) is None
    state = rng.bit_generator.state
    assert pl.corrupt_action_inputs(rng, tokens, 0.0) is None and rng.bit_generator.state == state
    fed = pl.corrupt_action_inputs(rng, tokens, 0.3)
    changed = fed != tokens
    assert 0.27 < changed.mean() < 0.33  # (a random token equal to 400 counts as unchanged: 1/256)
    assert fed.min() >= pl.VOCAB_BASE - 256 and fed.max() < pl.VOCAB_BASE
    model, data = tiny_model_and_frames()
    idx = np.arange(len(data))
    bad = pl.corrupt_action_inputs(rng, data.tokens[idx], 1.0)
    x_clean, lab_clean, _, _ = pl.seq_batch(model, data, idx, False)
    x_bad, lab_bad, _, _ = pl.seq_batch(model, data, idx, False, inputs=bad)
    assert torch.equal(lab_clean, lab_bad) and not torch.equal(x_clean, x_bad)


def test_input_token_noise_must_be_a_probability(tmp_path):
    args = pl.parser().parse_args(["--demos", str(tmp_path), "--out", str(tmp_path / "o"), "--input-token-noise", "1.5"])
    with pytest.raises(ValueError, match="input-token-noise"):
        pl.run(args, log=lambda m: None)
    assert pl.parser().parse_args(["--demos", "x", "--out", "y"]).input_token_noise == pl.INPUT_TOKEN_NOISE_DEFAULT


def test_patch_option_sets_the_image_token_count_apart_from_the_image_size(tmp_path):
    """--patch decouples the patch grid from image/8: image 32 / patch 8 gives a 4x4 grid (16
    image tokens) and the vision encoder emits that many; the default stays image/8 (64 tokens);
    a patch that does not divide the image is refused before anything is written."""
    from types import SimpleNamespace as NS

    from wasd_train.models import TinyVLA

    base = dict(hidden=32, layers=2, heads=4, kv_heads=2, intermediate=64, image=32, vision_width=32,
                vae_channels=4, wab_width=16)
    assert pl.make_dims(NS(**base)).num_patches == 64
    d = pl.make_dims(NS(**base, patch=8))
    assert (d.grid, d.num_patches, d.vae_grid) == (4, 16, 4)
    feats = TinyVLA(d).eval().vision(torch.zeros(2, 3, 32, 32))
    assert tuple(feats.shape) == (2, 16, 32)
    out = tmp_path / "never"
    for bad in (["--patch", "5"], ["--patch", "0"], ["--token-merge", "3"], ["--token-merge", "0"]):
        with pytest.raises(SystemExit):
            pl.main(["--demos", str(tmp_path), "--out", str(out), "--image", "32", *bad])
        assert not out.exists()


def test_token_merge_concatenates_each_k_by_k_block_of_patches_into_one_token():
    """--token-merge 2: the 8x8 patch grid becomes 4x4 tokens, and the projector's input for merged
    token (r, c) is patches (2r, 2c), (2r, 2c+1), (2r+1, 2c), (2r+1, 2c+1) after the vision block,
    concatenated in that order (row-major over both grids)."""
    from types import SimpleNamespace as NS

    from wasd_train.models import VisionEncoder

    d = pl.make_dims(NS(hidden=32, layers=2, heads=4, kv_heads=2, intermediate=64, image=32, vision_width=16,
                        vae_channels=4, wab_width=16, token_merge=2))
    assert (d.patch_grid, d.grid, d.num_patches) == (8, 4, 16)
    enc = VisionEncoder(d).eval()
    seen = {}
    enc.fc1.register_forward_hook(lambda m, i, o: seen.update(x=i[0].detach()))
    img = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        out = enc(img)
        patches = enc.norm(enc.block(enc.patchify(img).flatten(2).transpose(1, 2) + enc.pos))[0]
    assert tuple(out.shape) == (1, 16, 32) and tuple(seen["x"].shape) == (1, 16, 4 * 16)
    for r in range(4):
        for c in range(4):
            want = torch.cat([patches[pr * 8 + pc] for pr in (2 * r, 2 * r + 1) for pc in (2 * c, 2 * c + 1)])
            assert torch.allclose(seen["x"][0, r * 4 + c], want, atol=1e-6), (r, c)


def test_clock_schedule_follows_the_step_cap_when_it_binds():
    """With --max-steps the LR schedule's position is the larger of elapsed/seconds and
    step/max_steps: a step-capped run reaches the end of its cosine; without a cap it is time."""
    c = pl.Clock(3600.0, 100)
    assert not c.done(50) and c.frac() == pytest.approx(0.5, abs=1e-3)
    assert c.done(100) and c.frac() == 1.0
    t = pl.Clock(3600.0, None)
    assert not t.done(50) and t.frac() < 0.01


SMOKE_SIZE = ["--image", "32", "--hidden", "32", "--layers", "2", "--heads", "4", "--kv-heads", "2",
              "--intermediate", "64", "--vision-width", "32", "--wab-width", "16", "--token-merge", "2"]


def initializers(path):
    import onnx
    from onnx import numpy_helper

    return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}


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


def two_task_demos(tmp_path, seed):
    """Two demo files (both TASKS, 2 demos of 6 steps each) under tmp_path/demos."""
    rng = np.random.default_rng(seed)
    demos = tmp_path / "demos"
    demos.mkdir()
    for i, ins in enumerate(TASKS):
        write_demo_file(demos / f"task{i}_demo.hdf5", ins, n_demos=2, t=6, size=64, rng=rng)
    return demos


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
