"""The filter's hot path: one step's compressed measurement rows, compiled.

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Eq. 3.  :func:`step_rows` gives the rows of
:func:`gaitsam.estimators.ekf_rows.build_rows` with each unit's marker rows already compressed
(:func:`gaitsam.estimators.ekf_rows.compress_marker_rows`), built by the kernels of
:mod:`gaitsam.estimators.ekf_kernels`; ``tests/test_ekf_fast_paths.py`` checks the two paths agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.conventions import LEG_INDICES, N_DOF, THETA_M
from gaitsam.estimators.ekf_kernels import assemble_step_rows, compressed_marker_rows
from gaitsam.estimators.ekf_kinematics import KinematicPredictor, UnitArrays
from gaitsam.estimators.ekf_markers import MarkerSet
from gaitsam.estimators.ekf_rows import (
    KIND_ACC,
    KIND_C1,
    KIND_C2,
    KIND_GYRO,
    KIND_KNEE,
    KIND_NAMES,
    KIND_P,
    KIND_Q,
    KNEE_INDICES,
    N_JOINT_STATE,
    Rows,
    RowVariances,
    _compress,
    _sum,
    marker_blocks,
)

_KNEE_INDEX_ARRAY = np.array(KNEE_INDICES, dtype=np.int64)
_STEP_KINDS = np.array([KIND_ACC, KIND_GYRO, KIND_C1, KIND_KNEE], dtype=np.int64)
_NO_VECTORS, _NO_IMU_JACOBIAN = np.zeros((0, 3)), np.zeros((0, 6, 3 * N_DOF))


@dataclass
class StepRows:
    """What one filter step updates with: the compressed rows and the prior innovations' sums by kind."""

    rows: Rows
    kind_sum_squares: np.ndarray  # (len(KIND_NAMES),): Σ ν² of the original rows, per kind
    kind_counts: np.ndarray


def step_rows(
    predictor: KinematicPredictor,
    q: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    bias: np.ndarray,
    *,
    markers: MarkerSet,
    imu_unit: np.ndarray,
    imu_acc: np.ndarray,
    imu_gyro: np.ndarray,
    with_c1: bool,
    variances: RowVariances,
    ref_table: np.ndarray,
    squared: bool,
    knee_limit: tuple[float, float] | None,
) -> StepRows:
    """The rows of :func:`build_rows`, with each unit's marker rows already compressed
    (:func:`compress_marker_rows`): the same update, built without the ~100 marker rows.

    The filter's hot path, compiled (:mod:`gaitsam.estimators.ekf_kernels`): the marker rows
    built and compressed per unit in one call, then the rows' Jacobian written once, in place
    (compressed marker rows, then IMU rows, then c1 and knee-limit rows), with the numbers of
    :func:`build_rows` followed by :func:`compress_marker_rows` up to the order of sums.
    """
    kin = predictor.evaluate_units(q, v, a, imu=bool(imu_unit.size), jacobians=True)
    H_m, z, units, offset, marker_sums = _compressed_markers(markers, kin, ref_table, variances, squared)
    n_imu = imu_unit.size
    # Diagnostics: Σ ν² and counts per row kind of the original (uncompressed) rows.
    sums = np.zeros(len(KIND_NAMES))
    counts = np.zeros(len(KIND_NAMES))
    n_central = int(np.count_nonzero(markers.role == 0))
    sums[[KIND_P, KIND_Q, KIND_C2]] = marker_sums
    counts[KIND_P], counts[KIND_Q], counts[KIND_C2] = 3 * n_central, 4 * n_central, 7 * (len(markers) - n_central)
    m_max = z.size + 6 * n_imu + LEG_INDICES.size + len(KNEE_INDICES)
    H = np.empty((m_max, N_JOINT_STATE))
    innovation, variance = np.empty(m_max), np.empty(m_max)
    kind, unit = np.empty(m_max, dtype=np.int64), np.empty(m_max, dtype=np.int64)
    limit, limit_variance = knee_limit if knee_limit is not None else (0.0, 1.0)
    no_imu = kin.acc is None  # no IMU sample this step: the kinematics have no IMU part
    m = assemble_step_rows(
        H_m, z, units, imu_unit, imu_acc, imu_gyro, _NO_VECTORS if no_imu else kin.acc,
        _NO_VECTORS if no_imu else kin.gyro, _NO_IMU_JACOBIAN if no_imu else kin.imu_jacobian, bias,
        variances.acc, variances.gyro, q, with_c1, LEG_INDICES, THETA_M, variances.theta_legs, squared,
        _KNEE_INDEX_ARRAY, limit, limit_variance, knee_limit is not None,
        _STEP_KINDS, H, innovation, variance, kind, unit, sums, counts,
    )  # fmt: skip
    rows = Rows(
        innovation[:m], variance[:m], kind[:m], unit[:m], np.full(m, -1), np.zeros(m, bool), np.zeros((m, 6)),
        H[:m], kin.J_local, n_measurements=7 * len(markers) + m - z.size, nis_offset=offset,
    )  # fmt: skip
    return StepRows(rows, sums, counts)


def _compressed_markers(
    ms: MarkerSet, kin: UnitArrays, ref_table: np.ndarray, variances: RowVariances, squared: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
    """:func:`marker_blocks` then :func:`_compress` of a step's markers, and Σν² of their p, q and c2 rows.

    Compiled (:func:`gaitsam.estimators.ekf_kernels.compressed_marker_rows`: one call instead of
    some eighty numpy calls on arrays of a few elements); a unit whose rows do not fix its pose
    takes the numpy path, whose thin QR handles it.
    """
    n_units = kin.R.shape[0]
    if not len(ms):
        return np.zeros((0, N_DOF)), np.zeros(0), np.zeros(0, int), 0.0, np.zeros(3)
    H = np.empty((6 * n_units, N_DOF))
    z = np.empty(6 * n_units)
    units = np.empty(n_units, dtype=np.int64)
    sums = np.empty(3)
    k, offset, ok = compressed_marker_rows(
        ms.unit, ms.role, ms.position, ms.quaternion, ms.held, ms.alt_position, ms.alt_quaternion,
        kin.R, kin.p, kin.quat, kin.J_local, ref_table,
        variances.p, variances.q, variances.c2, variances.occluded, squared, H, z, units, sums,
    )  # fmt: skip
    if ok:
        return H[: 6 * k], z[: 6 * k], units[:k], offset, sums
    mk = marker_blocks(ms, kin, ref_table, variances, squared, True)
    sq = mk.innovation**2
    central = mk.central
    sums = np.array([_sum(sq[central, :3], None), _sum(sq[central, 3:], None), _sum(sq[~central], None)])
    H, z, units, offset = _compress(mk.A.reshape(-1, 6), mk.innovation.ravel(), mk.variance.ravel(),
                                    np.repeat(ms.unit, 7), kin.J_local)  # fmt: skip
    return H, z, units, offset, sums
