"""Python bindings of wasd (crates/py)."""
from os import PathLike
from pathlib import Path
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__version__: str

class Policy:
    """A decoding policy (target, world bias, drafter, verifier) assembled from a TOML config."""

    @staticmethod
    def from_config(path: str | PathLike[str], overrides: str | None = None) -> Policy:
        """Loads a TOML config; ``overrides`` (TOML text) is merged over it first."""
        ...
    def act(
        self, image: npt.NDArray[np.uint8], instruction: str, step: int = 0
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]: ...
    def reset(self) -> None: ...
    @property
    def is_lossless(self) -> bool: ...
    @property
    def is_autoregressive(self) -> bool: ...
    @property
    def name(self) -> str: ...
    @property
    def config_path(self) -> Path: ...
    @property
    def target_dir(self) -> Path: ...
    @property
    def drafter_dir(self) -> Path | None: ...

def fused_metric_statistics(
    trajectories: Sequence[Sequence[Sequence[float]]],
    window: int = 15,
    alpha: float = 0.5,
    taus: Sequence[float] | None = None,
) -> dict[str, Any]:
    """HeiSD's hybrid boundary offline: min / 95th percentile of the mean radius and the path
    length over every full window of the trajectories (``[x, y, z]`` positions, oldest first),
    and per boundary in ``taus`` the share of windows that would select retrieval."""
    ...
