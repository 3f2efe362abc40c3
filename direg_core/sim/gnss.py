"""Consumer-grade GNSS + heading error: a constant per-drive bias plus a Gauss-Markov walk.

A first-order Gauss-Markov process (a random walk pulled back to zero with time constant tau)
is the usual model of slowly varying GNSS error: errors a few metres large, correlated over tens
of seconds, so neighbouring scans of one drive share most of their error while two drives that
pass the same place disagree by metres and degrees.
"""

from __future__ import annotations

import numpy as np

from direg_core.sim.config import GnssConfig


def gauss_markov(t: np.ndarray, sigma: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    """Stationary first-order Gauss-Markov samples at times ``t`` (s, increasing): std ``sigma``."""
    t = np.asarray(t, float)
    out = np.empty(len(t))
    if len(t) == 0:
        return out
    noise = rng.standard_normal(len(t))
    out[0] = sigma * noise[0]
    a = np.exp(-np.diff(t) / max(tau, 1e-9))
    for k in range(1, len(t)):  # exact discretisation for any step
        out[k] = a[k - 1] * out[k - 1] + sigma * np.sqrt(1.0 - a[k - 1] ** 2) * noise[k]
    return out


def gnss_errors(t: np.ndarray, cfg: GnssConfig, rng: np.random.Generator) -> np.ndarray:
    """(N, 3) errors (dx m, dy m, dyaw rad) of the coarse base pose at times ``t`` (s)."""
    bias = rng.standard_normal(3) * np.array(
        [cfg.position_bias, cfg.position_bias, np.radians(cfg.heading_bias_deg)]
    )
    walk = np.stack(
        [
            gauss_markov(t, cfg.position_sigma, cfg.position_tau, rng),
            gauss_markov(t, cfg.position_sigma, cfg.position_tau, rng),
            gauss_markov(t, np.radians(cfg.heading_sigma_deg), cfg.heading_tau, rng),
        ],
        axis=1,
    )
    return walk + bias


def expected_error_std(cfg: GnssConfig) -> tuple[float, float]:
    """Expected per-axis position std (m) and heading std (deg) over many drives."""
    return (
        float(np.hypot(cfg.position_bias, cfg.position_sigma)),
        float(np.hypot(cfg.heading_bias_deg, cfg.heading_sigma_deg)),
    )
