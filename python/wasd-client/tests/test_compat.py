"""OpenVLA-style clients (requests + json_numpy) against a running `wasd serve`, compared with
`wasd act --json` on the same image. Loopback only."""

import json
import os
import pathlib
import subprocess

import json_numpy
import numpy as np
import numpy.testing as npt  # before json_numpy.patch() (numpy.testing calls json.loads at import)
import pytest
import requests
from PIL import Image

from wasd_client import WasdClient

ROOT = pathlib.Path(__file__).resolve().parents[3]
CONFIG = "configs/tiny-exact-tree.toml"
IMAGE = "fixtures/observations/tiny/obs_00.png"
INSTR = "pick up the alphabet soup and place it in the basket"


def wasd_bin() -> str:
    if os.environ.get("WASD_BIN"):
        return os.environ["WASD_BIN"]
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    for p in (target / "release" / "wasd", target / "debug" / "wasd"):
        if p.exists():
            return str(p)
    pytest.fail("no wasd binary: run `cargo build --release -p wasd` or set WASD_BIN")


@pytest.fixture(scope="module")
def server():
    proc = subprocess.Popen(
        [wasd_bin(), "serve", "--config", CONFIG, "--host", "127.0.0.1", "--port", "0", "--workers", "2"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "http://" in line, f"wasd serve did not start: {line!r}"
        url = "http://" + line.split("http://")[1].split()[0]
        yield url
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0, "graceful shutdown on SIGTERM exits 0"


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    return np.asarray(Image.open(ROOT / IMAGE).convert("RGB"), dtype=np.uint8)


@pytest.fixture(scope="module")
def act_reference() -> dict:
    out = subprocess.run(
        [wasd_bin(), "act", "--config", CONFIG, "--image", IMAGE, "--instruction", INSTR, "--json"],
        cwd=ROOT, check=True, capture_output=True, text=True,
    )
    return json.loads(out.stdout)


def test_openvla_style_request_matches_wasd_act(server, image, act_reference):
    # Exactly what an OpenVLA deploy.py client does.
    action = requests.post(f"{server}/act", json={"image": image, "instruction": INSTR}, timeout=30).json()
    assert isinstance(action, np.ndarray)
    assert action.dtype == np.float64 and action.shape == (7,)
    npt.assert_array_equal(action, np.array(act_reference["action"], dtype=np.float64))


def test_client_wrapper_plain_encoded_and_stats(server, image, act_reference):
    c = WasdClient(server)
    assert c.health()["status"] == "ok"
    expected = np.array(act_reference["action"], dtype=np.float64)
    npt.assert_array_equal(c.act(image, INSTR), expected)
    npt.assert_array_equal(c.act(image, INSTR, unnorm_key="libero_object"), expected)
    npt.assert_array_equal(c.act_encoded(image, INSTR), expected)
    s = c.act_with_stats(image, INSTR)
    npt.assert_array_equal(np.array(s["action"]), expected)
    assert s["tokens"] == act_reference["tokens"]
    assert s["stats"]["target_passes"] == act_reference["stats"]["target_passes"]


def test_bad_requests_get_json_errors(server, image):
    r = requests.post(f"{server}/act", json={"image": image.astype(np.float32), "instruction": INSTR}, timeout=30)
    assert r.status_code == 400 and "dtype" in r.json()["error"]
    r = requests.post(f"{server}/act", json={"image": image, "instruction": INSTR, "unnorm_key": "nope"}, timeout=30)
    assert r.status_code == 400 and "libero_object" in r.json()["error"]
    r = requests.post(f"{server}/act", data=b"{not json", timeout=30)
    assert r.status_code == 400 and "error" in json.loads(r.text)
    # Still serving.
    assert requests.get(f"{server}/health", timeout=30).status_code == 200


OPEN = [0.039, -0.039]  # fixtures/tiny-proprio/reference.json: states.open


def test_a_target_without_proprio_ignores_it(server, image, act_reference):
    c = WasdClient(server)
    assert c.health()["proprio"] is None
    expected = np.array(act_reference["action"], dtype=np.float64)
    npt.assert_array_equal(c.act(image, INSTR, proprio=OPEN), expected)
    with pytest.raises(ValueError, match="1-D"):
        c.act(image, INSTR, proprio=[[0.0, 0.0]])


@pytest.fixture(scope="module")
def proprio_config(tmp_path_factory) -> pathlib.Path:
    cfg = tmp_path_factory.mktemp("proprio") / "proprio.toml"
    cfg.write_text(f'name = "proprio AR"\n[target]\ndir = "{ROOT / "fixtures" / "tiny-proprio"}"\n')
    return cfg


@pytest.fixture(scope="module")
def proprio_server(proprio_config):
    proc = subprocess.Popen(
        [wasd_bin(), "serve", "--config", str(proprio_config), "--host", "127.0.0.1", "--port", "0"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "http://" in line, f"wasd serve did not start: {line!r}"
        yield "http://" + line.split("http://")[1].split()[0]
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0


def test_proprio_kwarg_reaches_a_proprio_target(proprio_server, proprio_config, image):
    out = subprocess.run(
        [wasd_bin(), "act", "--config", str(proprio_config), "--image", IMAGE, "--instruction", INSTR,
         "--proprio", ",".join(map(str, OPEN)), "--json"],
        cwd=ROOT, check=True, capture_output=True, text=True,
    )
    ref = json.loads(out.stdout)
    expected = np.array(ref["action"], dtype=np.float64)
    c = WasdClient(proprio_server)
    assert c.health()["proprio"] == {"dim": 2, "name": "gripper_qpos"}
    npt.assert_array_equal(c.act(image, INSTR, proprio=OPEN), expected)
    npt.assert_array_equal(c.act(image, INSTR, proprio=np.array(OPEN, np.float32)), expected)
    npt.assert_array_equal(c.act_encoded(image, INSTR, proprio=OPEN), expected)
    assert c.act_with_stats(image, INSTR, proprio=OPEN)["tokens"] == ref["tokens"]
    # An OpenVLA-style client sending the state as an ndarray (json_numpy encodes it).
    action = requests.post(f"{proprio_server}/act",
                           json={"image": image, "instruction": INSTR, "proprio": np.array(OPEN)}, timeout=30).json()
    npt.assert_array_equal(action, expected)
    # Without it, or with the wrong length: 400 naming what the model needs.
    for kw in ({}, {"proprio": [0.01]}):
        with pytest.raises(requests.HTTPError) as e:
            c.act(image, INSTR, **kw)
        assert e.value.response.status_code == 400
        assert "needs proprio gripper_qpos [2]" in e.value.response.json()["error"]
    with pytest.raises(ValueError, match="finite"):
        c.act(image, INSTR, proprio=[float("nan"), 0.0])
