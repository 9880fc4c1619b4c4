"""EKF-CA: the paper's EKF with a constant-acceleration state model (Eq. 3–5, 8).

Mallat et al., IEEE TNSRE 29:1300–1311, 2021, Sec. II.C "case 1" and Sec. II.D.
State ``x = [θ (18), θ̇ (18), θ̈ (18), b_a (9)]`` (63); F is Eq. 5 with the actual
step dt; the measurement model, update and stepping are in
:mod:`gaitsam.estimators.ekf_common`.

Tuning parameters (Eq. 9): ``V = [Q_θ, Q_θ̇, Q_θ̈, R_p, R_q, R_a, R_Ω, R_θ(6)]``.
How we read the paper's ``V_opt = [165.23 3.18 0.17 0.13 0.17 1.09 0.46 [0.09 0.04
0.03 2.32 0.1 1]]``:

- every entry is a **variance** (a diagonal element of Q or R, as Sec. II.D says
  "the elements of Q and R"), not a standard deviation;
- in **SI** units: Q_θ in rad² (m² for the pelvis translations, which share the
  value), Q_θ̇ in (rad/s)², Q_θ̈ in (rad/s²)², R_p in m², R_q in (quaternion
  component)², R_a in (m/s²)², R_Ω in (rad/s)², R_θ in rad⁴ (c1 is the squared
  difference (θ − θ_M)², so its "measurement" is in rad²);
- Q entries are per paper step T_s = 1/60 s, scaled by dt/T_s for other steps;
- the step is the paper's synchronous 60 Hz one (``stepping = "capture"``: both
  cameras' frames of a capture and the latest IMU sample of each unit in one
  update): V_opt was tuned for it, and with its Q_θ = 165 an IMU-only step
  (``"event"``) diverges;
- R_θ is per leg joint (hip flexion, adduction, rotation, knee, ankle, subtalar),
  the same on both legs (the paper assumes left/right symmetry).

The paper does not give the process noise of b_a; ``q_bias`` (default 1e-6 per
step) is ours.  Gains depend on the ratios of Q and R, so a common scale factor
of all 13 values would not change the estimate (apart from P_0 = I's transient);
the units of each block do matter, and the paper does not state them: expect to
re-tune (:mod:`gaitsam.estimators.tuning`) rather than to reproduce its numbers.

Measured (``scripts/bench_ekf_ca_vopt.py``, README "The paper's protocol"): read this
way, V_opt fails on noise-free simulated sessions too.  Its Q_θ is about 7·10⁸ times and its
Q_θ̈ about 1/670 of the true motion's own Eq. 5 one-step errors, so θ̈ cannot follow gait
accelerations.  The accelerometer's innovations then go into segment tilts (through
gravity) and into the sacrum's b_a, which runs away with the pelvis's vertical θ̇ and θ̈,
a direction the accelerometer cannot see and Q_θ keeps the markers from correcting.
The variances the training references imply
(:func:`gaitsam.estimators.tuning_start.reference_start`) already beat EKF-FS.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaitsam.conventions import N_DOF, ROTATION_INDICES
from gaitsam.estimators.base import ConfigError, check_positive
from gaitsam.estimators.ekf_common import N_BIAS, EkfCommonConfig, leg_variances, wrap_angle
from gaitsam.estimators.ekf_estimator import EkfEstimator
from gaitsam.estimators.ekf_kernels import constant_acceleration_covariance
from gaitsam.estimators.ekf_process import ProcessModel
from gaitsam.estimators.ekf_rows import Rows, RowVariances

V_OPT = np.array([165.23, 3.18, 0.17, 0.13, 0.17, 1.09, 0.46, 0.09, 0.04, 0.03, 2.32, 0.1, 1.0])
"""The paper's tuned parameters V_opt (Sec. II.D), in the order of :data:`V_NAMES`."""

V_NAMES = (
    "q_theta",
    "q_theta_dot",
    "q_theta_ddot",
    "r_p",
    "r_q",
    "r_a",
    "r_omega",
    "r_theta_hip_flexion",
    "r_theta_hip_adduction",
    "r_theta_hip_rotation",
    "r_theta_knee",
    "r_theta_ankle",
    "r_theta_subtalar",
)
"""Names of the 13 tuning parameters of Eq. 9."""


