"""openpi-client (PyPI, unmodified) against `wasd serve`: the websocket policy protocol gives the
same action as `wasd act --json` for the same frame; a stateful config keeps one episode per
connection (two connections interleaved = each alone).

usage: python scripts/test_openpi_client.py WASD_BIN
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image
from openpi_client import websocket_client_policy

ROOT = Path(__file__).resolve().parents[1]
WASD = sys.argv[1]
INSTR = "pick up the alphabet soup and place it in the basket"
FRAMES = sorted((ROOT / "fixtures/observations/tiny").glob("obs_*.png"))


def serve(config):
    p = subprocess.Popen([WASD, "serve", "--config", str(ROOT / "configs" / config), "--port", "0"],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    for line in p.stdout:
        if "listening on http://" in line:
            host, port = line.split("http://")[1].split()[0].rsplit(":", 1)
            return p, host, int(port)
    raise SystemExit("wasd serve did not start")


def wasd_act(config, frame, step=0):
    out = subprocess.run([WASD, "act", "--config", str(ROOT / "configs" / config), "--image", str(frame),
                          "--instruction", INSTR, "--step", str(step), "--json"],
                         check=True, capture_output=True, text=True, cwd=ROOT).stdout
    return np.array(json.loads(out)["action"], np.float64)


def image(frame):
    return np.asarray(Image.open(frame).convert("RGB"))


def main():
    # 1. stateless config: the same action as `wasd act`, actions as [1, 7].
    p, host, port = serve("tiny-exact-tree.toml")
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host, port)
        meta = client.get_server_metadata()
        assert meta["server"] == "wasd" and meta["action_dim"] == 7, meta
        for frame in FRAMES[:3]:
            out = client.infer({"observation/image": image(frame), "prompt": INSTR})
            assert out["actions"].shape == (1, 7), out["actions"].shape
            want = wasd_act("tiny-exact-tree.toml", frame)
            assert np.array_equal(out["actions"][0], want), (out["actions"][0], want)
            assert out["server_timing"]["infer_ms"] > 0
        try:
            client.infer({"observation/image": image(FRAMES[0]), "prompt": ""})
            raise AssertionError("an empty prompt was accepted")
        except RuntimeError as e:
            assert "empty" in str(e), e
        print(f"openpi-client: {len(FRAMES[:3])} frames, actions equal to `wasd act --json`")
    finally:
        p.terminate()
        p.wait()
    # 2. stateful config (KERV): one episode per connection.
    cfg = "tiny-kerv-tree.toml"
    p, host, port = serve(cfg)
    try:
        a = websocket_client_policy.WebsocketClientPolicy(host, port)
        b = websocket_client_policy.WebsocketClientPolicy(host, port)
        ep_a, ep_b = FRAMES[:4], FRAMES[4:8]
        got_a, got_b = [], []
        for fa, fb in zip(ep_a, ep_b):
            got_a.append(a.infer({"observation/image": image(fa), "prompt": INSTR})["actions"][0])
            got_b.append(b.infer({"observation/image": image(fb), "prompt": INSTR})["actions"][0])
        alone = websocket_client_policy.WebsocketClientPolicy(host, port)
        for frames, got in ((ep_a, got_a), (ep_b, got_b)):
            first = True
            for f, g in zip(frames, got):
                obs = {"observation/image": image(f), "prompt": INSTR, "reset": first}
                first = False
                assert np.array_equal(alone.infer(obs)["actions"][0], g)
        print("openpi-client: two interleaved connections on a KERV config = each served alone")
    finally:
        p.terminate()
        p.wait()
    print("ok")


if __name__ == "__main__":
    main()
