"""Priors on the joint trajectory: mean angles (c1), the motion prior, the knee-extension limit.

Linear residuals ``A·x − b`` over vector variables do not need Python in the
optimiser loop: they are ``JacobianFactor``s wrapped in ``LinearContainerFactor``s
linearised at zero, so that at any linearisation point x₀ GTSAM itself shifts the
right-hand side to ``b − A·x₀`` (3.5–6 µs against 23–49 µs for a CustomFactor).

- :class:`MeanAngleFamily`: the paper's c1 (Sec. II.C): joints 7–18 of q_k towards
  θ_M, with the relative variances R_θ = [1 1 1 10 1 10] of EKF-FS per leg; or, with
  ``subject_mean``, towards the subject's own mean posture μ, one 12-vector variable
  estimated with the trajectory under a prior N(θ_M, σ_μ²) (a hierarchical prior).
- :class:`MotionFamily`: white noise on acceleration between (q, q̇)_k and
  (q, q̇)_k+1, the smoother's form of the constant-velocity/acceleration state model
  (EKF-CA, Eq. 3–5).  With spectral density ``S`` per DoF and ``Δt`` the residual
  ``[q₁ − q₀ − Δt q̇₀; q̇₁ − q̇₀]`` has covariance ``S ⊗ [[Δt³/3, Δt²/2], [Δt²/2, Δt]]``
  (Barfoot, Tong, Särkkä, "Batch continuous-time trajectory estimation as exactly
  sparse Gaussian process regression", RSS 2014).
- :class:`KneeLimitFamily`: a one-sided soft limit on knee extension (a hinge, a small
  Python residual): pelvis and heel poses admit a hyperextended-knee branch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gaitsam.config import ConfigError, check_bool, check_positive, check_positive_fields
from gaitsam.conventions import (
    C1_RELATIVE_VARIANCES,
    C1_VARIANCES_18,
    COORDINATE_INDEX,
    N_DOF,
    THETA_M,
    TRANSLATION_INDICES,
)

from . import keys
from .adapter import Bundle, Residual, ResidualBatch, jacobian_factor
from .family import Family

KNEE_INDICES = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])


STANCE_CHAIN = np.array([1.0, 0.0, 0.0, -2.0, 1.0, 0.0]) / np.sqrt(6.0)
"""Per leg joint (hip flexion, adduction, rotation, knee, ankle, subtalar; OpenSim signs, knee_angle
negative in flexion): the unit direction of leg postures that move neither the pelvis nor the heel
to first order near knee extension (:class:`MeanAngleConfig` ``subject_chain_sigma_deg``)."""

SMOOTHER_C1_RELATIVE_VARIANCES = C1_RELATIVE_VARIANCES * np.array([2.0, 1.0, 1.0, 1.0, 1.0, 1.0])
"""The smoothers' c1 variances per leg joint: the paper's R_θ, hip flexion doubled (:class:`MeanAngleConfig`)."""


# ============================================================================ configs
@dataclass
class MeanAngleConfig:
    """``[mean_angle]``: paper c1, leg joints toward θ_M.

    Attributes
    ----------
    enabled
    sigma_deg, relative_variances, rate_hz
        σ_i = σ · √R_θ,i per node at ``rate_hz`` nodes per second, scaled by
        √(rate / rate_hz) at other node rates so that the pull per second does not
        depend on the node layout (:func:`mean_angle_sigmas`).  Tuned with one node
        per capture on seeds 11–18: 10.6°, 15° and 20° gave 3.09°, 3.10° and 3.26°
        mean RMSD (worst seed 4.12°, 5.03°, 5.29°); on 11–13 alone 8° and 30° gave
        2.84° and 2.96° against 2.74° for 10.6°.
        ``relative_variances`` is the paper's R_θ (:data:`C1_RELATIVE_VARIANCES`, which
        the EKFs keep) with the hip-flexion variance doubled (σ 15° instead of 10.6°).
        Near knee extension the units' poses hardly separate hip flexion from knee and
        ankle flexion, and the pull of a subject's hip flexion towards θ_M's 13° biases
        all three in stance (``scripts/bench_real_motion_ablation.py``: on a real trial
        with a 28° mean hip flexion, hip −8 to −11°, knee 10–16° too extended).  Doubled
        (``scripts/bench_real_motion_sweep.py``): simulated paper2021 60 s, seeds 1–5,
        2.916° → 2.506° (×4: 2.463°); real-motion trials with calibration errors, seeds
        1–3, 3.94° → 3.79° (×4: 3.86°, the CGM trial 0.58° worse, 0.24° at ×2); held
        out, simulated 60 s, seeds 21–25: 2.740° → 2.243°, every seed better.
    theta_m_deg
        The centre of c1 (12 values, deg, OpenSim signs, the right leg's six joints then
        the left's in :data:`~gaitsam.conventions.LEG_JOINT_NAMES` order); empty: the
        paper's θ_M.  A subject's mean posture from an earlier solve goes here.
    subject_mean, subject_sigma_deg
        With ``subject_mean``, c1 pulls q_k[7:18] towards μ, the subject's mean leg
        posture: one 12-vector variable per problem (per batch window; online, one for
        the whole stream, kept out of the fixed-lag marginalisation because every new
        node's c1 touches it), with the prior N(θ_M, σ_μ²), σ_μ = ``subject_sigma_deg``
        (one angle for every joint, or 6 per leg joint, both legs alike).
    subject_chain_sigma_deg
        With ``subject_mean``, a tighter prior on μ along :data:`STANCE_CHAIN` per leg
        (0: none): hip flexion, knee flexion and ankle dorsiflexion in the ratio 1 : 2 : 1,
        the direction in which pelvis and heel poses hardly change near knee extension
        (the heel stays put when the thigh turns by a, the shank by −a), so that a leg
        length or hip-centre calibration error of 1 cm moves the mean along it by 3–5°
        at the hip: there the units cannot tell the subject's own mean from θ_M's.

        Off by default (``scripts/bench_real_motion.py``, seeds 1–5,
        ``bench_real_motion_subject_mean.json``): on the real trials without calibration
        errors it takes the batch from 3.02° to 2.50° (every trial better, MA 3.58° →
        2.62°), but with the ``paper2021`` calibration errors it is 3.62° against 3.64°,
        and on simulated ``paper2021`` motion it is worse (20 s, seed 1: 3.30° against
        2.79°; without calibration errors 0.73° against 1.13°).  A constant calibration
        error is a constant posture offset to the units: where the calibration is not
        trusted, the pull towards θ_M is what bounds it.  c1 then
        measures a node's deviation from the subject's own mean, not from the
        population's.
    """

    enabled: bool = True
    sigma_deg: float = 10.6
    rate_hz: float = 60.0
    relative_variances: list = field(default_factory=lambda: list(SMOOTHER_C1_RELATIVE_VARIANCES))
    theta_m_deg: list = field(default_factory=list)
    subject_mean: bool = False
    subject_sigma_deg: float | list = 10.0
    subject_chain_sigma_deg: float = 0.5

    def __post_init__(self) -> None:
        check_bool("mean_angle.enabled", self.enabled)
        check_bool("mean_angle.subject_mean", self.subject_mean)
        check_positive_fields(self, ("sigma_deg", "rate_hz"), "mean_angle.")
        sigma_mu = check_positive("mean_angle.subject_sigma_deg", self.subject_sigma_deg)
        if sigma_mu.size not in (1, 6):
            raise ConfigError(
                f"mean_angle.subject_sigma_deg must be one angle or 6 (one per leg joint, deg), "
                f"got {self.subject_sigma_deg!r}"
            )
        self.subject_sigma_deg = float(sigma_mu) if sigma_mu.ndim == 0 else [float(x) for x in sigma_mu]
        check_positive_fields(self, ("subject_chain_sigma_deg",), "mean_angle.", allow_zero=True)
        self.relative_variances = [
            float(x) for x in check_positive("mean_angle.relative_variances", self.relative_variances, length=6)
        ]
        theta = np.asarray(self.theta_m_deg, dtype=float).reshape(-1) if len(self.theta_m_deg) else np.zeros(0)
        if theta.size not in (0, 12) or not np.all(np.isfinite(theta)):
            raise ConfigError(
                f"mean_angle.theta_m_deg must be empty (the paper's θ_M) or 12 finite angles in degrees "
                f"(right leg then left leg), got {self.theta_m_deg!r}"
            )
        self.theta_m_deg = [float(x) for x in theta]

    def theta_m(self) -> np.ndarray:
        """The centre of c1 as an 18-vector (rad; pelvis entries unused): θ_M or ``theta_m_deg``."""
        if not self.theta_m_deg:
            return THETA_M.copy()
        return np.concatenate([np.zeros(6), np.deg2rad(self.theta_m_deg)])


@dataclass
class KneeLimitConfig:
    """``[knee_limit]``: soft limit on knee extension (OpenSim knee_angle ≤ limit).

    Attributes
    ----------
    enabled, limit_deg, sigma_deg
        Normal gait reaches 0–1° of extension; the spurious branch sits tens of
        degrees beyond.  At the anatomical 0° (was 5°), the straight-leg ambiguity of
        stance no longer drifts into hyperextension: 2.51° → 2.39° mean RMSD on the
        tuning seeds 11–13 (every seed better; −2° gave 2.41°).
    """

    enabled: bool = True
    limit_deg: float = 0.0
    sigma_deg: float = 1.0

    def __post_init__(self) -> None:
        check_bool("knee_limit.enabled", self.enabled)
        check_positive_fields(self, ("sigma_deg",), "knee_limit.")


@dataclass
class MotionConfig:
    """``[motion]``: white noise on acceleration between consecutive nodes (EKF-CA's model).

    Attributes
    ----------
    enabled, angular_density, translation_density
        Spectral densities (rad²/s³, m²/s³).  The angular density is loose (1600): the
        knee's true RMS angular acceleration in gait is ~45 rad/s², and a stiffer prior
        (5) smoothed the fast stance flexion away (tuning in
        ``scripts/accuracy_budget.py``: 5 → 400 → 1600 gave 3.86° → 2.58° → 2.51° on
        seeds 11–13 with the 1° link).
    """

    enabled: bool = True
    angular_density: float = 1600.0
    translation_density: float = 0.2

    def __post_init__(self) -> None:
        check_bool("motion.enabled", self.enabled)
        check_positive_fields(self, ("angular_density", "translation_density"), "motion.")

    def densities(self) -> np.ndarray:
        """Spectral density per DoF (18,)."""
        density = np.full(N_DOF, self.angular_density)
        density[TRANSLATION_INDICES] = self.translation_density
        return density


# ============================================================================ linear priors
def linear_factor(
    terms: Sequence[tuple[int, np.ndarray]], b: np.ndarray, sqrt_information: np.ndarray
) -> gtsam.LinearContainerFactor:
    """The residual ``L·(Σ A_i x_i − b)`` as a nonlinear factor over vector variables.

    Parameters
    ----------
    terms : sequence of (key, A_i)
        Vector keys and their (m × n_i) blocks.
    b : (m,) array
    sqrt_information : (m, m) or (m,) array
        ``L`` with ``LᵀL = Σ⁻¹`` (a vector means a diagonal ``1/σ``).

    Notes
    -----
    The Python ``JacobianFactor`` constructor takes at most three keys, so the
    pre-whitened blocks go through ``GaussianConditional`` (docs/engineering-notes.md).
    """
    L = np.asarray(sqrt_information, dtype=float)
    if L.ndim == 1:
        L = np.diag(L)
    b = np.asarray(b, dtype=float).reshape(-1)
    blocks = [(key, L @ np.asarray(A, dtype=float)) for key, A in terms]
    conditional = gtsam.GaussianConditional(blocks, 1, L @ b, gtsam.noiseModel.Unit.Create(b.size))
    jacobian = gtsam.JacobianFactor(conditional)
    origin = gtsam.Values()
    for key, A in terms:
        origin.insert(key, np.zeros(np.asarray(A).shape[1]))
    return gtsam.LinearContainerFactor(jacobian, origin)


def mean_angle_sigmas(
    sigma: float, relative_variances, node_rate_hz: float, reference_rate_hz: float = 60.0
) -> np.ndarray:
    """Per-node σ (18,) of the c1 prior, ``inf`` where there is no pull.

    ``σ_i = σ · √R_θ,i · √(node_rate / reference_rate)``: c1 is a prior per node, so
    its information per second grows with the node rate.  Scaling it keeps the pull
    the same whatever the node layout: ``sigma`` is the per-node value at
    ``reference_rate_hz`` (one node per 60 Hz capture).  Without it, a node per
    camera frame (about 118 Hz with two cameras) doubled c1's weight, which was
    worth 0.2° of mean RMSD on paper2021 seed 1 (3.38° → 3.16°), a gain first
    credited to the node times.
    """
    rel = np.asarray(relative_variances, dtype=float).reshape(-1)
    if rel.size != 6:
        raise ValueError(f"mean_angle_relative_variances must have 6 values (one leg), got {rel.size}")
    if not (node_rate_hz > 0 and reference_rate_hz > 0):
        raise ValueError(f"node and reference rates must be positive, got {node_rate_hz!r} and {reference_rate_hz!r}")
    out = np.full(N_DOF, np.inf)
    out[6:] = sigma * np.sqrt(np.tile(rel, 2)) * np.sqrt(node_rate_hz / reference_rate_hz)
    return out


def mean_angle_prior(k: int, sigmas: np.ndarray, theta_m: np.ndarray = THETA_M) -> gtsam.LinearContainerFactor:
    """Paper c1: leg joints of q_k towards θ_M; ``sigmas`` (18,) with ``inf`` for no pull."""
    rows, A, inv_sigma = _pulled_rows(sigmas)
    return linear_factor([(keys.Q(k), A)], np.asarray(theta_m)[rows], inv_sigma)


def _pulled_rows(sigmas: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The coordinates c1 pulls (finite σ), the matrix that selects them from q, and their 1/σ."""
    sigmas = np.asarray(sigmas, dtype=float)
    rows = np.flatnonzero(np.isfinite(sigmas))
    A = np.zeros((rows.size, N_DOF))
    A[np.arange(rows.size), rows] = 1.0
    return rows, A, 1.0 / sigmas[rows]


def subject_mean_angle_prior(k: int, sigmas: np.ndarray, mean_key: int) -> gtsam.LinearContainerFactor:
    """c1 towards the subject's mean posture: ``q_k[rows] − μ`` with μ the vector at ``mean_key``.

    ``sigmas`` (18,), ``inf`` for no pull; μ holds one entry per finite σ, in order.
    """
    rows, A, inv_sigma = _pulled_rows(sigmas)
    return linear_factor([(keys.Q(k), A), (mean_key, -np.eye(rows.size))], np.zeros(rows.size), inv_sigma)


def motion_prior_sqrt_information(dt: float, spectral_density: np.ndarray) -> np.ndarray:
    """``L`` (36×36) of the white-noise-on-acceleration residual for one interval."""
    if not dt > 0:
        raise ValueError(f"the motion prior needs a positive interval between nodes, got dt = {dt!r} s")
    S = np.asarray(spectral_density, dtype=float).reshape(-1)
    n = S.size
    Qc = np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
    # Inverse of the 2×2 block: 12/dt³ · [[1, −dt/2], [−dt/2, dt²/3]]; Cholesky per DoF.
    L2 = np.linalg.cholesky(np.linalg.inv(Qc)).T  # upper, L2ᵀL2 = Qc⁻¹
    L = np.zeros((2 * n, 2 * n))
    s = 1.0 / np.sqrt(S)
    idx = np.arange(n)
    L[idx, idx] = L2[0, 0] * s
    L[idx, n + idx] = L2[0, 1] * s
    L[n + idx, n + idx] = L2[1, 1] * s
    return L


def motion_prior(k: int, dt: float, spectral_density: np.ndarray) -> gtsam.LinearContainerFactor:
    """White-noise-on-acceleration prior between (q, q̇)_k and (q, q̇)_k+1."""
    n = N_DOF
    I, Z = np.eye(n), np.zeros((n, n))
    terms = [
        (keys.Q(k), np.vstack([-I, Z])),
        (keys.V(k), np.vstack([-dt * I, -I])),
        (keys.Q(k + 1), np.vstack([I, Z])),
        (keys.V(k + 1), np.vstack([Z, I])),
    ]
    return linear_factor(terms, np.zeros(2 * n), motion_prior_sqrt_information(dt, spectral_density))


def vector_prior(key: int, mean: np.ndarray, sigmas: np.ndarray | float) -> gtsam.LinearContainerFactor:
    """A Gaussian prior on a vector variable (weak anchors for the first node)."""
    mean = np.asarray(mean, dtype=float).reshape(-1)
    sig = np.broadcast_to(np.asarray(sigmas, dtype=float), mean.shape)
    return linear_factor([(key, np.eye(mean.size))], mean, 1.0 / sig)


def knee_limit_error(q: np.ndarray, limit: float, want_jacobian: bool = False):
    """Hinge ``max(q_knee − limit, 0)`` for both knees (OpenSim sign: extension is +)."""
    over = q[KNEE_INDICES] - limit
    active = over > 0
    e = np.where(active, over, 0.0)
    if not want_jacobian:
        return e, None
    H = np.zeros((2, N_DOF))
    H[np.arange(2), KNEE_INDICES] = active.astype(float)
    return e, H


class KneeLimitResidual(Residual):
    """The knee-extension hinge of node k (keys ``[q_k]``)."""

    __slots__ = ("limit",)

    def __init__(self, k: int, limit: float, noise) -> None:
        super().__init__([keys.Q(k)], noise)
        self.limit = float(limit)

    def evaluate(self, values, jacobians=False):
        e, H = knee_limit_error(values.atVector(self.keys[0]), self.limit, jacobians)
        return e, None if H is None else [H]

    @classmethod
    def batch(cls, residuals):
        return KneeLimitBatch(residuals)


class KneeLimitBatch(ResidualBatch):
    """Every knee hinge of a window at once: one gather of the knees, the hinge vectorised.

    An inactive hinge (both knees flexed) has a zero error and a zero Jacobian: its
    linearisation adds nothing to the normal equations, so no factor is built for it
    (most nodes of a gait trial; one Python factor less per node and iteration).
    Every residual of a batch has the same isotropic noise (the family's).
    """

    def __init__(self, residuals) -> None:
        super().__init__(residuals)
        self._keys = np.array([r.keys[0] for r in self.residuals], dtype=np.int64)
        self._limit = np.array([r.limit for r in self.residuals])
        self._inv_sigma = np.array([1.0 / r.noise.sigmas()[0] for r in self.residuals])

    def _over(self, values: gtsam.Values) -> np.ndarray:
        """``q_knee − limit`` (n, 2)."""
        knees = np.array([values.atVector(int(key))[KNEE_INDICES] for key in self._keys]).reshape(-1, 2)
        return knees - self._limit[:, None]

    def error(self, values: gtsam.Values) -> float:
        if not self.residuals:
            return 0.0
        e = np.maximum(self._over(values), 0.0) * self._inv_sigma[:, None]
        return 0.5 * float(np.sum(e**2))

    def jacobian_factors(self, values: gtsam.Values) -> list[list[gtsam.JacobianFactor]]:
        out: list[list[gtsam.JacobianFactor]] = [[] for _ in self.residuals]
        if not self.residuals:
            return out
        over = self._over(values)
        active = over > 0
        for i in np.flatnonzero(active.any(axis=1)):
            w = self._inv_sigma[i]
            H = np.zeros((2, N_DOF))
            H[np.arange(2), KNEE_INDICES] = w * active[i]
            out[i] = [jacobian_factor([int(self._keys[i])], [H], -w * np.where(active[i], over[i], 0.0))]
        return out


# ============================================================================ families
class MeanAngleFamily(Family):
    """Paper c1 on every node (σ scaled with the node rate, :func:`mean_angle_sigmas`).

    Towards θ_M (or ``theta_m_deg``), or with ``subject_mean`` towards the subject's
    mean posture μ (key :func:`~gaitsam.factors.keys.U`): μ starts at θ_M where a
    problem (a batch window, an online stream) starts, with its prior N(θ_M, σ_μ²) as
    the problem's anchor.  Every factor is linear, so the hierarchy costs no
    relinearisation; μ is 12 dimensions more in the cliques that hold it.
    """

    name = "mean_angle"

    def __init__(self, config: MeanAngleConfig, node_rate_hz: float) -> None:
        self.config = config
        c1 = mean_angle_sigmas(np.deg2rad(config.sigma_deg), config.relative_variances, node_rate_hz, config.rate_hz)
        self.sigmas = np.where(np.isfinite(C1_VARIANCES_18), c1, np.inf)
        self.theta_m = config.theta_m()
        self.rows = np.flatnonzero(np.isfinite(self.sigmas))
        self.mean_key = keys.U(0) if config.subject_mean else None

    def variables(self, k: int, values, first: bool = False) -> dict:
        if self.mean_key is None or not first:
            return {}
        return {self.mean_key: self.theta_m[self.rows].copy()}

    def node(self, k: int, values) -> Bundle:
        if self.mean_key is None:
            return Bundle(factors=[mean_angle_prior(k, self.sigmas, self.theta_m)])
        return Bundle(factors=[subject_mean_angle_prior(k, self.sigmas, self.mean_key)])

    def anchor(self, k0: int, values) -> Bundle:
        if self.mean_key is None:
            return Bundle()
        sigma = np.resize(np.deg2rad(np.asarray(self.config.subject_sigma_deg, dtype=float)), self.rows.size)
        factors = [vector_prior(self.mean_key, self.theta_m[self.rows], sigma)]
        if self.config.subject_chain_sigma_deg > 0 and self.rows.size == 12:
            # One row per leg: STANCE_CHAIN · (μ_leg − θ_M,leg) ~ N(0, σ_chain²).
            A = np.kron(np.eye(2), STANCE_CHAIN[None, :])
            inv_sigma = np.full(2, 1.0 / np.deg2rad(self.config.subject_chain_sigma_deg))
            factors.append(linear_factor([(self.mean_key, A)], A @ self.theta_m[self.rows], inv_sigma))
        return Bundle(factors=factors)


class KneeLimitFamily(Family):
    """The knee-extension hinge on nodes whose knees are near the limit in the guess.

    Far inside the limit (25° of flexion) the hinge is inactive and cannot become active
    within one solve, so it is left out there (it would cost a Python call for nothing).
    """

    name = "knee_limit"
    REACH = np.deg2rad(25.0)

    def __init__(self, config: KneeLimitConfig) -> None:
        self.config = config
        self.limit = float(np.deg2rad(config.limit_deg))
        self.noise = gtsam.noiseModel.Isotropic.Sigma(2, float(np.deg2rad(config.sigma_deg)))

    def node(self, k: int, values) -> Bundle:
        if values is not None and values.exists(keys.Q(k)):
            if np.max(values.atVector(keys.Q(k))[KNEE_INDICES]) <= self.limit - self.REACH:
                return Bundle()
        return Bundle(residuals=[KneeLimitResidual(k, self.limit, self.noise)])


class MotionFamily(Family):
    """White noise on acceleration between consecutive nodes (a linear factor).

    Parameters
    ----------
    config : MotionConfig
    times : indexable of float
        Node times.
    """

    name = "motion"

    def __init__(self, config: MotionConfig, times) -> None:
        self.config = config
        self.times = times
        self.density = config.densities()

    def transition(self, k: int, values) -> Bundle:
        dt = float(self.times[k + 1] - self.times[k])
        return Bundle(factors=[motion_prior(k, dt, self.density)])
