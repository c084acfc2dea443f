"""``wasd_eval.run --ray``: the grid on a Ray cluster the test starts (two raylets on this machine,
one CPU each) gives the records of the local path, and a worker killed mid-episode costs no
record and duplicates none (needs ray, wasd-sim and the `wasd` module; ~2-5 min on 2 shared cores)."""
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason="ray is not installed (pip install -e 'python/wasd-eval[ray]')")
pytest.importorskip("wasd", reason="the wasd module (crates/py) is not installed")
pytest.importorskip("wasd_sim.env", reason="wasd-sim (the LIBERO envs) is not installed")

from wasd_eval import ray_runner as RR  # noqa: E402
from wasd_eval import run as W  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
CONFIGS = [str(ROOT / "configs" / "tiny-ar.toml"), str(ROOT / "configs" / "tiny-exact-tree.toml")]
GRID = ["--suites", "libero_spatial", "--tasks", "0", "--episodes", "0-1", "--max-steps", "20",
        "--configs", *CONFIGS, "--no-progress"]
COMPARED = ("success", "steps", "error", "actions_sha256", "tokens_sha256", "min_finger_object_m")


@pytest.fixture(scope="module")
def local_records(tmp_path_factory):
    """The local path's records of GRID, by key."""
    out = tmp_path_factory.mktemp("local") / "local.jsonl"
    W.main(GRID + ["--out", str(out)])
    recs = W.read_records(out)
    assert len(recs) == 4
    return {W.episode_key(r): r for r in recs}


def _kill_first_held_worker(hold: Path, killed: list, timeout_s: float = 300.0, glob: str = "*.pid"):
    """Waits for the first worker parked by the test hook at step 2, SIGKILLs it (or with
    ``glob="*.service"`` the policy service) by its pid, then lets every worker go on."""
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            markers = sorted(hold.glob(glob))
            if markers:
                pid = int(markers[0].read_text())
                os.kill(pid, signal.SIGKILL)
                killed.append((pid, markers[0].name.split(".", 1)[1].removesuffix(".pid")))
                return
            time.sleep(0.1)
    finally:
        (hold / "release").touch()


