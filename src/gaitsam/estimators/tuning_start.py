"""A start for the EKF-CA tuning (paper Eq. 9): the variances the training references imply.

The process noise from the reference's own one-step constant-acceleration prediction
errors at the filter step, the measurement noise from the sensors' residuals against the
reference's forward kinematics, R_θ from the spread of the reference about θ_M: the
search (:class:`gaitsam.estimators.tuning.EkfCaTuner`) then starts within a factor of a
few of its optimum instead of orders of magnitude away.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

from gaitsam.conventions import LEG_INDICES, N_DOF, ROTATION_INDICES, THETA_M
from gaitsam.estimators.ekf_ca import V_NAMES, EkfCaConfig
from gaitsam.estimators.ekf_kinematics import KinematicPredictor
from gaitsam.model import LowerLimbModel
from gaitsam.session import Session, SessionInput


def reference_start(
    trials: list[tuple[Session, np.ndarray, np.ndarray]], base_config: EkfCaConfig | None = None, *, stride: int = 5
) -> np.ndarray:
    """The 13 variances of V that the training references imply (a start for Eq. 9).

    - Q_θ, Q_θ̇, Q_θ̈: the variance, per filter step (``reference_step_s``), of the
      reference's own constant-acceleration prediction error (Eq. 5 applied to the
      reference sampled at that step), averaged over the 15 angles (the pelvis
      translations share Q_θ, as in the paper);
    - R_p, R_q: the central markers' positions and quaternion components against the
      forward kinematics of the reference at their times (sign-aligned);
    - R_a, R_Ω: the IMU samples against the reference's predicted specific force and
      angular rate (b_a = 0) at their times (on the camera clock when
      ``apply_clock_offset``);
    - R_θ: the reference's spread about θ_M per leg joint, both legs: the mean of
      (θ − θ_M)⁴ (``constraint_form = "squared"``, whose measurement is (θ − θ_M)²) or of
      (θ − θ_M)² (``"linear"``).

    The reference is evaluated at each measurement's own time through its cubic spline
    (θ̇ and θ̈ as the spline's derivatives).  On noise-free sessions the R entries come out
    near zero, which makes a degenerate filter: the start is meant for measured data.

    Parameters
    ----------
    trials : list of (session, t_ref, q_ref)
        As for :meth:`EkfCaTuner.tune`; ``t_ref`` on the estimate's clock (the camera clock).
    base_config : EkfCaConfig, optional
        Its ``reference_step_s``, ``constraint_form`` and ``apply_clock_offset`` are used.
    stride : int
        Every ``stride``-th IMU sample and marker observation is compared (speed).

    Returns
    -------
    (13,) array
        V in the order of :data:`gaitsam.estimators.ekf_ca.V_NAMES`.
    """
    cfg = base_config if base_config is not None else EkfCaConfig()
    dt = cfg.reference_step_s
    sums: dict[str, list] = {k: [] for k in ("th", "thd", "thdd", "p", "q", "a", "w", "c1")}
    for session, t_ref, q_ref in truth_free(trials):
        # θ, θ̇, θ̈ of the reference at any time from its cubic spline (central differences of a
        # 100 Hz reference miss the heels' angular rate by ~0.02 rad/s).
        ref = CubicSpline(t_ref, q_ref, axis=0)
        grid = np.arange(t_ref[0], t_ref[-1], dt)
        q, v, a = _reference_at(ref, grid)
        rot = ROTATION_INDICES
        # Eq. 5's one-step prediction error of the reference itself, per block.
        sums["th"].append(np.var((q[1:] - q[:-1] - dt * v[:-1] - 0.5 * dt * dt * a[:-1])[:, rot], axis=0))
        sums["thd"].append(np.var((v[1:] - v[:-1] - dt * a[:-1])[:, rot], axis=0))
        sums["thdd"].append(np.var((a[1:] - a[:-1])[:, rot], axis=0))
        d = q[:, LEG_INDICES] - THETA_M[LEG_INDICES]
        sums["c1"].append(np.mean(d**4 if cfg.constraint_form == "squared" else d**2, axis=0))
        predictor = KinematicPredictor(LowerLimbModel(session.subject))
        offset = (session.imu_to_camera_offset or 0.0) if cfg.apply_clock_offset else 0.0
        for ui, unit in enumerate(predictor.units):
            stream = session.imu.get(unit)
            if stream is not None:
                t_imu = stream.t + offset
                keep = np.flatnonzero((t_imu >= t_ref[0]) & (t_imu <= t_ref[-1]))[::stride]
                qs, vs, as_ = _reference_at(ref, t_imu[keep])
                for k, i in enumerate(keep):
                    kin = predictor.evaluate_units(qs[k], vs[k], as_[k], imu=True, jacobians=False)
                    sums["a"].append((stream.acc[i] - kin.acc[ui]) ** 2)
                    sums["w"].append((stream.gyro[i] - kin.gyro[ui]) ** 2)
            obs = session.markers.for_unit(unit)
            central = np.flatnonzero((obs.role == "central") & (obs.t >= t_ref[0]) & (obs.t <= t_ref[-1]))[::stride]
            qs, vs, as_ = _reference_at(ref, obs.t[central])
            for k, i in enumerate(central):
                kin = predictor.evaluate_units(qs[k], vs[k], as_[k], imu=False, jacobians=False)
                z = obs.quaternion[i] * (1.0 if obs.quaternion[i] @ kin.quat[ui] >= 0 else -1.0)
                sums["p"].append((obs.position[i] - kin.p[ui]) ** 2)
                sums["q"].append((z - kin.quat[ui]) ** 2)

    def mean(key: str) -> float:
        return float(np.mean(np.concatenate([np.ravel(x) for x in sums[key]]))) if sums[key] else float("nan")

    c1 = np.mean(np.stack(sums["c1"]), axis=0)
    r_theta = 0.5 * (c1[:6] + c1[6:])
    V = np.array([mean("th"), mean("thd"), mean("thdd"), mean("p"), mean("q"), mean("a"), mean("w"), *r_theta])
    if not np.all(np.isfinite(V)) or np.any(V <= 0):
        raise ValueError(f"the training references do not determine every variance of V: {dict(zip(V_NAMES, V))}")
    return V


def _reference_at(ref: CubicSpline, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, q̇, q̈) of the reference's spline at times ``t``."""
    return ref(t), ref(t, 1), ref(t, 2)


def truth_free(trials: list) -> list[tuple[SessionInput, np.ndarray, np.ndarray]]:
    """The training trials with sessions rebuilt from their measurements only (no truth reaches a filter)."""
    if not trials:
        raise ValueError("tune() needs at least one (session, t_ref, q_ref) trial")
    out = []
    for i, (s, t, q) in enumerate(trials):
        t, q = np.asarray(t, dtype=float), np.asarray(q, dtype=float)
        if q.shape != (t.size, N_DOF):
            raise ValueError(f"trial {i}: q_ref must be (len(t_ref), 18), got {q.shape}")
        out.append((s.input(), t, q))
    return out