@dataclass
class EkfCaConfig(EkfCommonConfig):
    """EKF-CA settings; defaults are the paper's V_opt (variances, SI, per 1/60 s step).

    Attributes
    ----------
    q_theta, q_theta_dot, q_theta_ddot : float
        Process noise variances of θ, θ̇ and θ̈ (Q of Eq. 4).
    r_p, r_q, r_a, r_omega : float
        Measurement variances of marker position (m²), quaternion, accelerometer
        ((m/s²)²) and gyroscope ((rad/s)²).
    r_theta : list of 6 floats
        c1 variances per leg joint (hip flexion, adduction, rotation, knee, ankle,
        subtalar), both legs.
    q_bias : float
        Process noise variance of b_a per step (not given by the paper).
    """

    q_theta: float = float(V_OPT[0])
    q_theta_dot: float = float(V_OPT[1])
    q_theta_ddot: float = float(V_OPT[2])
    r_p: float = float(V_OPT[3])
    r_q: float = float(V_OPT[4])
    r_a: float = float(V_OPT[5])
    r_omega: float = float(V_OPT[6])
    r_theta: np.ndarray = field(default_factory=lambda: V_OPT[7:].copy())
    q_bias: float = 1e-6

    def __post_init__(self) -> None:
        self._check_common()
        for name in ("q_theta", "q_theta_dot", "q_theta_ddot", "r_p", "r_q", "r_a", "r_omega", "q_bias"):
            setattr(self, name, float(check_positive(name, getattr(self, name))))
        self.r_theta = check_positive("r_theta", self.r_theta, length=6)

    def vector(self) -> np.ndarray:
        """The 13 tuning parameters V of Eq. 9."""
        return np.concatenate(
            [
                [self.q_theta, self.q_theta_dot, self.q_theta_ddot, self.r_p, self.r_q, self.r_a, self.r_omega],
                self.r_theta,
            ]
        )

    def with_vector(self, V: np.ndarray) -> EkfCaConfig:
        """A copy with the 13 tuning parameters replaced by ``V``."""
        V = np.asarray(V, dtype=float)
        if V.shape != (13,):
            raise ConfigError(f"the EKF-CA tuning vector V must have 13 values ({', '.join(V_NAMES)}), got {V.size}")
        values = {f: getattr(self, f) for f in self.__dataclass_fields__}
        values.update(dict(zip(V_NAMES[:7], V[:7].tolist())))
        values["r_theta"] = V[7:].copy()
        return EkfCaConfig(**values)


class ConstantAcceleration(ProcessModel):
    """Eq. 5: θ, θ̇, θ̈ per joint under constant acceleration, b_a constant."""

    def __init__(self, config: EkfCaConfig) -> None:
        self.n = 3 * N_DOF + N_BIAS
        self.cfg = config
        self._q_rate = np.concatenate(
            [
                np.full(N_DOF, config.q_theta),
                np.full(N_DOF, config.q_theta_dot),
                np.full(N_DOF, config.q_theta_ddot),
                np.full(N_BIAS, config.q_bias),
            ]
        ) / float(config.reference_step_s)

    def initial_state(self, q0: np.ndarray, t0: float) -> tuple[np.ndarray, np.ndarray]:
        x = np.zeros(self.n)
        x[:N_DOF] = q0  # θ̇ = θ̈ = 0, b_a = 0 (Sec. II.D: x̂_0 from inverse geometry)
        return x, self.cfg.p0 * np.eye(self.n)

    def predict(self, x: np.ndarray, P: np.ndarray, dt: float) -> None:
        if dt <= 0.0:
            return
        n = N_DOF
        x[:n] += dt * x[n : 2 * n] + 0.5 * dt * dt * x[2 * n : 3 * n]
        x[n : 2 * n] += dt * x[2 * n : 3 * n]
        # P = F P Fᵀ + Q dt with Eq. 5's F = I + dt N₁ + ½dt² N₂, as block row and column
        # operations (O(n²) instead of two n³ products), compiled.
        constant_acceleration_covariance(P, dt, self._q_rate, n)

    def joint_state(self, x: np.ndarray, t: float):
        n = N_DOF
        return x[:n].copy(), x[n : 2 * n].copy(), x[2 * n : 3 * n].copy(), x[3 * n :].copy()

    def state_jacobian(self, rows: Rows, x: np.ndarray, t: float) -> np.ndarray:
        return rows.joint_jacobian()  # the state is (θ, θ̇, θ̈, b_a) itself

    def normalise(self, x: np.ndarray) -> None:
        x[ROTATION_INDICES] = wrap_angle(x[ROTATION_INDICES])  # θ (CA) or a_0 (FS) of the angles

    def q_covariance(self, x: np.ndarray, P: np.ndarray, t: float) -> np.ndarray:
        return P[:N_DOF, :N_DOF].copy()


class EkfCa(EkfEstimator):
    """The paper's EKF-CA (Eq. 3–5, 8).

    Parameters
    ----------
    config : EkfCaConfig, optional
        Defaults to the paper's V_opt.

    Notes
    -----
    Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
    Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021.  The EKF-CA is very
    sensitive to its 13 parameters; :mod:`gaitsam.estimators.tuning` solves Eq. 9.
    """

    name = "ekf-ca"

    def __init__(self, config: EkfCaConfig | None = None) -> None:
        self.config = config if config is not None else EkfCaConfig()

    def make_process_model(self) -> ConstantAcceleration:
        return ConstantAcceleration(self.config)

    def row_variances(self) -> RowVariances:
        c = self.config
        return RowVariances(
            p=c.r_p,
            q=c.r_q,
            acc=c.r_a,
            gyro=c.r_omega,
            theta_legs=leg_variances(c.r_theta),
            c2=c.r_c2,
            occluded=c.r_occluded,
        )
