"""Measured coverage of an estimate's uncertainty bands against a reference.

A band ``q ± z σ`` with ``z = 1.96`` claims to hold the truth 95 % of the time.  Its
coverage is the share of reference samples where it does, per coordinate and per group of
coordinates (pelvis, hip, knee, ankle).  A coverage well below 95 % means the bands are
overconfident (the covariance misses an error source, e.g. the calibration's); above it,
they are too wide.
"""

from __future__ import annotations

import math

import numpy as np

from gaitsam.conventions import COORDINATE_NAMES, N_DOF

NOMINAL = 0.95
Z_95 = 1.959963984540054
"""The two-sided standard normal quantile of 95 %."""

DOF_GROUPS: dict[str, tuple[str, ...]] = {
    "pelvis": tuple(n for n in COORDINATE_NAMES if n.startswith("pelvis_")),
    "hip": tuple(n for n in COORDINATE_NAMES if n.startswith("hip_")),
    "knee": tuple(n for n in COORDINATE_NAMES if n.startswith("knee_")),
    "ankle": tuple(n for n in COORDINATE_NAMES if n.startswith(("ankle_", "subtalar_"))),
}
"""The coordinate groups the coverage targets are stated for."""


def band_coverage(
    t_est: np.ndarray,
    q_est: np.ndarray,
    q_std: np.ndarray,
    t_ref: np.ndarray,
    q_ref: np.ndarray,
    *,
    skip_s: float = 0.0,
    z: float = Z_95,
) -> dict:
    """Share of reference samples inside ``q_est ± z·q_std``, per DoF and per group.

    The estimate and its standard deviation are interpolated linearly onto the
    reference times inside the common span (first ``skip_s`` seconds dropped); samples
    whose σ is not finite are left out.

    Returns
    -------
    dict
        ``per_dof[name]`` (fraction), ``groups[group]`` (mean over the group's DoFs),
        ``overall`` (mean over the 18), ``nominal`` (the band's claim, 0.95 for z = 1.96),
        ``median_std`` per DoF (rad or m) and ``samples``.
    """
    t_est = np.asarray(t_est, dtype=float)
    q_est, q_std = np.asarray(q_est, dtype=float), np.asarray(q_std, dtype=float)
    t_ref, q_ref = np.asarray(t_ref, dtype=float), np.asarray(q_ref, dtype=float)
    if q_est.shape != (t_est.size, N_DOF) or q_std.shape != q_est.shape:
        raise ValueError(f"q_est {q_est.shape} and q_std {q_std.shape} must both be ({t_est.size}, {N_DOF})")
    t0, t1 = max(t_est[0], t_ref[0]) + skip_s, min(t_est[-1], t_ref[-1])
    keep = (t_ref >= t0) & (t_ref <= t1)
    if keep.sum() < 2:
        raise ValueError("the estimate and the reference share fewer than 2 samples")
    tc = t_ref[keep]
    q_i = np.column_stack([np.interp(tc, t_est, q_est[:, j]) for j in range(N_DOF)])
    s_i = np.column_stack([np.interp(tc, t_est, q_std[:, j]) for j in range(N_DOF)])
    err = np.abs(q_i - q_ref[keep])
    ok = np.isfinite(s_i) & (s_i > 0)
    inside = (err <= z * s_i) & ok
    n_ok = ok.sum(axis=0)
    # A coordinate without a band (no finite, positive std) has no coverage: NaN, not 0 %.
    per_dof = {
        name: float(inside[:, j].sum() / n_ok[j]) if n_ok[j] else math.nan for j, name in enumerate(COORDINATE_NAMES)
    }

    def mean_of(values) -> float:
        values = [v for v in values if not math.isnan(v)]
        return float(np.mean(values)) if values else math.nan

    groups = {g: mean_of(per_dof[n] for n in names) for g, names in DOF_GROUPS.items()}
    return {
        "per_dof": per_dof,
        "groups": groups,
        "overall": mean_of(per_dof.values()),
        "nominal": math.erf(z / math.sqrt(2.0)),
        "median_std": {
            name: float(np.median(s_i[ok[:, j], j])) if n_ok[j] else math.nan for j, name in enumerate(COORDINATE_NAMES)
        },
        "samples": int(keep.sum()),
    }
