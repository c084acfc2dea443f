"""Client for `wasd serve`, written like OpenVLA's deploy.py clients.

    import json_numpy; json_numpy.patch()
    import requests
    action = requests.post("http://127.0.0.1:8000/act",
                           json={"image": image_uint8_hw3, "instruction": "..."}).json()

`WasdClient` wraps exactly that, plus the double-encoded form and the stats endpoint.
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

    def _payload(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str]) -> dict:
        payload: dict[str, Any] = {"image": np.ascontiguousarray(image, dtype=np.uint8), "instruction": instruction}
        if unnorm_key is not None:
            payload["unnorm_key"] = unnorm_key
        return payload

    def act(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str] = None) -> np.ndarray:
        """POST /act; returns the float64 (7,) action."""
        r = self.session.post(f"{self.url}/act", json=self._payload(image, instruction, unnorm_key), timeout=self.timeout)
        r.raise_for_status()
        return r.json()

    def act_encoded(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str] = None) -> np.ndarray:
        """POST /act in the double-encoded form {"encoded": json_numpy.dumps(payload)}."""
        body = {"encoded": json_numpy.dumps(self._payload(image, instruction, unnorm_key))}
        r = self.session.post(f"{self.url}/act", json=body, timeout=self.timeout)
        r.raise_for_status()
        return json_numpy.loads(r.json())

    def act_with_stats(self, image: np.ndarray, instruction: str, unnorm_key: Optional[str] = None) -> dict:
        """POST /act?stats=1: {"action": [...], "tokens": [...], "stats": {...}}."""
        r = self.session.post(f"{self.url}/act", params={"stats": "1"},
                              data=json_numpy.dumps(self._payload(image, instruction, unnorm_key)),
                              headers={"Content-Type": "application/json"}, timeout=self.timeout)
        r.raise_for_status()
        return json.loads(r.text)

    def health(self) -> dict:
        """GET /health."""
        r = self.session.get(f"{self.url}/health", timeout=self.timeout)
        r.raise_for_status()
        return json.loads(r.text)
