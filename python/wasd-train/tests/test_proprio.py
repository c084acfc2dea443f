"""--proprio gripper: the robot-state input of the target (the gripper's finger qpos beside the
image), through training, export, ONNX Runtime parity, the manifest, and warm starts."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("peft")
ort = pytest.importorskip("onnxruntime")
h5py = pytest.importorskip("h5py")

from pipeline_helpers import TASKS, initializers, tiny_pipeline, write_demo_file  # noqa: E402

from wasd_train import pipeline as pl  # noqa: E402
from wasd_train.warm_start import WarmStartError  # noqa: E402

SIZE = ["--threads", "1", "--image", "32", "--hidden", "32", "--layers", "2", "--heads", "4", "--kv-heads", "2",
        "--intermediate", "64", "--vision-width", "32", "--wab-width", "16", "--batch", "4", "--token-merge", "2"]


def gripper_demos(root, seed, name="demos"):
    demos = root / name
    demos.mkdir()
    rng = np.random.default_rng(seed)
    for i, ins in enumerate(TASKS):
        write_demo_file(demos / f"task{i}_demo.hdf5", ins, n_demos=2, t=6, size=64, rng=rng, gripper_states=True)
    return demos


def vision(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def proprio_run(tmp_path_factory):
    """The whole pipeline (every stage) with --proprio gripper on demos with obs/gripper_states."""
    root = tmp_path_factory.mktemp("proprio")
    demos = gripper_demos(root, 3)
    out = root / "models"
    pl.main(["--demos", str(demos), "--out", str(out), "--budget-minutes", "1", "--max-steps", "4", "--seed", "0",
             "--lr", "3e-3", "--lora-r", "2", "--batch-vae", "4", "--batch-drafter", "4", "--proprio", "gripper", *SIZE])
    return out


@pytest.mark.parametrize("stage", ["ar_target", "wa_target", "wa_novideo_target"])
def test_every_target_exports_a_proprio_input_that_moves_its_image_features(proprio_run, stage):
    tdir = proprio_run / stage
    m = json.loads((tdir / "manifest.json").read_text())
    assert m["proprio"]["dim"] == 2 and m["proprio"]["name"] == "gripper_qpos" and m["requires"] == ["proprio"]
    ins = m["tensors"]["vision_encoder.onnx"]["inputs"]
    assert [t["name"] for t in ins] == ["pixel_values", "proprio"]
    assert ins[1] == {"name": "proprio", "dtype": "float32", "shape": ["batch", 2]}
    log = json.loads((tdir / "training_log.json").read_text())
    assert log["parity"]["ar_tokens_equal"] and log["parity"]["max_abs.image_features"] < 1e-4
    cfg = json.loads((tdir / "training_config.json").read_text())
    assert cfg["dims"]["proprio_dim"] == 2 and cfg["proprio"]["standardization_from"].startswith("this run's")
    # the standardization is the training frames' own: centre between the open and the closing qpos
    assert 0.01 < cfg["proprio"]["center"][0] < 0.039 and cfg["proprio"]["scale"][0] > 0.005
    s = vision(tdir / "vision_encoder.onnx")
    pv = np.zeros((2, 3, 32, 32), np.float32)
    open_, closed = [0.04, -0.04], [0.0, 0.0]
    a, b = s.run(None, {"pixel_values": pv, "proprio": np.array([open_, closed], np.float32)})[0]
    assert np.max(np.abs(a - b)) > 1e-6  # trained: the state reaches the image tokens
    aa = s.run(None, {"pixel_values": pv[:1], "proprio": np.array([open_], np.float32)})[0][0]
    assert np.allclose(aa, a, atol=1e-6)  # per row: batched = one at a time
    with pytest.raises(Exception):
        s.run(None, {"pixel_values": pv})  # the input is required


def test_an_image_only_export_starts_a_proprio_model_that_computes_what_it_did(tmp_path):
    """--init-from an image-only export with --proprio: every image-only weight loaded, the new
    encoder's output layer at zero (the reference check passes: the same logits whatever the state);
    then --init-from that proprio export loads the encoder too and keeps its standardization."""
    (tmp_path / "base").mkdir()
    base_run = tiny_pipeline(tmp_path / "base", "--ar-only", steps=2)
    demos = gripper_demos(tmp_path, 5)
    common = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "1", "--ar-only", "--lr", "1e-9",
              "--proprio", "gripper", *SIZE]
    out = tmp_path / "p1"
    pl.main(common + ["--out", str(out), "--init-from", str(base_run / "ar_target")])
    cfg = json.loads((out / "ar_target" / "training_config.json").read_text())
    assert cfg["init_from"]["ar_tokens_equal"] and cfg["dims"]["proprio_dim"] == 2
    s = vision(out / "ar_target" / "vision_encoder.onnx")
    pv = np.random.default_rng(0).normal(size=(2, 3, 32, 32)).astype(np.float32)
    a, b = s.run(None, {"pixel_values": pv[:1].repeat(2, 0), "proprio": np.array([[0.04, -0.04], [0, 0]], np.float32)})[0]
    assert np.max(np.abs(a - b)) < 1e-6  # one step at lr 1e-9: the state still adds (almost) nothing
    old = vision(base_run / "ar_target" / "vision_encoder.onnx").run(None, {"pixel_values": pv[:1]})[0][0]
    assert np.max(np.abs(a - old)) < 1e-4
    out2 = tmp_path / "p2"
    pl.main(common + ["--out", str(out2), "--init-from", str(out / "ar_target")])
    cfg2 = json.loads((out2 / "ar_target" / "training_config.json").read_text())
    assert cfg2["init_from"]["ar_tokens_equal"]
    assert cfg2["proprio"]["standardization_from"].endswith("(warm start)")
    assert cfg2["proprio"]["center"] == cfg["proprio"]["center"]
    w1, w2 = initializers(out / "ar_target" / "vision_encoder.onnx"), initializers(out2 / "ar_target" / "vision_encoder.onnx")
    assert w1.keys() == w2.keys() and max(float(np.max(np.abs(w1[k] - w2[k]))) for k in w1) < 1e-5
    # a proprio export cannot continue as an image-only model
    with pytest.raises(WarmStartError, match="proprio_dim"):
        pl.main([a for a in common if a not in ("--proprio", "gripper")] + ["--out", str(tmp_path / "p3"),
                                                                         "--init-from", str(out / "ar_target")])


def test_demos_without_the_state_are_refused_by_name(tmp_path):
    demos = tmp_path / "demos"
    demos.mkdir()
    write_demo_file(demos / "task0_demo.hdf5", TASKS[0], n_demos=1, t=6, size=64, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="demo_0 has no obs/gripper_states"):
        pl.main(["--demos", str(demos), "--out", str(tmp_path / "m"), "--budget-minutes", "1", "--max-steps", "1",
                 "--ar-only", "--proprio", "gripper", *SIZE])


def test_the_state_enters_the_content_digest_only_when_read(tmp_path):
    demos = gripper_demos(tmp_path, 9)
    quiet = {"log": lambda *_: None}
    plain = pl.load_demos([str(demos)], 32, **quiet)
    with_state = pl.load_demos([str(demos)], 32, proprio="obs/gripper_states", **quiet)
    assert plain["data_sha256"] == with_state["data_sha256"]  # the same files
    assert plain["data_content_sha256"] != with_state["data_content_sha256"]  # what training reads differs
    assert "proprio" not in plain["episodes"][0]
    assert with_state["episodes"][0]["proprio"].shape == (6, 2)


def test_a_proprio_set_is_rebuilt_on_its_ar_target_and_its_targets(proprio_run, tmp_path):
    """How a closed-loop-tested proprio AR target becomes a bundled set: ``--ar-target-from`` it
    (the AR target exported again unchanged, the WA arms and drafters trained on it, every target
    with the state input), then ``--targets-from`` that set with a prompt window (the drafters
    alone). Without --proprio the proprio export is refused by name."""
    demos = gripper_demos(tmp_path, 11)
    common = ["--demos", str(demos), "--budget-minutes", "1", "--max-steps", "2", "--seed", "0", "--lora-r", "2",
              "--batch-vae", "4", "--batch-drafter", "4", *SIZE]
    out = tmp_path / "set"
    pl.main(common + ["--out", str(out), "--ar-target-from", str(proprio_run / "ar_target"), "--proprio", "gripper"])
    assert "decoder_model_merged.onnx byte-identical to the source: True" in (out / "pipeline.log").read_text()
    a, b = initializers(proprio_run / "ar_target" / "vision_encoder.onnx"), initializers(out / "ar_target" / "vision_encoder.onnx")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)  # the state encoder too
    for stage in ("ar_target", "wa_target", "wa_novideo_target"):
        m = json.loads((out / stage / "manifest.json").read_text())
        assert m["requires"] == ["proprio"] and m["proprio"]["dim"] == 2, stage
        assert json.loads((out / stage / "training_log.json").read_text())["parity"]["ar_tokens_equal"], stage
    cfg = json.loads((out / "wa_target" / "training_config.json").read_text())
    assert cfg["proprio"]["standardization_from"].endswith("(warm start)")
    w8 = tmp_path / "set-w8"
    pl.main(common + ["--out", str(w8), "--targets-from", str(out), "--proprio", "gripper",
                      "--drafter-prompt-window", "3"])
    for stage in ("drafter_ar", "drafter_wa"):
        assert json.loads((w8 / stage / "manifest.json").read_text())["prompt_window"] == 3
        par = json.loads((w8 / stage / "training_log.json").read_text())["parity"]
        assert max(v for k, v in par.items() if k.startswith("max_abs")) < 1e-4, stage
    logged = (w8 / "pipeline.log").read_text()
    assert "world_bias.onnx byte-identical to the source: True" in logged
    for source in (["--ar-target-from", str(proprio_run / "ar_target")], ["--targets-from", str(out)]):
        with pytest.raises(WarmStartError, match="proprio_dim"):
            pl.main(common + ["--out", str(tmp_path / "no-flag"), *source])
