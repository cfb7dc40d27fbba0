"""Accuracy measures of the chapter (Eqs. 3.86-3.88)."""
from __future__ import annotations

import numpy as np


def load_error_percent(identified, true) -> np.ndarray:
    """||P_hat_i - P_i|| / ||P_i|| * 100 per axle (Eq. 3.86); arrays (n_t, n_axles).

    Samples where either series is NaN (axle off the span) are left out.
    """
    identified = np.asarray(identified, dtype=float)
    true = np.asarray(true, dtype=float)
    if identified.shape != true.shape:
        raise ValueError(f"load_error_percent: shapes differ, {identified.shape} and {true.shape}")
    if identified.ndim == 1:
        identified, true = identified[:, None], true[:, None]
    out = np.empty(true.shape[1])
    for i in range(true.shape[1]):
        ok = np.isfinite(identified[:, i]) & np.isfinite(true[:, i])
        out[i] = 100.0 * np.linalg.norm(identified[ok, i] - true[ok, i]) / np.linalg.norm(true[ok, i])
    return out


def weight_error_percent(estimated, true) -> np.ndarray:
    """(N_hat - N) / N * 100 for each axle and, last, for the gross weight (Eq. 3.88)."""
    estimated = np.asarray(estimated, dtype=float)
    true = np.asarray(true, dtype=float)
    if estimated.shape != true.shape:
        raise ValueError(f"weight_error_percent: {estimated.size} estimated and {true.size} true weights")
    axles = 100.0 * (estimated - true) / true
    gross = 100.0 * (estimated.sum() - true.sum()) / true.sum()
    return np.append(axles, gross)
