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
        self,
        image: npt.NDArray[np.uint8],
        instruction: str,
        step: int = 0,
        proprio: Sequence[float] | npt.NDArray[np.floating[Any]] | None = None,
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        """``proprio``: the robot state (1-D, finite, sent as float32) for a target that declares
        one (``proprio_dim``); required there, ignored by other targets. Bad input: ValueError."""
        ...
    def reset(self) -> None:
        """Starts a new episode (clears the episode state of the target (prefill reuse), verifier and drafter)."""
        ...
    @property
    def has_episode_state(self) -> bool:
        """Does the policy keep state across an episode's actions (KERV, the HeiSD hybrid
        drafter, prefill reuse)? Then ``reset()`` at every episode start, one Policy per concurrent episode."""
        ...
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
    @property
    def proprio_dim(self) -> int | None:
        """Values of the robot state the target takes (manifest ``proprio.dim``), or None."""
        ...
    @property
    def proprio_name(self) -> str | None:
        """What that state is (manifest ``proprio.name``, e.g. ``"gripper_qpos"``), or None."""
        ...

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
