"""Method-comparison metrics: RMSD, Pearson CC, NRMSD, per-DoF joint errors.

These are the accuracy measures of Mallat et al. 2021 (Sec. II.E, Tables I–II):
the root-mean-square difference (RMSD) and Pearson's correlation coefficient (CC)
between an estimated and a reference joint trajectory, and the normalised RMSD
(NRMSD) of stride lengths.

Normalisations (stated once, used everywhere)
---------------------------------------------
``nrmsd(est, ref, normaliser="range")``
    NRMSD = RMSD / (max(ref) − min(ref)) × 100 %, the usual choice for a
    time series.
``nrmsd(est, ref, normaliser="mean")``
    NRMSD = RMSD / mean(ref) × 100 %, the paper's NRMSD of stride length (Table II:
    a 1.4 cm RMSD on ~0.75 m strides is 1.9 %); a range would be meaningless for
    strides of nearly constant length.

Units: :func:`joint_errors` reports angles in degrees and pelvis translations in
centimetres, as Table I does, converting with :mod:`gaitsam.conventions`.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np

from gaitsam.conventions import (
    COORDINATE_NAMES,
    N_DOF,
    TRANSLATION_COORDINATES,
    coordinates_to_display,
    is_angular,
)


class MetricsError(ValueError):
    """Inputs that cannot be compared; the message says which and why."""


def _as_pair(est: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    est = np.asarray(est, dtype=float)
    ref = np.asarray(ref, dtype=float)
    if est.shape != ref.shape:
        raise MetricsError(f"estimate has shape {est.shape} but reference has shape {ref.shape}; they must match")
    if est.size == 0:
        raise MetricsError("cannot compare empty arrays")
    if not (np.all(np.isfinite(est)) and np.all(np.isfinite(ref))):
        raise MetricsError(
            "estimate or reference contains NaN/inf; drop or interpolate missing samples before comparing"
        )
    return est, ref


def rmsd(est: np.ndarray, ref: np.ndarray, axis: int | None = 0) -> np.ndarray | float:
    """Root-mean-square difference ``sqrt(mean((est − ref)²))`` along ``axis``.

    Same units as the inputs.  ``axis=None`` pools every element.
    """
    est, ref = _as_pair(est, ref)
    return np.sqrt(np.mean((est - ref) ** 2, axis=axis))


def pearson_cc(est: np.ndarray, ref: np.ndarray, axis: int = 0) -> np.ndarray | float:
    """Pearson's correlation coefficient between ``est`` and ``ref`` along ``axis``.

    A CC is undefined when either signal is constant along ``axis``; that entry is
    NaN (the mean helpers in this module skip such entries and say so).
    """
    est, ref = _as_pair(est, ref)
    de = est - est.mean(axis=axis, keepdims=True)
    dr = ref - ref.mean(axis=axis, keepdims=True)
    num = np.sum(de * dr, axis=axis)
    den = np.sqrt(np.sum(de**2, axis=axis) * np.sum(dr**2, axis=axis))
    with np.errstate(invalid="ignore", divide="ignore"):
        cc = np.where(den > 0.0, num / np.where(den > 0.0, den, 1.0), np.nan)
    return cc if np.ndim(cc) else float(cc)


def nrmsd(
    est: np.ndarray,
    ref: np.ndarray,
    normaliser: Literal["range", "mean"] = "range",
    axis: int | None = 0,
) -> np.ndarray | float:
    """Normalised RMSD in percent.

    ``normaliser="range"``: RMSD / (max(ref) − min(ref)) × 100.
    ``normaliser="mean"``: RMSD / mean(ref) × 100 (the paper's stride-length NRMSD).
    """
    est, ref = _as_pair(est, ref)
    err = rmsd(est, ref, axis=axis)
    if normaliser == "range":
        scale = np.max(ref, axis=axis) - np.min(ref, axis=axis)
        what = "range (max − min)"
    elif normaliser == "mean":
        scale = np.mean(ref, axis=axis)
        what = "mean"
    else:
        raise MetricsError(f"normaliser must be 'range' or 'mean', got {normaliser!r}")
    if np.any(np.asarray(scale) <= 0.0):
        raise MetricsError(f"the reference {what} is not positive; NRMSD with normaliser={normaliser!r} is undefined")
    return 100.0 * err / scale


def stride_length_errors(est_lengths_m: np.ndarray, ref_lengths_m: np.ndarray) -> dict:
    """RMSD (cm) and NRMSD (% of the mean reference stride) of matched stride lengths.

    The two arrays hold the same strides in the same order (Table II of the paper).
    """
    est, ref = _as_pair(np.ravel(est_lengths_m), np.ravel(ref_lengths_m))
    return {
        "n_strides": int(est.size),
        "rmsd_cm": float(rmsd(est, ref) * 100.0),
        "nrmsd_percent": float(nrmsd(est, ref, normaliser="mean")),
        "mean_reference_m": float(ref.mean()),
        "mean_difference_cm": float((est - ref).mean() * 100.0),
    }


STRIDE_MATCH_S: Final = 0.2
"""Two strides are the same stride when both their heel strikes are this close (s)."""


def match_strides(estimated: list, reference: list, tolerance_s: float = STRIDE_MATCH_S) -> list[tuple]:
    """(estimated, reference) pairs of the same strides of one side.

    Strides are anything with ``heel_strike_s`` and ``next_heel_strike_s``
    (:class:`gaitsam.gait.strides.Stride`).  Each estimated stride is paired with the
    reference stride whose two heel strikes are both within ``tolerance_s`` (the
    nearest when several are), and each reference stride is used once; strides without
    a partner (missed or spurious events) are left out and should be counted apart.
    """
    if not estimated or not reference:
        return []
    starts = np.array([r.heel_strike_s for r in reference])
    ends = np.array([r.next_heel_strike_s for r in reference])
    used: set[int] = set()
    out = []
    for e in estimated:
        gap = np.maximum(np.abs(starts - e.heel_strike_s), np.abs(ends - e.next_heel_strike_s))
        k = int(np.argmin(gap))
        if gap[k] <= tolerance_s and k not in used:
            used.add(k)
            out.append((e, reference[k]))
    return out


# --------------------------------------------------------------------------- joint errors
ANGLE_UNIT: Final = "deg"
TRANSLATION_UNIT: Final = "cm"


def _check_time(t: np.ndarray, q: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float).reshape(-1)
    q = np.asarray(q, dtype=float)
    if q.shape != (t.size, N_DOF):
        raise MetricsError(f"{what}: q has shape {q.shape}; expected ({t.size}, {N_DOF}) in gaitsam coordinate order")
    if t.size < 2 or not np.all(np.diff(t) > 0):
        raise MetricsError(f"{what}: timestamps must be at least 2 and strictly increasing")
    if not np.all(np.isfinite(q)):
        bad = sorted({COORDINATE_NAMES[j] for j in np.nonzero(~np.isfinite(q))[1]})
        raise MetricsError(f"{what}: q contains NaN/inf in {bad}; fill or drop those samples first")
    return t, q


def joint_errors(
    t_est: np.ndarray,
    q_est: np.ndarray,
    t_ref: np.ndarray,
    q_ref: np.ndarray,
    *,
    skip_s: float = 0.0,
) -> dict:
    """Per-DoF RMSD and CC of an estimated trajectory against a reference.

    The estimate is linearly interpolated onto the reference timestamps that lie
    inside the common time span (never extrapolated); the first ``skip_s`` seconds
    of that span are dropped (filter convergence).

    Parameters
    ----------
    t_est, q_est : (N,), (N, 18)
        Estimate, gaitsam order, SI (rad, m).
    t_ref, q_ref : (M,), (M, 18)
        Reference, same conventions.
    skip_s : float
        Seconds skipped at the start of the common span.

    Returns
    -------
    dict
        ``errors[name] = {"rmsd": float, "cc": float, "unit": "deg"|"cm"}`` for every
        name in :data:`COORDINATE_NAMES`, plus ``mean_angle_rmsd_deg``,
        ``mean_angle_cc`` (over the 15 angles, as Table I's "Mean" row),
        ``mean_translation_rmsd_cm``, ``mean_translation_cc``, ``n_samples``,
        ``t_start``, ``t_end`` and ``undefined_cc`` (DoFs with a constant signal).
    """
    t_est, q_est = _check_time(t_est, q_est, "estimate")
    t_ref, q_ref = _check_time(t_ref, q_ref, "reference")
    if skip_s < 0:
        raise MetricsError(f"skip_s must be ≥ 0, got {skip_s}")
    t0 = max(t_est[0], t_ref[0]) + skip_s
    t1 = min(t_est[-1], t_ref[-1])
    keep = (t_ref >= t0) & (t_ref <= t1)
    if np.count_nonzero(keep) < 2:
        raise MetricsError(
            f"estimate [{t_est[0]:.3f}, {t_est[-1]:.3f}] s and reference [{t_ref[0]:.3f}, {t_ref[-1]:.3f}] s "
            f"share fewer than 2 reference samples after skipping {skip_s} s"
        )
    t_common = t_ref[keep]
    q_est_i = np.column_stack([np.interp(t_common, t_est, q_est[:, j]) for j in range(N_DOF)])
    est_disp = coordinates_to_display(q_est_i)
    ref_disp = coordinates_to_display(q_ref[keep])
    e_rmsd = rmsd(est_disp, ref_disp, axis=0)
    e_cc = pearson_cc(est_disp, ref_disp, axis=0)

    out: dict = {}
    for j, name in enumerate(COORDINATE_NAMES):
        out[name] = {
            "rmsd": float(e_rmsd[j]),
            "cc": float(e_cc[j]),
            "unit": ANGLE_UNIT if is_angular(name) else TRANSLATION_UNIT,
        }
    ang = [n for n in COORDINATE_NAMES if is_angular(n)]
    out["mean_angle_rmsd_deg"] = float(np.mean([out[n]["rmsd"] for n in ang]))
    out["mean_translation_rmsd_cm"] = float(np.mean([out[n]["rmsd"] for n in TRANSLATION_COORDINATES]))
    out["mean_angle_cc"] = _nanmean([out[n]["cc"] for n in ang])
    out["mean_translation_cc"] = _nanmean([out[n]["cc"] for n in TRANSLATION_COORDINATES])
    out["undefined_cc"] = [n for n in COORDINATE_NAMES if not np.isfinite(out[n]["cc"])]
    out["n_samples"] = int(t_common.size)
    out["t_start"] = float(t_common[0])
    out["t_end"] = float(t_common[-1])
    return out


def _nanmean(values: list[float]) -> float:
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    return float(arr.mean()) if arr.size else float("nan")


# --------------------------------------------------------------------------- Table I rows
TABLE_I_TRANSLATION_ROWS: Final[tuple[tuple[str, tuple[str, ...]], ...]] = (
    ("Translation Y θ1", ("pelvis_ty",)),
    ("Translation X θ2", ("pelvis_tx",)),
    ("Translation Z θ3", ("pelvis_tz",)),
)
TABLE_I_ANGLE_ROWS: Final[tuple[tuple[str, tuple[str, ...]], ...]] = (
    ("Pelvis tilt", ("pelvis_tilt",)),
    ("Pelvis obliquity", ("pelvis_list",)),
    ("Pelvis rotation", ("pelvis_rotation",)),
    ("Hip Flex./Ext.", ("hip_flexion_r", "hip_flexion_l")),
    ("Hip Abd./Add.", ("hip_adduction_r", "hip_adduction_l")),
    ("Hip Int./Ext. Rotation", ("hip_rotation_r", "hip_rotation_l")),
    ("Knee Flex./Ext.", ("knee_angle_r", "knee_angle_l")),
    ("Ankle Flex./Ext.", ("ankle_angle_r", "ankle_angle_l")),
    ("Ankle Inv./Eve.", ("subtalar_angle_r", "subtalar_angle_l")),
)
"""Table I's rows and the coordinates each one averages (left and right legs)."""


def paper_table_rows(errors: dict) -> list[dict]:
    """One trial's :func:`joint_errors` as Table I's rows.

    Leg rows average the left and right values, as the paper does.  The "Mean"
    translation row averages the three translations; the "Mean" angle row averages
    the 15 angular DoFs (pelvis ×3, legs ×2 ×6), which reproduces the paper's
    3.5 deg / 0.71 from its own rows.

    Returns
    -------
    list of dict
        ``{"group": "translation"|"angle", "label": str, "rmsd": float, "cc": float,
        "unit": "cm"|"deg"}`` in the paper's order.
    """
    missing = [n for n in COORDINATE_NAMES if n not in errors]
    if missing:
        raise MetricsError(f"errors lack {missing}; pass the dict returned by joint_errors()")
    rows: list[dict] = []
    for group, spec, unit in (
        ("translation", TABLE_I_TRANSLATION_ROWS, TRANSLATION_UNIT),
        ("angle", TABLE_I_ANGLE_ROWS, ANGLE_UNIT),
    ):
        for label, names in spec:
            rows.append(
                {
                    "group": group,
                    "label": label,
                    "rmsd": float(np.mean([errors[n]["rmsd"] for n in names])),
                    "cc": _nanmean([errors[n]["cc"] for n in names]),
                    "unit": unit,
                }
            )
        names = [n for _, ns in spec for n in ns]
        rows.append(
            {
                "group": group,
                "label": "Mean",
                "rmsd": float(np.mean([errors[n]["rmsd"] for n in names])),
                "cc": _nanmean([errors[n]["cc"] for n in names]),
                "unit": unit,
            }
        )
    return rows
