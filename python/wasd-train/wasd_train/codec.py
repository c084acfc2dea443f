"""OpenVLA action codec (``openvla_bins``), numpy only.

Upstream (OpenVLA ``ActionTokenizer``): ``bins = linspace(-1, 1, 256)``,
``token = vocab_base - digitize(clip(a, -1, 1), bins)`` and decode
``a = bin_centers[clip(vocab_base - token - 1, 0, 254)]``. With ``vocab_base = 512`` the action
tokens are ids 256..511 (511 = most negative, 256 = +1.0).
"""

from __future__ import annotations

import numpy as np

N_BINS = 256


def bins() -> np.ndarray:
    return np.linspace(-1.0, 1.0, N_BINS)


def bin_centers() -> np.ndarray:
    b = bins()
    return (b[:-1] + b[1:]) / 2.0


def encode(actions: np.ndarray, vocab_base: int) -> np.ndarray:
    """Normalized actions in [-1, 1] -> token ids (int64)."""
    a = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
    return (vocab_base - np.digitize(a, bins())).astype(np.int64)


def decode(tokens: np.ndarray, vocab_base: int) -> np.ndarray:
    """Token ids -> normalized actions (float64, bin centers; out-of-range ids are clamped)."""
    d = vocab_base - np.asarray(tokens, dtype=np.int64)
    return bin_centers()[np.clip(d - 1, 0, N_BINS - 2)]


def unnormalize(a_norm: np.ndarray, q01, q99, mask) -> np.ndarray:
    q01 = np.asarray(q01, dtype=np.float64)
    q99 = np.asarray(q99, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    return np.where(mask, 0.5 * (a_norm + 1.0) * (q99 - q01) + q01, a_norm)
