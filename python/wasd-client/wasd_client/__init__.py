"""Client for `wasd serve`, written like OpenVLA's deploy.py clients.

    import json_numpy; json_numpy.patch()
    import requests
    action = requests.post("http://127.0.0.1:8000/act",
                           json={"image": image_uint8_hw3, "instruction": "..."}).json()

`WasdClient` wraps exactly that, plus the double-encoded form and the stats endpoint. For a
target that declares a robot state (``proprio`` in its manifest; ``health()["proprio"]`` says
which), every call takes ``proprio=`` (e.g. robosuite's ``obs["robot0_gripper_qpos"]``), sent as
the request's ``"proprio"`` list of numbers; other targets ignore it.
"""

from __future__ import annotations

import json
from typing import Any, Optional

import json_numpy
import numpy as np
import requests

json_numpy.patch()  # as deploy.py's clients do: requests' json= and .json() handle ndarrays

__all__ = ["WasdClient"]


class WasdClient:
    """A `wasd serve` (or OpenVLA deploy.py) endpoint."""

    def __init__(self, url: str = "http://127.0.0.1:8000", timeout: float = 30.0):
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.session = requests.Session()

    def _payload(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str],
                 proprio: Any = None) -> dict:
        payload: dict[str, Any] = {"image": np.ascontiguousarray(image, dtype=np.uint8), "instruction": instruction}
        if unnorm_key is not None:
            payload["unnorm_key"] = unnorm_key
        if proprio is not None:
            state = np.asarray(proprio, dtype=np.float64)
            if state.ndim != 1:
                raise ValueError(f"proprio must be a 1-D sequence of numbers, got shape {state.shape}")
            if not np.all(np.isfinite(state)):
                raise ValueError(f"proprio must be finite, got {state.tolist()}")
            payload["proprio"] = [float(x) for x in state]  # a plain JSON list
        return payload

    def act(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str] = None,
            proprio: Any = None) -> np.ndarray:
        """POST /act; returns the float64 (7,) action. ``proprio``: the robot state (1-D numbers)
        for a target that takes one; ``None`` sends none (the OpenVLA request, unchanged)."""
        r = self.session.post(f"{self.url}/act", json=self._payload(image, instruction, unnorm_key, proprio),
                              timeout=self.timeout)
        r.raise_for_status()
        return r.json()

    def act_encoded(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str] = None,
                    proprio: Any = None) -> np.ndarray:
        """POST /act in the double-encoded form {"encoded": json_numpy.dumps(payload)}."""
        body = {"encoded": json_numpy.dumps(self._payload(image, instruction, unnorm_key, proprio))}
        r = self.session.post(f"{self.url}/act", json=body, timeout=self.timeout)
        r.raise_for_status()
        return json_numpy.loads(r.json())

    def act_with_stats(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str] = None,
                       proprio: Any = None) -> dict:
        """POST /act?stats=1: {"action": [...], "tokens": [...], "stats": {...}}."""
        r = self.session.post(f"{self.url}/act", params={"stats": "1"},
                              data=json_numpy.dumps(self._payload(image, instruction, unnorm_key, proprio)),
                              headers={"Content-Type": "application/json"}, timeout=self.timeout)
        r.raise_for_status()
        return json.loads(r.text)

    def health(self) -> dict:
        """GET /health."""
        r = self.session.get(f"{self.url}/health", timeout=self.timeout)
        r.raise_for_status()
        return json.loads(r.text)
