"""``wasd-distill-drafter`` on the tiny export: frames from LIBERO-layout HDF5 files (made here
from the recorded LIBERO-Object observations) and an ``observations.json`` folder; the drafter's
ONNX export against its PyTorch module; exact speculation with it through ``wasd act`` repeating
the target's AR tokens on held-out frames, and its measured acceptance there above that of the
same drafter at its random initialisation."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from wasd_export import contract
from wasd_export.cli import distill_main
from wasd_export.distill import DistillError, OnnxTarget, distill
from wasd_export.frames import DataError, instruction_of, load_frames, split_heldout

from conftest import REPO, wasd_bin

OBS = REPO / "fixtures" / "observations" / "libero_object"
HELD_TASKS = 3  # the last tasks (in file order) are held out whole
STEPS, BATCH = 60, 8
MEASURED: dict = {}


@pytest.fixture(scope="module", autouse=True)
def _report():
    torch.set_num_threads(1)
    yield
    if MEASURED:
        print("\ndistilled drafter on the tiny export:", json.dumps(MEASURED, sort_keys=True))


def _tasks() -> dict[str, list[dict]]:
    obs = json.loads((OBS / "observations.json").read_text())["observations"]
    tasks: dict[str, list[dict]] = {}
    for o in obs:
        tasks.setdefault(o["instruction"], []).append(o)
    return tasks


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> tuple[Path, Path]:
    """Training frames as LIBERO writes them (one ``<task>_demo.hdf5`` per task, frames upside
    down, the instruction in ``problem_info``) and held-out tasks as an observations.json folder."""
    import h5py
    from PIL import Image

    root = tmp_path_factory.mktemp("frames")
    hdf5, held = root / "demos", root / "held"
    hdf5.mkdir()
    held.mkdir()
    tasks = list(_tasks().items())
    for instr, obs in tasks[:-HELD_TASKS]:
        frames = np.stack([np.asarray(Image.open(OBS / o["image"]).convert("RGB")) for o in obs])
        with h5py.File(hdf5 / (instr.replace(" ", "_") + "_demo.hdf5"), "w") as f:
            g = f.create_group("data")
            g.attrs["problem_info"] = json.dumps({"language_instruction": instr, "problem_name": "libero_object"})
            g.create_dataset("demo_0/obs/agentview_rgb", data=frames[:, ::-1, ::-1])  # LIBERO's stored orientation
            g.create_dataset("demo_0/actions", data=np.zeros((len(obs), 7)))
    entries = []
    for _, obs in tasks[-HELD_TASKS:]:
        for o in obs:
            shutil.copy(OBS / o["image"], held / o["image"])
            entries.append({"image": o["image"], "instruction": o["instruction"], "step": o["step"]})
    (held / "observations.json").write_text(json.dumps({"format": "wasd-observations/1", "observations": entries}))
    return hdf5, held


@pytest.fixture(scope="module")
def distilled(target, data, tmp_path_factory) -> dict:
    hdf5, held = data
    out = tmp_path_factory.mktemp("drafter") / "drafter"
    r = distill(target, load_frames(hdf5), load_frames(held), out, steps=STEPS, batch=BATCH, log=lambda s: None)
    return {**r, "dir": out}


@pytest.fixture(scope="module")
def untrained(target, data, tmp_path_factory) -> dict:
    """The same drafter, exported at its random initialisation (0 steps)."""
    hdf5, held = data
    out = tmp_path_factory.mktemp("drafter0") / "drafter"
    r = distill(target, load_frames(hdf5), load_frames(held), out, steps=0, batch=BATCH, log=lambda s: None)
    return {**r, "dir": out}


def test_hdf5_frames_are_the_recorded_frames(data):
    hdf5, held = data
    frames = load_frames(hdf5)
    tasks = list(_tasks().items())[:-HELD_TASKS]
    want = {(instr, o["image"]) for instr, obs in tasks for o in obs}
    assert len(frames) == len(want) and {f.instruction for f in frames} == {t for t, _ in tasks}
    from PIL import Image

    by_task = {instr: [np.asarray(Image.open(OBS / o["image"]).convert("RGB")) for o in obs] for instr, obs in tasks}
    for f in frames:  # rotated back by 180 degrees: the frames as recorded
        assert any(np.array_equal(f.image, im) for im in by_task[f.instruction]), f.source
    assert len(load_frames(hdf5, stride=2)) == sum(len(range(0, len(o), 2)) for _, o in tasks)
    train, heldout = split_heldout(frames, 0.3, seed=0)
    assert train and heldout and not {f.group for f in train} & {f.group for f in heldout}
    assert [f.instruction for f in load_frames(held)] == [o["instruction"] for _, obs in list(_tasks().items())[-HELD_TASKS:]
                                                          for o in obs]
    assert instruction_of(Path("KITCHEN_SCENE3_turn_on_the_stove_demo.hdf5"), {}) == "turn on the stove"
    with pytest.raises(DataError, match="observations.json"):
        load_frames(OBS.parent)


def test_rollouts_are_the_runtime_ar_tokens(target, data, tmp_path):
    """The self-distillation labels (ONNX Runtime greedy decoding, the runtime's resize and prompt)
    are the tokens ``wasd act`` decodes."""
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary (cargo build -p wasd, or set WASD_BIN)")
    t = OnnxTarget(target)
    _, held = data
    (tmp_path / "ar.toml").write_text(f'name = "ar"\n[target]\ndir = "{target}"\n[world_bias]\nkind = "none"\n')
    for f in load_frames(held)[:2] + load_frames(OBS.parent / "tiny")[:1]:  # 128 px and 64 px frames (resized)
        png = tmp_path / "f.png"
        from PIL import Image

        Image.fromarray(f.image).save(png)
        r = subprocess.run([str(exe), "act", "--config", str(tmp_path / "ar.toml"), "--image", str(png),
                            "--instruction", f.instruction, "--json"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["tokens"] == t.rollout(f)["tokens"], f.source


def test_drafter_onnx_matches_pytorch(distilled, target, data):
    """drafter.onnx against the trained PyTorch module on a held-out frame: the prefill rows
    (the last prompt_window rows of the target's prefill), then two chain steps on the cache."""
    d, mod, out = distilled["tiny_dims"], distilled["module"], distilled["dir"]
    man = json.loads((out / "manifest.json").read_text())
    assert man["kind"] == "drafter" and man["style"] == "eagle" and man["target"] == json.loads(
        (target / "manifest.json").read_text())["name"]
    assert man["prompt_window"] == 8 and man["requires"] == ["prompt_window"] and man["hidden_size"] == d.hidden
    t = OnnxTarget(target)
    r = t.rollout(load_frames(data[1])[-1])
    n = r["npre"]
    e = np.concatenate([r["x"][1:n], t.embed(r["tokens"][:1])[0]])[-8:][None]
    h = r["prefill_hidden"][-8:][None]
    sess = contract.ort_session(out / "drafter.onnx")
    z = np.zeros((1, d.kv_heads, 0, d.head_dim), np.float32)
    past_t, past_o = (torch.from_numpy(z), torch.from_numpy(z)), (z, z)
    worst, pos = 0.0, 0
    for step in range(3):
        rows = e.shape[1]
        bias = contract.causal_bias(rows, pos)
        positions = torch.arange(pos, pos + rows)[None]
        with torch.no_grad():
            lt, ht, kt, vt = mod(torch.from_numpy(e), torch.from_numpy(h), bias, positions, *past_t)
        lo, ho, ko, vo = sess.run(None, {"inputs_embeds": e, "target_hidden": h, "attention_bias": bias.numpy(),
                                         "position_ids": positions.numpy(), "past_key_values.0.key": past_o[0],
                                         "past_key_values.0.value": past_o[1]})
        worst = max(worst, *(float(np.abs(a - b.numpy()).max()) for a, b in ((lo, lt), (ho, ht), (ko, kt), (vo, vt))))
        assert int(lo[0, -1].argmax()) == int(lt[0, -1].argmax())
        # the next chain step: the drafted token's embedding with the drafter's own last hidden state
        e, h = t.embed([int(lo[0, -1].argmax())]), ho[:, -1:]
        past_t, past_o, pos = (kt, vt), (ko, vo), pos + rows
    MEASURED["drafter_onnx_vs_torch_max_abs"] = worst
    assert worst < 1e-4
    par = json.loads((out / "reference.json").read_text())["parity"]
    assert max(v for k, v in par.items() if k.startswith("max_abs")) < 1e-4


def _act(exe, cfg: Path, png: Path, instruction: str) -> dict:
    r = subprocess.run([str(exe), "act", "--config", str(cfg), "--image", str(png), "--instruction", instruction,
                        "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_exact_speculation_is_lossless_and_the_drafter_accepts(distilled, untrained, target, data, tmp_path):
    exe = wasd_bin()
    if exe is None:
        pytest.skip("no wasd binary (cargo build -p wasd, or set WASD_BIN)")
    key = json.loads((target / "manifest.json").read_text())["action"]["default_unnorm_key"]
    ar = tmp_path / "ar.toml"
    ar.write_text(f'name = "ar"\n[target]\ndir = "{target}"\nunnorm_key = "{key}"\n[world_bias]\nkind = "none"\n')
    _, held = data
    obs = json.loads((held / "observations.json").read_text())["observations"]
    acc = {}
    for which, r in (("distilled", distilled), ("initialisation", untrained)):
        cfg = r["dir"] / "exact-chain.toml"
        assert 'kind = "exact"' in cfg.read_text() and 'shape = "chain"' in cfg.read_text()
        accepted = drafted = rounds = 0
        for o in obs:
            base = _act(exe, ar, held / o["image"], o["instruction"])
            spec = _act(exe, cfg, held / o["image"], o["instruction"])
            assert spec["lossless"] and spec["tokens"] == base["tokens"], (which, o["image"])
            assert spec["action"] == base["action"]
            s = spec["stats"]
            accepted += sum(s["accepted_per_round"])
            drafted += s["draft_tokens"]
            rounds += s["rounds"]
        acc[which] = {"accepted_per_draft_token": accepted / max(drafted, 1),
                      "mean_accepted_length": 1 + accepted / max(rounds, 1), "frames": len(obs)}
    MEASURED["wasd_act_heldout"] = acc
    MEASURED["python_heldout"] = distilled["heldout"]
    d, u = acc["distilled"], acc["initialisation"]
    assert d["accepted_per_draft_token"] > u["accepted_per_draft_token"]
    assert d["mean_accepted_length"] > u["mean_accepted_length"]
    h = distilled["heldout"]
    assert h["trained"]["top1_agree_action_rows"] > h["initialisation"]["top1_agree_action_rows"]
    assert h["trained"]["kl"] < h["initialisation"]["kl"]


def test_cli_writes_a_drafter_and_refuses_bad_input(target, data, tmp_path, capsys):
    hdf5, _ = data
    out = tmp_path / "cli"
    assert distill_main([str(target), str(hdf5), str(out), "--steps", "1", "--batch", "2", "--stride", "2",
                         "--heldout-fraction", "0.3", "--prompt-window", "4", "--gamma", "2"]) == 0
    assert "held-out top-1 agreement" in capsys.readouterr().out
    for f in ("drafter.onnx", "manifest.json", "reference.json", "exact-chain.toml", "distill_report.json"):
        assert (out / f).exists(), f
    rep = json.loads((out / "distill_report.json").read_text())
    assert rep["training"]["steps"] == 1 and rep["prompt_window"] == 4 and rep["heldout_frames"] > 0
    assert json.loads((out / "manifest.json").read_text())["prompt_window"] == 4
    assert "gamma = 2" in (out / "exact-chain.toml").read_text()
    exe = wasd_bin()
    if exe is not None:
        r = subprocess.run([str(exe), "inspect", str(out)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "matches the manifest" in r.stdout, r.stdout + r.stderr
    assert distill_main([str(target), str(tmp_path / "nothing"), str(tmp_path / "x")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad_target"
    shutil.copytree(target, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["decoder"]["hidden_states"] = False
    (bad / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DistillError, match="hidden_states"):
        OnnxTarget(bad)
    assert distill_main([str(bad), str(hdf5), str(tmp_path / "y")]) == 2