def test_two_nodes_same_records_as_local_and_a_killed_worker_loses_nothing(local_records, tmp_path, monkeypatch):
    from ray.cluster_utils import Cluster

    hold = tmp_path / "hold"
    hold.mkdir()
    monkeypatch.setenv(RR.TEST_HOLD_ENV, str(hold))
    monkeypatch.setenv("RAY_worker_niceness", "0")  # as for --ray's own instance (shared machines)
    small = {"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024}
    cluster = Cluster(initialize_head=True, head_node_args={**small, "include_dashboard": False})
    try:
        cluster.add_node(**small)
        cluster.wait_for_nodes()
        out = tmp_path / "ray.jsonl"
        killed: list = []
        killer = threading.Thread(target=_kill_first_held_worker, args=(hold, killed), daemon=True)
        killer.start()
        W.main(GRID + ["--out", str(out), "--ray", cluster.address, "--ray-max-retries", "2"])
        killer.join(timeout=10)
    finally:
        cluster.shutdown()
    assert len(killed) == 1, "no worker reached the test hook"
    (killed_pid, killed_tag), = killed

    lines = [x for x in out.read_text().splitlines() if x.strip()]
    recs = W.read_records(out)
    keys = [W.episode_key(r) for r in recs]
    assert len(lines) == len(recs) == 4 and len(set(keys)) == 4  # none lost, none twice
    assert set(keys) == set(local_records)
    for r in recs:
        ref = local_records[W.episode_key(r)]
        assert {k: r[k] for k in COMPARED} == {k: ref[k] for k in COMPARED}, W.episode_key(r)
        assert r["runner"] == "ray" and r["worker_pid"] != killed_pid
    # the killed episode was rerun by another worker process, and both nodes ran episodes
    tags = {f"{r['suite']}-t{r['task']}-e{r['episode']}-{r['config']}": r for r in recs}
    assert tags[killed_tag]["worker_pid"] != killed_pid
    assert len({r["ray_node"] for r in recs}) == 2

    # a rerun finds everything there and changes nothing (it does not even connect to Ray)
    before = out.read_bytes()
    W.main(GRID + ["--out", str(out), "--ray", "127.0.0.1:1"])
    assert out.read_bytes() == before


def test_own_local_ray_instance_with_a_policy_service_resumes_a_local_file(local_records, tmp_path):
    """``--ray`` without an address starts (and stops) a Ray instance of its own; with
    ``--ray-policy-service`` the simulator workers act through one policy actor; a file the local
    path started is completed with the records it lacks, the same as the local path's."""
    out = tmp_path / "mixed.jsonl"
    first = [r for k, r in sorted(local_records.items()) if k[2] == 0]  # episode 0, local path
    out.write_text("".join(json.dumps(r) + "\n" for r in first))
    W.main(GRID + ["--out", str(out), "--ray", "--ray-num-cpus", "2", "--ray-policy-service",
                   "--ray-service-cpus", "0"])
    assert not ray.is_initialized()
    os.environ.pop("RAY_worker_niceness", None)  # set by --ray for its own instance
    recs = W.read_records(out)
    assert sorted(W.episode_key(r) for r in recs) == sorted(local_records)
    assert [r.get("runner") for r in recs] == [None, None, "ray", "ray"]
    assert [r.get("policy_service") for r in recs] == [None, None, True, True]
    for r in recs:
        ref = local_records[W.episode_key(r)]
        assert {k: r[k] for k in COMPARED} == {k: ref[k] for k in COMPARED}


def test_own_instance_even_when_a_cluster_runs_on_the_machine(local_records, tmp_path):
    """A Ray cluster already running here (its head writes the address file that a bare
    ``ray.init()`` joins, refusing ``num_cpus``) does not capture ``--ray`` without an address:
    it runs the missing record on an instance of its own; ``--ray auto`` is how to use the cluster."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, connect=False,
                      head_node_args={"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024,
                                      "include_dashboard": False})
    try:
        out = tmp_path / "own.jsonl"
        have = [r for k, r in sorted(local_records.items())][:3]
        out.write_text("".join(json.dumps(r) + "\n" for r in have))
        W.main(GRID + ["--out", str(out), "--ray", "--ray-num-cpus", "1"])
        os.environ.pop("RAY_worker_niceness", None)  # set by --ray for its own instance
        recs = W.read_records(out)
        assert sorted(W.episode_key(r) for r in recs) == sorted(local_records)
        new = recs[-1]
        assert new.get("runner") == "ray"
        ref = local_records[W.episode_key(new)]
        assert {k: new[k] for k in COMPARED} == {k: ref[k] for k in COMPARED}
        assert new["ray_node"] != cluster.head_node.node_id  # not the cluster's node
    finally:
        cluster.shutdown()


def test_a_record_from_other_models_is_refused():
    """The driver's check of a worker's record: the key and the config (paths, model hashes)."""
    from wasd_eval.configs import load_config

    info = load_config(CONFIGS[0])
    want = info.as_record()
    rec = {"suite": "libero_spatial", "task": 0, "episode": 1, "max_steps": 20, **want}
    key = ("libero_spatial", 0, 1, info.id, 20)
    assert RR._check_record(rec, key, want) is None
    assert "returned the record of" in RR._check_record(rec, key[:2] + (2,) + key[3:], want)
    other = {**rec, "model_hashes": {**want["model_hashes"], "target": "0" * 64}}
    assert "same configs and models" in RR._check_record(other, key, want)


def test_a_killed_policy_service_is_restarted_and_its_episodes_rerun(local_records, tmp_path, monkeypatch):
    """The policy service SIGKILLed (by its pid) while an episode acts through it: Ray restarts it,
    the episodes that lost it are rerun, and none is recorded with an error."""
    hold = tmp_path / "hold"
    hold.mkdir()
    monkeypatch.setenv(RR.TEST_HOLD_ENV, str(hold))
    out = tmp_path / "svc.jsonl"
    killed: list = []
    killer = threading.Thread(target=_kill_first_held_worker, args=(hold, killed),
                              kwargs={"glob": "*.service"}, daemon=True)
    killer.start()
    grid = GRID[:5] + ["0", *GRID[6:]]  # episode 0, both configs
    W.main(grid + ["--out", str(out), "--ray", "--ray-num-cpus", "2", "--ray-policy-service",
                   "--ray-service-cpus", "0"])
    killer.join(timeout=10)
    os.environ.pop("RAY_worker_niceness", None)
    assert len(killed) == 1, "no episode reached the test hook"
    recs = W.read_records(out)
    assert sorted(W.episode_key(r) for r in recs) == sorted(k for k in local_records if k[2] == 0)
    for r in recs:
        ref = local_records[W.episode_key(r)]
        assert {k: r[k] for k in COMPARED} == {k: ref[k] for k in COMPARED}
    # at least one record was made through the restarted service: its pid is not the killed one
    assert sorted(hold.glob("*.service")) and any(int(p.read_text()) != killed[0][0] for p in hold.glob("*.service"))
