"""The training pipeline's model pieces at tiny dims: greedy decoding, the vision stem, input token
noise, patch and token-merge options, the clock schedule."""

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
from pipeline_helpers import tiny_model_and_frames, one_task_demos  # noqa: E402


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
