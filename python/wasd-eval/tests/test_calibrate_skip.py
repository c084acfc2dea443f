"""HeiSD verify-skip calibration (``wasd_eval.calibrate_skip``): the rules on made-up pairs, the
pairs through the Rust policy on the tiny fixture, and the bundled LIBERO configs against their
committed calibration files."""
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from wasd_eval import calibrate_skip as C

ROOT = Path(__file__).resolve().parents[3]


def test_min_rule_is_the_least_similar_acceptable_pair():
    sim = [0.2, 0.5, 0.9, 0.95, 0.99]
    ok = [False, True, False, True, True]
    r = C.choose_thresholds(sim, ok, precision=0.9, min_support=1)
    assert r["min"]["threshold"] == 0.5 and r["min"]["skipped"] == 4
    assert r["min"]["precision"] == pytest.approx(0.75)
    assert r["pairs"] == 5 and r["acceptable"] == 3 and r["base_rate"] == pytest.approx(0.6)


def test_precision_rule_skips_the_largest_set_that_is_precise_enough():
    # top 3 by similarity: ok ok bad -> 2/3; top 2: 1.0; top 5: 3/5
    sim = [0.99, 0.98, 0.97, 0.5, 0.4]
    ok = [True, True, False, True, False]
    r = C.choose_thresholds(sim, ok, precision=0.9, min_support=1)["precision"]
    assert r["threshold"] == 0.98 and r["skipped"] == 2 and r["precision"] == 1.0
    r = C.choose_thresholds(sim, ok, precision=0.6, min_support=1)["precision"]
    assert r["threshold"] == 0.4 and r["skipped"] == 5  # 3/5 = 0.6 over all
    # support: 2 pairs are too few -> never skip
    r = C.choose_thresholds(sim, ok, precision=0.9, min_support=3, never=1.01)["precision"]
    assert r["threshold"] == 1.01 and r["skipped"] == 0 and "never skip" in r["note"]


def test_ties_are_not_split():
    # three pairs at one similarity, one of them bad: the threshold takes all three or none
    r = C.choose_thresholds([0.9, 0.9, 0.9, 0.1], [True, True, False, True], precision=0.9, min_support=1)
    assert r["precision"]["threshold"] == 1.01
    r = C.choose_thresholds([0.9, 0.9, 0.9, 0.1], [True, True, False, False], precision=0.6, min_support=1)
    assert r["precision"]["threshold"] == 0.9 and r["precision"]["skipped"] == 3  # 2/3; all four: 1/2


def test_no_acceptable_pair_never_skips_and_bad_input_is_refused():
    r = C.choose_thresholds([0.3, 0.8], [False, False], never=1.01)
    assert r["min"]["threshold"] == 1.01 and r["precision"]["threshold"] == 1.01
    with pytest.raises(ValueError):
        C.choose_thresholds([0.1, 0.2], [True])
    with pytest.raises(ValueError):
        C.choose_thresholds([0.1], [True], precision=0.0)


def test_pair_from_stats_reads_the_first_round():
    st = {"similarity_per_round": [0.93, 0.93], "modes": ["Retrieval", "Retrieval"], "skipped_rounds": 0,
          "tokens": [1] * 7, "accepted_per_round": [3, 3]}
    assert C.pair_from_stats(st) == (pytest.approx(0.93), False)
    st["accepted_per_round"] = [6]
    assert C.pair_from_stats(st) == (pytest.approx(0.93), True)
    assert C.pair_from_stats({**st, "modes": ["Drafter"]}) is None
    assert C.pair_from_stats({**st, "similarity_per_round": [None]}) is None
    with pytest.raises(ValueError, match="verify-skip"):
        C.pair_from_stats({**st, "skipped_rounds": 1})


def write_demos(path: Path, n: int = 3, steps: int = 6):
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(1)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs.update({"instruction": "pick up the alphabet soup and place it in the basket",
                           "image_rotated_180": True})
        for k in range(n):
            g = data.create_group(f"demo_{k}")
            g.create_group("obs").create_dataset(
                "agentview_rgb", data=rng.integers(0, 256, (steps, 64, 64, 3), dtype=np.uint8))


def write_store(path: Path, tokens, key_dim: int = 64, lookahead: int = 3):
    """A one-entry `.wret` (crates/verifiers/src/retrieval.rs layout): a fixed key, `tokens` as
    the action and its look-ahead."""
    import struct

    key = np.random.default_rng(5).standard_normal(key_dim).astype("<f4")
    with open(path, "wb") as f:
        f.write(b"WASDRET1")
        f.write(struct.pack("<IIIIIQ", 1, key_dim, 7, lookahead, 0, 1))
        f.write(key.tobytes())
        f.write(np.asarray(list(tokens) * (1 + lookahead), "<u4").tobytes())


