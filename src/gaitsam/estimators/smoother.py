"""Factor-graph smoothing of a whole trial: `SmootherConfig` and `BatchSmoother`.

The graph (:mod:`gaitsam.estimators.graph`) holds, per camera node, the joint
coordinates and velocities, one NavState and IMU bias per unit, and the factors of
:mod:`gaitsam.factors`: marker poses through the bracelet, the kinematic link
(soft-tissue noise), IMU preintegration, the mean-angle prior (paper c1), a
knee-extension limit, and either a white-noise-on-acceleration motion prior
(``fg-ca``, the smoother's EKF-CA) or Fourier periodicity (``fg-fs``, EKF-FS).

`BatchSmoother` solves it with Levenberg–Marquardt driven from Python on a
``Values`` object Python owns: ``graph.linearize(values)``, a damped sparse solve,
``retract``, and λ adjusted here.  GTSAM's own optimizer would hand every Python
factor a copy of the whole ``Values`` (ENGINEERING-NOTES), a cost quadratic in the
trial length.  Long trials are solved in overlapping windows.

References
----------
Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021.
Dellaert & Kaess, "Factor Graphs for Robot Perception", Found. Trends Robotics, 2017.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from gaitsam.conventions import C1_RELATIVE_VARIANCES, N_DOF
from gaitsam.estimators.base import ConfigError, Estimator, check_positive
from gaitsam.factors import keys
from gaitsam.trajectory import Trajectory

ROBUST_KERNELS = ("huber", "cauchy", "none")


@dataclass
class SmootherConfig:
    """Every switch and weight of the factor-graph smoothers (batch and online).

    Loadable from TOML with :func:`gaitsam.estimators.base.load_config`; the named
    presets ``fg-ca`` and ``fg-fs`` live in ``gaitsam/configs``.  Angles are in
    degrees and lengths in metres in this file only (the names say so); the graph
    converts them to SI.

    Attributes
    ----------
    marker_rotation_sigma_deg, marker_position_sigma_m
        Base noise of one marker pose observation (marker frame).
    marker_reference_reproj_px
        Reprojection error at which the base noise holds; larger errors scale it.
    marker_depth_factor
        Position noise along the camera ray relative to across it (camera pose known).
    marker_kernel, marker_kernel_threshold
        Robust kernel (``huber``, ``cauchy``, ``none``) and its whitened threshold.
    resolve_flips, flip_passes
        Choose, per observation, the planar-pose solution (main or IPPE alternative)
        that fits the prediction: the initial guess in the first pass (overriding the
        main solution only when it is implausible), then the previous pass's smoothed
        estimate (``flip_passes`` ≥ 2 re-solves with the re-chosen observations).
    bracelet_variables
        Side-marker transforms as variables with a calibration prior (else fixed).
    bracelet_rotation_sigma_deg, bracelet_position_sigma_m
        That prior (the paper's c2 = 1e-3 ≈ 0.03 rad / 3 cm is looser).
    link_rotation_sigma_deg, link_position_sigma_m, link_velocity_sigma_mps
        Kinematic link noise: soft-tissue motion of a unit on its bone.
    use_imu, acc_noise_density, gyro_noise_density, acc_bias_random_walk,
    gyro_bias_random_walk, integration_sigma, imu_max_gap_s
        IMU preintegration (continuous-time densities, SI).  The defaults are far
        above an MPU-6050's white noise: at the heel the zero-order hold of 100 Hz
        samples over a 60 Hz node interval, not the sensor, dominates the error.
    bias_interval
        Camera nodes per bias node (1: a bias per node).
    acc_bias_prior_sigma, gyro_bias_prior_sigma
        Prior on the first bias node (m/s², rad/s).
    use_mean_angle_prior, mean_angle_sigma_deg, mean_angle_relative_variances
        Paper c1: leg joints toward θ_M with σ_i = σ · √R_θ,i.
    use_knee_limit, knee_limit_deg, knee_limit_sigma_deg
        Soft limit on knee extension (OpenSim knee_angle ≤ limit).  Normal gait
        reaches 0–1° of extension; the spurious branch sits tens of degrees beyond.
    use_motion_prior, motion_angular_density, motion_translation_density
        White noise on acceleration: spectral densities (rad²/s³, m²/s³).
    use_fourier, fourier_harmonics, fourier_node_spacing_s, fourier_angle_sigma_deg,
    fourier_translation_sigma_m, fourier_velocity_factor,
    fourier_coefficient_walk_sigma, phase_sigma, frequency_walk_sigma
        Fourier periodicity (paper Eq. 6, N_H = 4): deviations of q from the series,
        the velocity tie (σ_v = factor · σ_q), the coefficient random walk per √s,
        the phase-integration and frequency random-walk noises per √s.
    max_iterations, lambda_initial, lambda_max, relative_tolerance
        Levenberg–Marquardt.
    window_s, window_overlap_s
        Long trials are solved in windows of this length, overlapping by this much.
    compute_covariance
        Marginal covariance of q per node (``Trajectory.q_cov``).
    lag_s, relinearize_threshold, relinearize_skip
        Online estimators only: fixed-lag window and iSAM2 relinearisation.
    """

    marker_rotation_sigma_deg: float = 3.0
    marker_position_sigma_m: float = 0.0015
    marker_reference_reproj_px: float = 0.15
    marker_depth_factor: float = 8.0
    marker_kernel: str = "huber"
    marker_kernel_threshold: float = 1.345
    resolve_flips: bool = True
    flip_passes: int = 2
    bracelet_variables: bool = False
    bracelet_rotation_sigma_deg: float = 1.0
    bracelet_position_sigma_m: float = 0.001
    link_rotation_sigma_deg: float = 2.0
    link_position_sigma_m: float = 0.005
    link_velocity_sigma_mps: float = 0.05
    use_imu: bool = True
    acc_noise_density: float = 0.02
    gyro_noise_density: float = 0.005
    acc_bias_random_walk: float = 1e-3
    gyro_bias_random_walk: float = 1e-4
    integration_sigma: float = 1e-3
    imu_max_gap_s: float = 0.05
    bias_interval: int = 30
    acc_bias_prior_sigma: float = 0.2
    gyro_bias_prior_sigma: float = 0.02
    use_mean_angle_prior: bool = True
    mean_angle_sigma_deg: float = 30.0
    mean_angle_relative_variances: list = field(default_factory=lambda: list(C1_RELATIVE_VARIANCES))
    use_knee_limit: bool = True
    knee_limit_deg: float = 5.0
    knee_limit_sigma_deg: float = 1.0
    use_motion_prior: bool = True
    motion_angular_density: float = 5.0
    motion_translation_density: float = 0.2
    use_fourier: bool = False
    fourier_harmonics: int = 4
    fourier_node_spacing_s: float = 2.0
    fourier_angle_sigma_deg: float = 3.0
    fourier_translation_sigma_m: float = 0.01
    fourier_velocity_factor: float = 20.0
    fourier_coefficient_walk_sigma: float = 0.02
    phase_sigma: float = 0.05
    frequency_walk_sigma: float = 0.1
    max_iterations: int = 30
    lambda_initial: float = 1e-3
    lambda_max: float = 1e6
    relative_tolerance: float = 1e-5
    window_s: float = 70.0
    window_overlap_s: float = 4.0
    compute_covariance: bool = True
    lag_s: float = 1.0
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1

    def __post_init__(self) -> None:
        for name in (
            "marker_rotation_sigma_deg",
            "marker_position_sigma_m",
            "marker_reference_reproj_px",
            "marker_depth_factor",
            "marker_kernel_threshold",
            "bracelet_rotation_sigma_deg",
            "bracelet_position_sigma_m",
            "link_rotation_sigma_deg",
            "link_position_sigma_m",
            "link_velocity_sigma_mps",
            "acc_noise_density",
            "gyro_noise_density",
            "acc_bias_random_walk",
            "gyro_bias_random_walk",
            "integration_sigma",
            "imu_max_gap_s",
            "acc_bias_prior_sigma",
            "gyro_bias_prior_sigma",
            "mean_angle_sigma_deg",
            "knee_limit_sigma_deg",
            "motion_angular_density",
            "motion_translation_density",
            "fourier_node_spacing_s",
            "fourier_angle_sigma_deg",
            "fourier_translation_sigma_m",
            "fourier_velocity_factor",
            "fourier_coefficient_walk_sigma",
            "phase_sigma",
            "frequency_walk_sigma",
            "lambda_initial",
            "lambda_max",
            "relative_tolerance",
            "window_s",
            "lag_s",
        ):
            check_positive(name, getattr(self, name))
        check_positive("window_overlap_s", self.window_overlap_s, allow_zero=True)
        check_positive("relinearize_threshold", self.relinearize_threshold, allow_zero=True)
        self.mean_angle_relative_variances = [
            float(x)
            for x in check_positive("mean_angle_relative_variances", self.mean_angle_relative_variances, length=6)
        ]
        if self.marker_kernel not in ROBUST_KERNELS:
            raise ConfigError(f"marker_kernel must be one of {ROBUST_KERNELS}, got {self.marker_kernel!r}")
        for name in ("bias_interval", "fourier_harmonics", "max_iterations", "relinearize_skip", "flip_passes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if self.window_overlap_s >= self.window_s / 2:
            raise ConfigError(
                f"window_overlap_s ({self.window_overlap_s}) must be less than half of window_s ({self.window_s})"
            )
        if not (self.use_motion_prior or self.use_fourier):
            raise ConfigError(
                "enable use_motion_prior or use_fourier: without either the joint velocities are not defined"
            )


@dataclass
class LevenbergMarquardtReport:
    """What one LM solve did."""

    iterations: int = 0
    initial_error: float = 0.0
    final_error: float = 0.0
    lambda_final: float = 0.0
    converged: bool = False
    linearize_s: float = 0.0
    solve_s: float = 0.0


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    *,
    max_iterations: int = 30,
    lambda_initial: float = 1e-3,
    lambda_max: float = 1e6,
    relative_tolerance: float = 1e-5,
) -> tuple[gtsam.Values, gtsam.GaussianFactorGraph, LevenbergMarquardtReport]:
    """Levenberg–Marquardt on a Python-owned ``Values`` (ENGINEERING-NOTES).

    Each iteration linearises once; trial steps solve the linearised graph plus
    ``√λ·I`` damping rows on every variable, accepted when the nonlinear error
    drops (λ ÷ 10) and retried with λ × 10 otherwise.  The COLAMD ordering is
    computed once.

    Returns the solution, the undamped linearisation at it (for marginals) and a
    report.
    """
    report = LevenbergMarquardtReport()
    error = graph.error(values)
    report.initial_error = error
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    zero = values.zeroVectors()
    key_dims = [(key, zero.at(key).size) for key in values.keys()]
    lam = lambda_initial
    t = time.perf_counter()
    linear = graph.linearize(values)
    report.linearize_s += time.perf_counter() - t
    for iteration in range(max_iterations):
        report.iterations = iteration + 1
        improved = False
        while lam <= lambda_max:
            damped = linear.clone()
            s = np.sqrt(lam)
            for key, dim in key_dims:
                damped.add(key, s * np.eye(dim), np.zeros(dim), gtsam.noiseModel.Unit.Create(dim))
            t = time.perf_counter()
            delta = damped.optimize(ordering)
            report.solve_s += time.perf_counter() - t
            candidate = values.retract(delta)
            new_error = graph.error(candidate)
            if np.isfinite(new_error) and new_error < error:
                decrease = (error - new_error) / max(error, 1e-300)
                values, error = candidate, new_error
                lam = max(lam / 10.0, 1e-12)
                improved = True
                break
            lam *= 10.0
        if not improved:
            report.converged = True
            break
        t = time.perf_counter()
        linear = graph.linearize(values)
        report.linearize_s += time.perf_counter() - t
        if decrease < relative_tolerance:
            report.converged = True
            break
    report.final_error = error
    report.lambda_final = lam
    return values, linear, report


class BatchSmoother(Estimator):
    """Offline factor-graph smoother of a whole trial (Levenberg–Marquardt).

    Parameters
    ----------
    config : SmootherConfig, optional

    Attributes
    ----------
    windows_ : list of dict
        Per window: node range, LM report, timings.
    builder_ : GraphBuilder
        The graph builder of the last session (flip counts, node table).

    Notes
    -----
    The factor graph of DESIGN.md ("The factor graph"); the paper's EKF models
    (Mallat et al. 2021, Eq. 3–7) become its motion prior and Fourier factors.
    """

    name = "batch"

    def __init__(self, config: SmootherConfig | None = None) -> None:
        self.config = config if config is not None else SmootherConfig()

    def estimate(self, session) -> Trajectory:
        """Smooth ``session`` and return its :class:`Trajectory` (with ``q_cov``)."""
        from gaitsam.estimators.graph import GraphBuilder

        cfg = self.config
        t_start = time.perf_counter()
        builder = GraphBuilder(session, cfg)
        self.builder_ = builder
        nodes = builder.nodes
        n = len(nodes)
        spans = self._windows(nodes.t)
        q = np.empty((n, N_DOF))
        v = np.empty((n, N_DOF))
        q_cov = np.full((n, N_DOF, N_DOF), np.nan) if cfg.compute_covariance else None
        self.windows_ = []
        q_start = None
        for w, (k0, k1, keep0, keep1) in enumerate(spans):
            t_window = time.perf_counter()
            Q0, V0 = builder.initial_trajectory(k0, k1, q_start)
            window = builder.build(k0, k1, Q0, V0)
            t_built = time.perf_counter()
            passes = cfg.flip_passes if cfg.resolve_flips else 1
            iterations = 0
            values = window.values
            for p in range(passes):
                if p > 0:
                    window = builder.build(k0, k1, Q0, V0, estimate=values)
                values, linear, report = levenberg_marquardt(
                    window.graph,
                    window.values,
                    max_iterations=cfg.max_iterations,
                    lambda_initial=cfg.lambda_initial,
                    lambda_max=cfg.lambda_max,
                    relative_tolerance=cfg.relative_tolerance,
                )
                iterations += report.iterations
            report.iterations = iterations
            t_solved = time.perf_counter()
            for k in range(keep0, keep1):
                q[k] = values.atVector(keys.Q(k))
                v[k] = values.atVector(keys.V(k))
            if q_cov is not None:
                marginals = gtsam.Marginals(linear, values)
                for k in range(keep0, keep1):
                    q_cov[k] = marginals.marginalCovariance(keys.Q(k))
            # The next window starts from this one's estimate at its first node.
            if w + 1 < len(spans):
                q_start = values.atVector(keys.Q(spans[w + 1][0])) if spans[w + 1][0] < k1 else None
            self.windows_.append(
                {
                    "k0": k0,
                    "k1": k1,
                    "iterations": report.iterations,
                    "initial_error": report.initial_error,
                    "final_error": report.final_error,
                    "converged": report.converged,
                    "build_s": t_built - t_window,
                    "solve_s": t_solved - t_built,
                    "linearize_s": report.linearize_s,
                    "sparse_solve_s": report.solve_s,
                    "covariance_s": time.perf_counter() - t_solved,
                    "factors": int(window.graph.size()),
                    "variables": int(window.values.size()),
                }
            )
        wall = time.perf_counter() - t_start
        diagnostics = {
            "wall_time_s": wall,
            "frames_per_s": n / wall if wall > 0 else float("nan"),
            "windows": len(spans),
            "iterations": int(sum(w["iterations"] for w in self.windows_)),
            "converged": bool(all(w["converged"] for w in self.windows_)),
            "final_error": float(sum(w["final_error"] for w in self.windows_)),
            "flips_resolved": int(builder.flips_resolved_),
        }
        return Trajectory(t=nodes.t.copy(), q=q, v=v, q_cov=q_cov, method=self.name or "batch", diagnostics=diagnostics)

    def _windows(self, t: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Windows ``(k0, k1, keep0, keep1)``: solve ``[k0, k1)``, keep ``[keep0, keep1)``.

        Consecutive windows overlap by ``window_overlap_s`` and hand over at the
        middle of the overlap, where both are far from their own edges.
        """
        cfg = self.config
        n = t.size
        if t[-1] - t[0] <= cfg.window_s:
            return [(0, n, 0, n)]
        step = cfg.window_s - cfg.window_overlap_s
        starts = np.arange(t[0], t[-1] - cfg.window_overlap_s, step)
        spans = []
        for i, s in enumerate(starts):
            k0 = int(np.searchsorted(t, s, side="left"))
            k1 = n if i == len(starts) - 1 else int(np.searchsorted(t, s + cfg.window_s, side="right"))
            keep0 = 0 if i == 0 else int(np.searchsorted(t, s + 0.5 * cfg.window_overlap_s, side="left"))
            keep1 = n if i == len(starts) - 1 else int(np.searchsorted(t, s + step + 0.5 * cfg.window_overlap_s))
            spans.append((k0, k1, keep0, keep1))
        return spans
