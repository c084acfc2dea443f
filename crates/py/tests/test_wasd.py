"""The `wasd` Python module against the `wasd` CLI on the bundled tiny fixture model."""
import json
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
CONFIGS = ["tiny-ar", "tiny-exact-tree"]
OBS = ROOT / "fixtures" / "observations" / "tiny"
INSTR = "pick up the alphabet soup and place it in the basket"


def load_png(path):
    import zlib
    import struct

    # Minimal PNG reader (8-bit RGB / RGBA, no interlace) so the tests need numpy only.
    data = Path(path).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, hdr = 8, b"", None
    while pos < len(data):
        n, = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            hdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
    w, h, depth, ctype, _, _, interlace = hdr
    assert depth == 8 and interlace == 0 and ctype in (2, 6), hdr
    ch = 3 if ctype == 2 else 4
    raw = zlib.decompress(idat)
    stride = w * ch
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        f = raw[y * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int32)
        cur = np.zeros(stride, np.int32)
        for x in range(stride):
            a = cur[x - ch] if x >= ch else 0
            b = prev[x]
            c = prev[x - ch] if x >= ch else 0
            if f == 0:
                p = 0
            elif f == 1:
                p = a
            elif f == 2:
                p = b
            elif f == 3:
                p = (a + b) // 2
            else:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            cur[x] = (line[x] + p) & 0xFF
        out[y] = cur
        prev = cur
    return np.ascontiguousarray(out.reshape(h, w, ch)[:, :, :3])


@pytest.fixture(scope="module")
def image():
    return load_png(OBS / "obs_00.png")


@pytest.fixture(scope="module")
def policies(wheel):
    import wasd

    return {c: wasd.Policy.from_config(str(ROOT / "configs" / f"{c}.toml")) for c in CONFIGS}


@pytest.mark.parametrize("config", CONFIGS)
def test_action_equals_cli(config, policies, image, wasd_cli):
    p = policies[config]
    p.reset()
    action, stats = p.act(image, INSTR, step=0)
    assert isinstance(action, np.ndarray) and action.dtype == np.float32 and action.shape == (7,)
    out = subprocess.run(
        [str(wasd_cli), "act", "--json", "--config", str(ROOT / "configs" / f"{config}.toml"),
         "--image", str(OBS / "obs_00.png"), "--instruction", INSTR],
        check=True, capture_output=True, text=True, cwd=ROOT,
    )
    ref = json.loads(out.stdout)
    np.testing.assert_array_equal(action, np.asarray(ref["action"], dtype=np.float32))
    assert stats["tokens"] == ref["tokens"]
    assert p.is_lossless is True and ref["lossless"] is True
    for k in ("target_passes", "drafter_calls", "rounds", "accepted_per_round", "mean_accepted_length"):
        assert stats[k] == ref["stats"][k], k
    assert set(stats["time_us"]) >= {"vision", "prefill", "score", "total"}
    assert stats["time_us"]["total"] > 0


def test_stats_shape(policies, image):
    ar, spec = policies["tiny-ar"], policies["tiny-exact-tree"]
    a1, s1 = ar.act(image, INSTR)
    a2, s2 = spec.act(image, INSTR)
    assert ar.is_autoregressive and not spec.is_autoregressive
    assert s1["mean_accepted_length"] == 1.0 and s1["drafter_calls"] == 0
    assert s2["drafter_calls"] >= 1 and s2["mean_accepted_length"] >= 1.0
    assert len(s2["sources"]) == 7 and len(s2["tokens"]) == 7
    np.testing.assert_array_equal(a1, a2)  # exact verification is lossless
    assert "WA" in ar.name and Path(ar.config_path).name == "tiny-ar.toml"


def test_any_image_size_and_strides(policies, image):
    p = policies["tiny-exact-tree"]
    big = np.ascontiguousarray(np.kron(image, np.ones((4, 4, 1), np.uint8)))  # 256x256
    a, _ = p.act(big, INSTR)
    assert np.all(np.isfinite(a))
    flipped = image[::-1, ::-1]  # a non-contiguous view is copied in logical order
    a1, _ = p.act(flipped, INSTR)
    a2, _ = p.act(np.ascontiguousarray(flipped), INSTR)
    np.testing.assert_array_equal(a1, a2)