@pytest.mark.parametrize("store", ["fixture", "greedy-of-frame-0"])
def test_calibration_through_the_policy_predicts_what_skipping_does(tmp_path, store):
    """On the tiny fixture: the pairs come from demos first_demo.. only; a policy run with the
    calibrated threshold skips exactly the frames whose similarity reaches it; on frames labelled
    acceptable, skipping commits the same tokens as verifying does. With the fixture store no
    pair is acceptable (never skip); with a one-entry store holding the target's own greedy
    action on the first calibration frame, that frame's pair is acceptable."""
    wasd = pytest.importorskip("wasd")
    import h5py

    write_demos(tmp_path / "task_demo.hdf5")
    instr = "pick up the alphabet soup and place it in the basket"
    cfg = ROOT / "configs" / "tiny-heisd.toml"
    if store != "fixture":
        with h5py.File(tmp_path / "task_demo.hdf5") as f:
            frame0 = f["data"]["demo_1"]["obs/agentview_rgb"][0]
        # the target's greedy action (exact verification = AR greedy) on that frame
        exact = wasd.Policy.from_config(str(cfg), overrides='[verifier]\nkind = "exact"\nheisd = {}\n')
        _, st = exact.act(frame0, instr, step=0)
        write_store(tmp_path / "one.wret", st["tokens"])
        text = cfg.read_text().replace('"../', f'"{ROOT}/')
        text = text.replace(f'"{ROOT}/fixtures/stores/tiny-alphabet-soup.wret"', f'"{tmp_path / "one.wret"}"')
        assert "one.wret" in text
        cfg = tmp_path / "one.toml"
        cfg.write_text(text)
    out = C.main(["--config", str(cfg), "--demos", str(tmp_path), "--first-demo", "1", "--per-file", "0",
                  "--precision", "0.5", "--min-support", "1", "--out", str(tmp_path / "cal.json")])
    assert out["pairs"] == 12 and out["demos"] == 2  # demos 1 and 2, 6 steps each
    assert sum(out["first_round_accepted"].values()) == 12
    if store == "fixture":
        assert out["acceptable"] == 0 and out["threshold"] == 1.01
    else:
        assert out["pairs_list"][0][1] == 1 and out["acceptable"] >= 1 and out["threshold"] <= 1.0
    assert json.loads((tmp_path / "cal.json").read_text())["threshold"] == out["threshold"]
    t = out["threshold"]
    calib = wasd.Policy.from_config(str(cfg), overrides=C.CALIBRATION_OVERRIDES)
    skipping = wasd.Policy.from_config(str(cfg), overrides=f"[drafter.retrieval]\ntop_k = 1\n{out['toml']}")
    always = wasd.Policy.from_config(
        str(cfg), overrides="[drafter.retrieval]\ntop_k = 1\n[verifier.heisd.skip]\nthreshold = -2.0\nmin_threshold = -2.0\n")
    pairs = iter(out["pairs_list"])
    with h5py.File(tmp_path / "task_demo.hdf5") as f:
        for k in ("demo_1", "demo_2"):
            for p in (calib, skipping, always):
                p.reset()
            for step, img in enumerate(f["data"][k]["obs/agentview_rgb"][()]):
                _, sc = calib.act(img, instr, step=step)
                _, ss = skipping.act(img, instr, step=step)
                _, sa = always.act(img, instr, step=step)
                sim, acceptable = C.pair_from_stats(sc)
                assert next(pairs) == [round(sim, 7), int(acceptable), sc["accepted_per_round"][0]]
                assert ss["skipped_rounds"] == int(sim >= t)
                assert sa["skipped_rounds"] == 1
                if acceptable:
                    assert sa["tokens"] == sc["tokens"]


def test_calibration_refuses_a_config_without_heisd(tmp_path):
    pytest.importorskip("wasd")
    write_demos(tmp_path / "task_demo.hdf5")
    with pytest.raises(SystemExit, match="not a HeiSD config"):
        C.main(["--config", str(ROOT / "configs" / "tiny-ar.toml"), "--demos", str(tmp_path), "--first-demo", "0",
                "--out", str(tmp_path / "x.json")])


@pytest.mark.parametrize("suite,variant", [("libero_spatial", ""), ("libero_object", ""), ("libero_spatial", "hybrid")])
def test_bundled_heisd_configs_use_their_committed_calibration(suite, variant):
    """A bundled HeiSD config's T_skip is the threshold its calibration file chose (so a rebuilt
    store without a new calibration, or a hand edit, fails here), from pairs on that store.
    ``configs/libero-<suite>-wa-heisd[-<variant>].toml`` goes with
    ``models/<suite>/heisd[_<variant>]_skip_calibration.json``."""
    short = suite.removeprefix("libero_")
    cfg_path = ROOT / "configs" / f"libero-{short}-wa-heisd{'-' + variant if variant else ''}.toml"
    cal_path = ROOT / "models" / suite / f"heisd{'_' + variant if variant else ''}_skip_calibration.json"
    assert cfg_path.exists(), cfg_path
    if not cal_path.exists():
        pytest.skip(f"{cal_path} not committed (the config keeps the default T_skip)")
    cfg = tomllib.loads(cfg_path.read_text())
    cal = json.loads(cal_path.read_text())
    assert cal["format"] == C.FORMAT
    got = cfg["verifier"]["heisd"]["skip"]["threshold"]
    assert np.float32(got) == np.float32(cal["threshold"]), (got, cal["threshold"])
    store = (cfg_path.parent / cfg["drafter"]["store"]).resolve()
    from wasd_eval.configs import file_hash

    assert cal["config"]["model_hashes"]["retrieval_store"] == file_hash(store)
    assert cal["config"]["config"] == cfg_path.stem, "calibrated with another config"
    assert len(cal["pairs_list"]) == cal["pairs"]
