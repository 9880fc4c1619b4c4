"""What EKF-CA and EKF-FS share: their configuration and constants.

Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021, Sec. II.C–D.  Both filters
predict the same measurement vector (Eq. 3) from joint coordinates q, velocities
q̇, accelerations q̈ and the accelerometer bias b_a; they differ only in how the
state maps to (q, q̇, q̈) and in the process model.  The filter is spread over:

- :mod:`gaitsam.estimators.ekf_common` (here): :class:`EkfCommonConfig`, the
  settings both filters share, and the constants;
- :mod:`gaitsam.estimators.ekf_kinematics`: the units' poses and IMU signals from
  forward kinematics, with their analytic derivatives (Eq. 1);
- :mod:`gaitsam.estimators.ekf_markers`: a step's marker observations as arrays;
- :mod:`gaitsam.estimators.ekf_rows`: the measurement rows of Eq. 3 with their
  Jacobians, and their exact compression for the update (the definitions);
- :mod:`gaitsam.estimators.ekf_step_rows`: the filter's hot path, the same compressed
  rows built at once by the compiled kernels;
- :mod:`gaitsam.estimators.ekf_kernels`: the step's small-array arithmetic (marker rows
  and their compression, IMU kinematics, EKF-CA's predict, EKF-FS's time basis),
  compiled with numba;
- :mod:`gaitsam.estimators.ekf_process`: the process-model interface and the update
  of Eq. 8;
- :mod:`gaitsam.estimators.ekf_schedule`: when the filter steps (the paper's
  synchronous capture, per camera frame or per measurement);
- :mod:`gaitsam.estimators.ekf_stepping`: one step and the run's outputs;
- :mod:`gaitsam.estimators.ekf_estimator`: the offline estimator and the online form,
  which share one code path;
- :mod:`gaitsam.estimators.ekf_ca`, :mod:`gaitsam.estimators.ekf_fs`: the two
  process models (Eq. 5, Eq. 6–7) and their estimators.

Conventions: rows and Jacobian columns follow gaitsam's coordinate order;
quaternions are (w, x, y, z) (:mod:`gaitsam.conventions`); the IMU bias b_a of
unit ``u`` occupies ``3·UNIT_NAMES.index(u)`` .. ``+3`` of the 9-vector (paper: one
9-vector for the three units).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from gaitsam.conventions import (
    UNIT_NAMES,
)
from gaitsam.estimators.base import ConfigError, check_positive
from gaitsam.estimators.ekf_schedule import STEPPINGS

N_BIAS = 3 * len(UNIT_NAMES)
"""Length of the accelerometer bias b_a (paper Eq. 5: one 9-vector for 3 units)."""

PAPER_STEP_S = 1.0 / 60.0


# ============================================================================ config
@dataclass
class EkfCommonConfig:
    """Settings both EKFs share (the paper's, unless marked as an extension).

    Attributes
    ----------
    r_c2 : float
        Variance of the rigid-bracelet constraint rows c2 (paper: 1e-3, "the reference
        values are almost exact").
    p0 : float
        Initial error covariance P_0 = p0 · I (paper: I).
    occlusion : {"hold", "drop"}
        ``"hold"`` (paper Sec. II.D): when a camera frame sees none of a unit's three
        markers, the unit's marker rows repeat their previous values with variance
        ``r_occluded``.  ``"drop"``: such rows are simply left out (the better option:
        a held value is a wrong measurement, only weakly trusted).
    r_occluded : float
        Variance of held rows (paper: 1e3).
    constraint_form : {"squared", "linear"}
        ``"squared"`` (paper Eq. 3): h_c1 = (θ − θ_M)², h_c2 = (r − r_c)², y = 0.
        ``"linear"`` (extension): h = θ resp. r with y = θ_M resp. r_c; the same
        optimum, but the Jacobian does not vanish at it.
    update_form : {"joseph", "standard", "literal"}
        Covariance update of Eq. 8: ``"joseph"`` (the paper's; for the optimal gain a
        symmetric rank-m downdate, on the compressed marker rows), ``"standard"``
        ``(I − KH)P``, or ``"literal"``: Eq. 8 as printed with dense matrices and all rows
        (slow; the check that the fast path gives the same estimate).
    stepping : {"capture", "camera", "event"}
        When the filter steps (:mod:`gaitsam.estimators.ekf_schedule`): once per capture
        with both cameras' frames (the paper's synchronous 60 Hz step, the default),
        once per camera frame, or once per measurement.
    reference_step_s : float
        The step at which Q is a per-step covariance (the paper's T_s = 1/60 s).
    track_residuals : bool
        Record the posterior tracking residuals of p, q, a and Ω per unit at every step
        (a forward-kinematics pass per step, ~20 % of the time).  Off by default: the
        report computes the same residuals (paper Fig. 6) from the estimate for every
        method (:func:`gaitsam.report.figures.tracking_residuals`).
    blas_threads : int
        BLAS threads during estimation; 1 is fastest for EKF-sized matrices
        (docs/engineering-notes.md).
    knee_extension_limit_deg : float or None
        Extension (not in the paper; None = off): a one-sided soft limit on each knee's
        extension (OpenSim knee_angle, flexion negative), a row ``y = limit, h = θ_knee``
        active only beyond it.  Pelvis and heel poses admit a hyperextended-knee branch
        that the squared c1 pull cannot always undo (docs/engineering-notes.md).
    knee_limit_std_deg : float
        Standard deviation of that row (deg).
    apply_clock_offset : bool
        Offline, shift IMU times by the session's ``imu_to_camera_offset`` (when known) so
        that both streams share the camera clock.  The online form takes times as pushed.
    resolve_flips : bool
        Ours, on by default (the paper is silent on the planar-pose ambiguity): when a marker row carries the second solution of
        its planar pose problem (IPPE ``alt_*``), use whichever solution's orientation is
        closer to the prediction (docs/architecture.md: an ArUco flip is resolved against the
        prediction).
    marker_gate_probability : float or None
        Extension (not in the paper; None = off): reject a marker measurement (its 7 p/q
        or c2 rows) whose Mahalanobis distance ``νᵀ S⁻¹ ν`` exceeds the χ²(7) quantile of
        this probability (e.g. 0.999).
    """

    r_c2: float = 1e-3
    p0: float = 1.0
    occlusion: str = "hold"
    r_occluded: float = 1e3
    constraint_form: str = "squared"
    update_form: str = "joseph"
    stepping: str = "capture"
    reference_step_s: float = PAPER_STEP_S
    track_residuals: bool = False
    blas_threads: int = 1
    knee_extension_limit_deg: float | None = None
    knee_limit_std_deg: float = 1.0
    apply_clock_offset: bool = True
    resolve_flips: bool = True
    marker_gate_probability: float | None = None

    def _check_common(self) -> None:
        self.r_c2 = float(check_positive("r_c2", self.r_c2))
        self.p0 = float(check_positive("p0", self.p0))
        self.r_occluded = float(check_positive("r_occluded", self.r_occluded))
        self.reference_step_s = float(check_positive("reference_step_s", self.reference_step_s))
        _check_choice("occlusion", self.occlusion, ("hold", "drop"))
        _check_choice("constraint_form", self.constraint_form, ("squared", "linear"))
        _check_choice("update_form", self.update_form, ("joseph", "standard", "literal"))
        _check_choice("stepping", self.stepping, STEPPINGS)
        if not isinstance(self.track_residuals, bool):
            raise ConfigError(f"track_residuals must be true or false, got {self.track_residuals!r}")
        if self.knee_extension_limit_deg is not None:
            self.knee_extension_limit_deg = float(self.knee_extension_limit_deg)
            if not np.isfinite(self.knee_extension_limit_deg):
                raise ConfigError(f"knee_extension_limit_deg must be finite, got {self.knee_extension_limit_deg!r}")
        self.knee_limit_std_deg = float(check_positive("knee_limit_std_deg", self.knee_limit_std_deg))
        if self.marker_gate_probability is not None:
            self.marker_gate_probability = float(self.marker_gate_probability)
            if not 0.0 < self.marker_gate_probability < 1.0:
                raise ConfigError(
                    f"marker_gate_probability must be in (0, 1) (e.g. 0.999) or omitted, got {self.marker_gate_probability}"
                )
        if not isinstance(self.resolve_flips, bool):
            raise ConfigError(f"resolve_flips must be true or false, got {self.resolve_flips!r}")
        if not isinstance(self.apply_clock_offset, bool):
            raise ConfigError(f"apply_clock_offset must be true or false, got {self.apply_clock_offset!r}")
        if not isinstance(self.blas_threads, int) or self.blas_threads < 1:
            raise ConfigError(f"blas_threads must be an integer ≥ 1, got {self.blas_threads!r}")


def _check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {list(choices)}, got {value!r}")


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Angles wrapped to [−π, π)."""
    return (theta + np.pi) % (2.0 * np.pi) - np.pi


def leg_variances(r_theta: np.ndarray) -> np.ndarray:
    """The c1 variances of joints 7..18 (12) from the six per-leg values (left/right symmetric)."""
    return np.concatenate([r_theta, r_theta])
