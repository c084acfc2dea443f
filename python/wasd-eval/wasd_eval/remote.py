"""A running `wasd serve` instance as the evaluator's policy (``--policy-server URL``).

``RemotePolicy`` has the methods and properties of ``wasd.Policy`` that ``run_episode`` uses
(``act``, ``reset``, ``is_lossless``, ``has_episode_state``, ``proprio_dim``), and sends each step
to the server's OpenVLA-style ``POST /act?stats=1`` with the wasd session fields: every episode is
its own session (a fresh id at ``reset()``, ``"reset": true`` on its first request, the
episode's step on every request), so stateful configs (KERV, the HeiSD hybrid drafter, prefill
reuse) keep each episode's state apart on the server however many simulator workers share it.
The image travels as a json-numpy array (``{"__numpy__": base64, "dtype", "shape"}``), the
form OpenVLA's clients send; only ``requests`` is needed.

The server must serve the same config the evaluator was given (its ``/health`` label is checked
against the config's name), and its records are the same as the in-process path's: same
actions, tokens and success (``tests/test_remote.py``).
"""

from __future__ import annotations

import base64
import json
import os
import uuid

import numpy as np

__all__ = ["RemotePolicy", "numpy_json"]


def numpy_json(a: np.ndarray) -> dict:
    """``a`` in json-numpy's encoding (C-order bytes, numpy dtype descr, shape)."""
    a = np.ascontiguousarray(a)
    return {"__numpy__": base64.b64encode(a.tobytes()).decode("ascii"), "dtype": a.dtype.str,
            "shape": list(a.shape)}


class RemotePolicy:
    """``wasd.Policy``'s evaluator-facing surface over a ``wasd serve`` URL."""

    def __init__(self, url: str, expect_name: str | None = None, timeout: float = 120.0):
        import requests

        self.url = url.rstrip("/")
        self.timeout = timeout
        self.http = requests.Session()
        health = self._get("/health")
        if health.get("status") != "ok":
            raise RuntimeError(f"{self.url}/health: status {health.get('status')!r}")
        self.name = health.get("config")
        if expect_name is not None and self.name != expect_name:
            raise RuntimeError(f"{self.url} serves `{self.name}`, not the config given (`{expect_name}`)")
        if "lossless" not in health:
            raise RuntimeError(f"{self.url}/health has no `lossless` (a wasd serve older than the evaluator)")
        self.is_lossless = bool(health["lossless"])
        self.has_episode_state = bool(health.get("stateful"))
        proprio = health.get("proprio") or {}
        self.proprio_dim = proprio.get("dim")
        self.proprio_name = proprio.get("name")
        self._session: str | None = None
        self._fresh = False

    def _get(self, path: str) -> dict:
        r = self.http.get(self.url + path, timeout=self.timeout)
        r.raise_for_status()
        return r.json()

    def reset(self) -> None:
        """Starts a new episode: a new session id (the previous session is ended)."""
        self.end()
        self._session = f"eval-{os.getpid()}-{uuid.uuid4().hex[:16]}"
        self._fresh = True

    def end(self) -> None:
        """Ends the current session on the server, if any (best effort: it expires anyway)."""
        if self._session is None:
            return
        try:
            self.http.post(self.url + "/session/end", data=json.dumps({"session": self._session}),
                           headers={"Content-Type": "application/json"}, timeout=self.timeout)
        except Exception:  # noqa: BLE001 - the server drops idle sessions itself
            pass
        self._session = None

    def act(self, image, instruction: str, step: int = 0, proprio=None):
        """One action: ``(float64 action, stats)`` with the in-process binding's stats keys that
        the evaluator reads (``tokens``, ``accepted_tokens`` and ``time_us`` included)."""
        if self._session is None:
            self.reset()
        body = {"image": numpy_json(np.asarray(image, dtype=np.uint8)), "instruction": instruction,
                "session": self._session, "step": int(step)}
        if self._fresh:
            body["reset"] = True
        if proprio is not None:
            body["proprio"] = [float(x) for x in np.asarray(proprio, dtype=np.float64).ravel()]
        r = self.http.post(self.url + "/act", params={"stats": "1"}, data=json.dumps(body),
                           headers={"Content-Type": "application/json"}, timeout=self.timeout)
        if r.status_code != 200:
            try:
                msg = r.json().get("error", r.text)
            except ValueError:
                msg = r.text
            raise RuntimeError(f"{self.url}/act answered {r.status_code}: {msg}")
        self._fresh = False
        out = r.json()
        stats = dict(out["stats"])
        stats["tokens"] = out["tokens"]
        stats["accepted_tokens"] = int(sum(stats.get("accepted_per_round") or ()))
        stats["lossless"] = self.is_lossless
        return np.asarray(out["action"], dtype=np.float64), stats


def policy_servers(urls, infos) -> dict:
    """``--policy-server URL [URL ...]`` (one per ``--configs`` entry, in order) as
    ``{config id: URL}``; ``{}`` without the option."""
    if not urls:
        return {}
    if len(urls) != len(infos):
        raise SystemExit(f"--policy-server: {len(urls)} URL(s) for {len(infos)} config(s); give one per config, "
                         "in --configs order (each server serves that config)")
    return {i.id: u for i, u in zip(infos, urls)}