@pytest.mark.parametrize(
    "bad",
    [
        np.zeros((64, 64, 3), np.float32),
        np.zeros((64, 64), np.uint8),
        np.zeros((64, 64, 4), np.uint8),
        np.zeros((0, 64, 3), np.uint8),
        [[[0, 0, 0]]],
        "not an image",
    ],
    ids=["float32", "2d", "rgba", "empty", "list", "str"],
)
def test_bad_image_raises_value_error(policies, bad):
    with pytest.raises(ValueError, match="uint8"):
        policies["tiny-ar"].act(bad, INSTR)


def test_bad_step_and_config(policies, image, tmp_path):
    import wasd

    with pytest.raises(ValueError, match="step"):
        policies["tiny-ar"].act(image, INSTR, step=-1)
    with pytest.raises(TypeError):
        policies["tiny-ar"].act(image, 3)
    with pytest.raises(FileNotFoundError):
        wasd.Policy.from_config(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text('[target]\ndir = "nowhere"\n')
    with pytest.raises(RuntimeError, match="nowhere"):
        wasd.Policy.from_config(str(bad))
    typo = tmp_path / "typo.toml"
    typo.write_text('[target]\ndir = "x"\n[verifer]\nkind = "exact"\n')
    with pytest.raises(RuntimeError, match="verifer"):
        wasd.Policy.from_config(str(typo))


def test_overrides_derive_a_variant_of_a_config(wheel, image):
    """`overrides` (TOML merged over the file) turns HeiSD's verify-skip off without a new
    file; retrieval rounds report their similarity; a bad override names itself."""
    import wasd

    cfg = str(ROOT / "configs" / "tiny-heisd.toml")
    p = wasd.Policy.from_config(cfg, overrides="[verifier.heisd.skip]\nenabled = false")
    _, st = p.act(image, INSTR)
    assert st["skipped_rounds"] == 0 and st["target_passes"] == 1 + st["rounds"]
    assert len(st["similarity_per_round"]) == st["rounds"]
    assert all(isinstance(x, float) and -1.0001 <= x <= 1.0001 for x in st["similarity_per_round"])
    # Always skip (threshold below any cosine): one prefill pass, the rest from the store.
    p = wasd.Policy.from_config(cfg, overrides="[verifier.heisd.skip]\nthreshold = -2.0\nmin_threshold = -2.0")
    _, st = p.act(image, INSTR)
    assert st["skipped_rounds"] == 1 and st["target_passes"] == 1, st
    with pytest.raises(RuntimeError, match="overrides"):
        wasd.Policy.from_config(cfg, overrides="[verifier")
    with pytest.raises(RuntimeError, match="thresholdd"):
        wasd.Policy.from_config(cfg, overrides="[verifier.heisd.skip]\nthresholdd = 1")


def test_concurrent_act_on_two_policies(policies, image):
    """Two threads decoding on two policies finish and give the serial results."""
    ref = {c: policies[c].act(image, INSTR)[0] for c in CONFIGS}
    res, errs = {}, []

    def work(c):
        try:
            for _ in range(10):
                a, _ = policies[c].act(image, INSTR)
                np.testing.assert_array_equal(a, ref[c])
            res[c] = True
        except Exception as e:  # pragma: no cover - reported below
            errs.append(e)

    ts = [threading.Thread(target=work, args=(c,)) for c in CONFIGS]
    for t in ts:
        t.start()
    for t in ts:
        t.join(timeout=120)
    assert not errs and res == {c: True for c in CONFIGS}


def runs_while(call, max_calls=50):
    """Work another thread gets done while `call` runs, with forced GIL switching disabled
    (switch interval 30 s): non-zero only if `call` releases the GIL."""
    import sys

    go = threading.Event()
    count = [0]

    def other():
        go.wait()
        for _ in range(1000):
            count[0] += 1

    t = threading.Thread(target=other)
    old = sys.getswitchinterval()
    t.start()
    sys.setswitchinterval(30.0)
    try:
        go.set()
        n = 0
        while n < max_calls and count[0] == 0:
            call()
            n += 1
        seen = count[0]
    finally:
        sys.setswitchinterval(old)
    t.join()
    return seen


def test_gil_released_during_act(policies, image):
    p = policies["tiny-exact-tree"]
    # control: a C call that keeps the GIL lets the other thread do nothing
    assert runs_while(lambda: sum(range(300_000))) == 0
    assert runs_while(lambda: p.act(image, INSTR)) == 1000


OPEN, CLOSED = [0.039, -0.039], [0.0005, -0.0005]  # fixtures/tiny-proprio/reference.json: states
PROPRIO_TOKENS = [456, 420, 325, 335, 469, 352, 511]  # its ar_tokens (both states)


@pytest.fixture(scope="module")
def proprio_policy(wheel, tmp_path_factory):
    """AR on fixtures/tiny-proprio (a target whose vision encoder takes gripper_qpos [2])."""
    import wasd

    cfg = tmp_path_factory.mktemp("proprio") / "proprio.toml"
    cfg.write_text(f'[target]\ndir = "{ROOT / "fixtures" / "tiny-proprio"}"\n')
    return wasd.Policy.from_config(str(cfg)), cfg


def test_proprio_reaches_a_target_that_declares_it(proprio_policy, image, wasd_cli):
    p, cfg = proprio_policy
    assert p.proprio_dim == 2 and p.proprio_name == "gripper_qpos"
    acts = {}
    for name, state in (("open", OPEN), ("closed", CLOSED)):
        for form in (state, tuple(state), np.array(state, np.float32), np.array(state, np.float64)):
            a, st = p.act(image, INSTR, step=0, proprio=form)
            assert st["tokens"] == PROPRIO_TOKENS
            acts.setdefault(name, a)
            np.testing.assert_array_equal(a, acts[name])  # every form, the same float32 state
    out = subprocess.run(
        [str(wasd_cli), "act", "--json", "--config", str(cfg), "--image", str(OBS / "obs_00.png"),
         "--instruction", INSTR, "--proprio", ",".join(map(str, OPEN))],
        check=True, capture_output=True, text=True, cwd=ROOT,
    )
    np.testing.assert_array_equal(acts["open"], np.asarray(json.loads(out.stdout)["action"], np.float32))


@pytest.mark.parametrize("bad, match", [
    (None, "needs proprio gripper_qpos \\[2\\], got none"),
    ([], "got none"),
    ([0.01], "got 1 values"),
    ([0.01, 0.0, 0.2], "got 3 values"),
    ([float("nan"), 0.0], "finite"),
    ([0.0, float("inf")], "finite"),
    ([1e300, 0.0], "finite"),
    ([[0.01, -0.01]], "1-D"),
    (0.01, "1-D"),
    ("0.01,0.02", "1-D sequence"),
    (["a", "b"], "1-D sequence"),
])
def test_a_bad_proprio_is_a_value_error(proprio_policy, image, bad, match):
    p, _ = proprio_policy
    with pytest.raises(ValueError, match=match):
        p.act(image, INSTR, proprio=bad)
    p.act(image, INSTR, proprio=OPEN)  # still usable


def test_targets_without_proprio_ignore_it(policies, image):
    for p in policies.values():
        assert p.proprio_dim is None and p.proprio_name is None
        a, s = p.act(image, INSTR)
        b, t = p.act(image, INSTR, proprio=OPEN)
        np.testing.assert_array_equal(a, b)
        assert s["tokens"] == t["tokens"]
    with pytest.raises(ValueError, match="finite"):  # malformed is malformed, whatever the target
        policies["tiny-ar"].act(image, INSTR, proprio=[float("nan"), 0.0])


def test_too_long_an_instruction_is_a_value_error(policies, image):
    """An instruction longer than the model's 256 positions allow (1 MB and 1 KB) raises
    ValueError before it is tokenized or anything sized by it is allocated (a loose time bound,
    no speed claim); the policy keeps working."""
    p = policies["tiny-ar"]
    for n in (1 << 20, 1 << 10):
        t = time.monotonic()
        with pytest.raises(ValueError, match="256 positions"):
            p.act(image, ("pick up the soup " * (n // 17 + 1))[:n])
        assert time.monotonic() - t < 2.0
    action, _ = p.act(image, INSTR)
    assert action.shape == (7,)


def test_episode_state_is_reported(policies, wheel):
    import wasd

    assert not policies["tiny-exact-tree"].has_episode_state
    kerv = wasd.Policy.from_config(str(ROOT / "configs" / "tiny-kerv-tree.toml"))
    assert kerv.has_episode_state
