"""`wasd_eval.run --policy-server`: a running `wasd serve` as the policy writes the records the
in-process policy writes (same success, actions and tokens), with each episode its own session,
for a stateful config (KERV: action history, step cadence) whose actions depend on that."""
import os
import pathlib
import subprocess

import pytest

pytest.importorskip("wasd")
pytest.importorskip("wasd_sim.env")
pytest.importorskip("requests")

from wasd_eval import run as W  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[3]
CONFIG = ROOT / "configs" / "tiny-kerv-tree.toml"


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
        [wasd_bin(), "serve", "--config", str(CONFIG), "--host", "127.0.0.1", "--port", "0", "--workers", "2"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert "http://" in line, f"wasd serve did not start: {line!r}"
        yield "http://" + line.split("http://")[1].split()[0]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_a_policy_server_writes_the_in_process_records(tmp_path, server):
    from wasd_eval.remote import RemotePolicy

    p = RemotePolicy(server)
    assert p.has_episode_state and not p.is_lossless  # KERV: stateful, relaxed
    common = ["--suites", "libero_spatial", "--tasks", "0", "--episodes", "0-1", "--max-steps", "12",
              "--configs", str(CONFIG), "--no-progress"]
    W.main(common + ["--out", str(tmp_path / "local.jsonl")])
    W.main(common + ["--out", str(tmp_path / "remote.jsonl"), "--policy-server", server])
    local, remote = W.read_records(tmp_path / "local.jsonl"), W.read_records(tmp_path / "remote.jsonl")
    assert len(local) == len(remote) == 2
    for a, b in zip(local, remote):
        assert b["policy_server"] == server and a["policy_server"] is None
        for k in ("episode", "success", "steps", "actions_sha256", "tokens_sha256", "lossless",
                  "target_passes", "accepted_tokens", "filled_tokens"):
            assert a[k] == b[k], (k, a[k], b[k])
        assert b["error"] is None


def test_one_url_per_config_and_the_served_config_must_match(tmp_path, server):
    from wasd_eval.remote import RemotePolicy

    with pytest.raises(RuntimeError, match="not the config given"):
        RemotePolicy(server, expect_name="some other config")
    with pytest.raises(SystemExit, match="one per config"):
        W.main(["--suites", "libero_spatial", "--tasks", "0", "--episodes", "0", "--max-steps", "2",
                "--configs", str(CONFIG), str(ROOT / "configs" / "tiny-ar.toml"),
                "--out", str(tmp_path / "x.jsonl"), "--no-progress", "--policy-server", server])
