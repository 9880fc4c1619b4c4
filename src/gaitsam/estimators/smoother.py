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
trial length.  Long trials are solved in overlapping windows, each initialised on
its own, so that several CPUs solve them at once in forked worker processes
(``SmootherConfig.workers``); marginal covariances of q come from one top-down pass
over each window's Bayes tree (:func:`bayes_tree_covariances`).

References
----------
Mallat et al., "Sparse Visual-Inertial Measurement Units Placement for Gait
Kinematics Assessment", IEEE TNSRE 29:1300–1311, 2021.
Dellaert & Kaess, "Factor Graphs for Robot Perception", Found. Trends Robotics, 2017.
"""

from __future__ import annotations

import os
import time
import warnings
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
        With the Cauchy kernel a second pass changed nothing on paper2021 (4.61° vs
        4.62°, also with 10 % extra flips) and costs 40 %, so the default is one.
    refine_camera_extrinsics, camera_rotation_sigma_deg, camera_position_sigma_m
        Batch only: before the graph is built, the cameras' relative extrinsic error
        is estimated from the markers two cameras see at once, and every observation
        is moved accordingly (:mod:`gaitsam.vision.extrinsics`; the common error of
        R0 stays).  The sigmas are the prior on each camera's floor-marker
        calibration (right perturbation, per axis).  Skipped, with the reason in the
        diagnostics, for a single camera, unknown camera poses or too few pairs.
    bracelet_variables
        Side-marker transforms as variables with a calibration prior (else fixed).
    bracelet_rotation_sigma_deg, bracelet_position_sigma_m
        That prior (the paper's c2 = 1e-3 ≈ 0.03 rad / 3 cm is looser).
    link_rotation_sigma_deg, link_position_sigma_m, link_velocity_sigma_mps
        Kinematic link noise: soft-tissue motion of a unit on its bone, and what
        the calibrated subject's geometry errors leave.  A tight rotation link
        (1°) lets the gyroscope-driven unit orientations set the joint angles;
        loosening it to absorb the 2° sensor-placement error of paper2021 made
        every estimate worse (5° → 1°: 4.15° → 3.4° mean RMSD, seeds 1–3, one
        node per capture, ``scripts/results/accuracy_budget.json``, tuned on
        seeds 11–13).
    use_imu, acc_noise_density, gyro_noise_density, acc_bias_random_walk,
    gyro_bias_random_walk, integration_sigma, imu_max_gap_s
        IMU preintegration (continuous-time densities, SI).  The defaults are far
        above an MPU-6050's white noise: at the heel the zero-order hold of 100 Hz
        samples over a 60 Hz node interval, not the sensor, dominates the error.
    node_merge_tolerance_s
        Camera frames closer in time than this share one node, at their mean time:
        10 ms puts the two paper2021 cameras (4 ms apart) on one node per capture,
        60 nodes per second.  A node per camera frame (a tolerance under the camera
        offset, e.g. 0.002 s, as in the online estimators,
        ``OnlineSettings.node_merge_tolerance_s``) doubles the nodes and the CPU
        (39–48 s instead of 20–28 s per minute) for no accuracy once the c1 prior is
        scaled with the node rate (3.55°, 4.24°, 2.41° against 3.39°, 3.97°, 2.53° on
        seeds 1–3): its apparent gain before (3.41° → 3.15° on seed 1) was the
        doubled c1 weight.  At least 1 ms: closer nodes make the IMU and
        motion-prior factors indeterminate.
    shift_observations_to_nodes
        Where camera frames share a node, move each observation to the node's time
        with the unit's twist (gyroscope and velocity,
        :meth:`gaitsam.estimators.graph.GraphBuilder.at_node_time`) instead of
        letting it sit up to half the camera offset away.  Physically right, and
        cheap; on paper2021 seeds 1–3 it changed the mean RMSD by under 0.015°.
    bias_interval
        Camera nodes per bias node (1: a bias per node).
    acc_bias_prior_sigma, gyro_bias_prior_sigma
        Prior on the first bias node (m/s², rad/s).
    use_mean_angle_prior, mean_angle_sigma_deg, mean_angle_relative_variances, mean_angle_rate_hz
        Paper c1: leg joints toward θ_M with σ_i = σ · √R_θ,i per node at
        ``mean_angle_rate_hz`` nodes per second, scaled by √(rate / mean_angle_rate_hz)
        at other node rates so that the pull per second does not depend on the node
        layout (:func:`gaitsam.factors.priors.mean_angle_sigmas`).  Tuned with one
        node per capture on seeds 11–18: 10.6°, 15° and 20° gave 3.09°, 3.10° and
        3.26° mean RMSD (worst seed 4.12°, 5.03°, 5.29°); on 11–13 alone 8° and 30°
        gave 2.84° and 2.96° against 2.74° for 10.6°.  10.6° at 60 Hz is also the
        former 15° per node with a node per camera frame.
    use_knee_limit, knee_limit_deg, knee_limit_sigma_deg
        Soft limit on knee extension (OpenSim knee_angle ≤ limit).  Normal gait
        reaches 0–1° of extension; the spurious branch sits tens of degrees beyond.
        At the anatomical 0° (was 5°), the straight-leg ambiguity of stance no longer
        drifts into hyperextension: 2.51° → 2.39° mean RMSD on the tuning seeds
        11–13 (every seed better; −2° gave 2.41°).
    use_motion_prior, motion_angular_density, motion_translation_density
        White noise on acceleration: spectral densities (rad²/s³, m²/s³).  The
        angular density is loose (1600): the knee's true RMS angular acceleration
        in gait is ~45 rad/s², and a stiffer prior (5) smoothed the fast stance
        flexion away (tuning in ``scripts/accuracy_budget.py``: 5 → 400 → 1600 gave
        3.86° → 2.58° → 2.51° on seeds 11–13 with the 1° link).
    use_fourier, fourier_harmonics, fourier_node_spacing_s, fourier_angle_sigma_deg,
    fourier_translation_sigma_m, fourier_velocity_factor,
    fourier_coefficient_walk_sigma, phase_sigma, frequency_walk_sigma
        Fourier periodicity (paper Eq. 6, N_H = 4): deviations of q from the series,
        the velocity tie (σ_v = factor · σ_q), the coefficient random walk per √s,
        the phase-integration and frequency random-walk noises per √s.
    fourier_rounds
        Batch: rounds of block-coordinate descent between the trajectory and the
        series fit (:class:`SeriesFit`).
    max_iterations, lambda_initial, lambda_max, relative_tolerance
        Levenberg–Marquardt.
    window_s, window_overlap_s
        Long trials are solved in windows of at most this length, overlapping by
        this much (equal windows, handed over at mid-overlap).
    workers, min_parallel_window_s
        Windows solved at once in worker processes: 0 means every CPU this process
        may run on (``os.sched_getaffinity``), or ``$GAITSAM_SMOOTHER_WORKERS`` when
        set; 1 solves serially.  With more than one worker, a trial of at least
        ``2 × min_parallel_window_s`` is cut into at least as many windows as
        workers (no shorter than ``min_parallel_window_s``), so the window layout,
        and with it the estimate to within the windowing difference (hundredths of
        a degree on paper2021), follows the worker count: set ``workers`` explicitly
        for the same answer on every machine.  Each window initialises itself, so a
        serial and a parallel solve of the same layout agree to rounding.  Worker
        processes are forked (Linux); where fork is unavailable, or inside a
        daemonic process (a Dask worker) or a non-main thread, the windows are
        solved serially in the same layout.
    compute_covariance
        Marginal covariance of q per node (``Trajectory.q_cov``).
    lag_s, relinearize_threshold, relinearize_skip
        Online estimators only: fixed-lag window and iSAM2 relinearisation.
    """

    marker_rotation_sigma_deg: float = 3.0
    marker_position_sigma_m: float = 0.003
    marker_reference_reproj_px: float = 0.15
    marker_depth_factor: float = 4.0
    marker_kernel: str = "cauchy"
    marker_kernel_threshold: float = 1.0
    resolve_flips: bool = True
    flip_passes: int = 1
    refine_camera_extrinsics: bool = True
    camera_rotation_sigma_deg: float = 0.2
    camera_position_sigma_m: float = 0.002
    bracelet_variables: bool = False
    bracelet_rotation_sigma_deg: float = 1.0
    bracelet_position_sigma_m: float = 0.001
    link_rotation_sigma_deg: float = 1.0
    link_position_sigma_m: float = 0.01
    link_velocity_sigma_mps: float = 0.3
    use_imu: bool = True
    acc_noise_density: float = 0.02
    gyro_noise_density: float = 0.005
    acc_bias_random_walk: float = 1e-3
    gyro_bias_random_walk: float = 1e-4
    integration_sigma: float = 1e-3
    imu_max_gap_s: float = 0.05
    node_merge_tolerance_s: float = 0.010
    shift_observations_to_nodes: bool = True
    bias_interval: int = 30
    acc_bias_prior_sigma: float = 0.2
    gyro_bias_prior_sigma: float = 0.02
    use_mean_angle_prior: bool = True
    mean_angle_sigma_deg: float = 10.6
    mean_angle_rate_hz: float = 60.0
    mean_angle_relative_variances: list = field(default_factory=lambda: list(C1_RELATIVE_VARIANCES))
    use_knee_limit: bool = True
    knee_limit_deg: float = 0.0
    knee_limit_sigma_deg: float = 1.0
    use_motion_prior: bool = True
    motion_angular_density: float = 1600.0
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
    fourier_rounds: int = 3
    max_iterations: int = 30
    lambda_initial: float = 1e-3
    lambda_max: float = 1e6
    relative_tolerance: float = 1e-3
    window_s: float = 70.0
    window_overlap_s: float = 4.0
    workers: int = 0
    min_parallel_window_s: float = 20.0
    compute_covariance: bool = True
    lag_s: float = 1.0
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    # The ``[online]`` table: settings only the online smoothers read (lag of the
    # smoothed estimate, marginalisation blocks, knee-branch guard...).  Its keys are
    # checked by ``gaitsam.estimators.incremental.OnlineSettings`` when one is built.
    online: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.online, dict):
            raise ConfigError(f"online must be a table of online settings, got {self.online!r}")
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
            "mean_angle_rate_hz",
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
            "min_parallel_window_s",
            "lag_s",
        ):
            check_positive(name, getattr(self, name))
        check_positive("window_overlap_s", self.window_overlap_s, allow_zero=True)
        check_positive("relinearize_threshold", self.relinearize_threshold, allow_zero=True)
        if not self.node_merge_tolerance_s >= 0.001:
            raise ConfigError(f"node_merge_tolerance_s must be at least 0.001 s, got {self.node_merge_tolerance_s!r}")
        self.mean_angle_relative_variances = [
            float(x)
            for x in check_positive("mean_angle_relative_variances", self.mean_angle_relative_variances, length=6)
        ]
        if self.marker_kernel not in ROBUST_KERNELS:
            raise ConfigError(f"marker_kernel must be one of {ROBUST_KERNELS}, got {self.marker_kernel!r}")
        for name in (
            "bias_interval",
            "fourier_harmonics",
            "max_iterations",
            "relinearize_skip",
            "flip_passes",
            "fourier_rounds",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if not isinstance(self.workers, int) or isinstance(self.workers, bool) or self.workers < 0:
            raise ConfigError(f"workers must be 0 (every available CPU) or a positive integer, got {self.workers!r}")
        if self.window_overlap_s >= self.window_s / 2:
            raise ConfigError(
                f"window_overlap_s ({self.window_overlap_s}) must be less than half of window_s ({self.window_s})"
            )
        if self.window_overlap_s >= self.min_parallel_window_s / 2:
            raise ConfigError(
                f"window_overlap_s ({self.window_overlap_s}) must be less than half of "
                f"min_parallel_window_s ({self.min_parallel_window_s})"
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
    linearize_cpu_s: float = 0.0
    solve_cpu_s: float = 0.0


def levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    *,
    max_iterations: int = 30,
    lambda_initial: float = 1e-3,
    lambda_max: float = 1e6,
    relative_tolerance: float = 1e-5,
    links=None,
) -> tuple[gtsam.Values, gtsam.GaussianFactorGraph, LevenbergMarquardtReport]:
    """Levenberg–Marquardt on a Python-owned ``Values`` (ENGINEERING-NOTES).

    Each iteration linearises once; trial steps solve the linearised graph plus
    ``√λ·I`` damping rows on every variable, accepted when the nonlinear error
    drops (λ ÷ 10) and retried with λ × 10 otherwise.  The COLAMD ordering is
    computed once, and the damping rows once per value of λ.

    ``links`` (a :class:`gaitsam.factors.kinematic.KinematicLinkBatch`, optional)
    holds factors kept outside ``graph`` and linearised in Python: its error is added
    to the graph's and its Jacobian factors to every linearisation.

    Returns the solution, the undamped linearisation at it (for marginals) and a
    report.
    """
    report = LevenbergMarquardtReport()

    def total_error(x: gtsam.Values) -> float:
        e = graph.error(x)
        return e + links.error(x) if links is not None else e

    def linearize(x: gtsam.Values) -> gtsam.GaussianFactorGraph:
        t, c = time.perf_counter(), time.process_time()
        out = graph.linearize(x)
        if links is not None:
            links.linearize(x, out)
        report.linearize_s += time.perf_counter() - t
        report.linearize_cpu_s += time.process_time() - c
        return out

    error = total_error(values)
    report.initial_error = error
    zero = values.zeroVectors()
    key_dims = [(key, zero.at(key).size) for key in values.keys()]
    damping_rows: dict[float, gtsam.GaussianFactorGraph] = {}

    unit_noise = {dim: gtsam.noiseModel.Unit.Create(dim) for dim in {d for _, d in key_dims}}

    def damping(lam: float) -> gtsam.GaussianFactorGraph:
        if lam not in damping_rows:
            rows = gtsam.GaussianFactorGraph()
            # One matrix per dimension, shared by every key of it (the factors copy it).
            blocks = {dim: (np.sqrt(lam) * np.eye(dim), np.zeros(dim), noise) for dim, noise in unit_noise.items()}
            for key, dim in key_dims:
                rows.add(key, *blocks[dim])
            damping_rows[lam] = rows
        return damping_rows[lam]

    lam = lambda_initial
    linear = linearize(values)
    ordering = gtsam.Ordering.ColamdGaussianFactorGraph(linear)
    for iteration in range(max_iterations):
        report.iterations = iteration + 1
        improved = False
        while lam <= lambda_max:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            damped.push_back(damping(lam))
            t, c = time.perf_counter(), time.process_time()
            delta = damped.optimize(ordering)
            report.solve_s += time.perf_counter() - t
            report.solve_cpu_s += time.process_time() - c
            # A rejected step is first shortened (a cheap error evaluation) before λ
            # grows (a new solve): robust kernels and flips make full steps overshoot.
            for step in (1.0, 0.5, 0.25):
                candidate = values.retract(delta if step == 1.0 else delta.scale(step))
                new_error = total_error(candidate)
                if np.isfinite(new_error) and new_error < error:
                    break
            if np.isfinite(new_error) and new_error < error:
                decrease = (error - new_error) / max(error, 1e-300)
                values, error = candidate, new_error
                lam = max(lam / 10.0, 1e-12) if step == 1.0 else lam
                improved = True
                break
            lam *= 100.0
        if not improved:
            report.converged = True
            break
        linear = linearize(values)
        if decrease < relative_tolerance:
            report.converged = True
            break
    report.final_error = error
    report.lambda_final = lam
    return values, linear, report


def q_marginal_covariances(
    linear: gtsam.GaussianFactorGraph, k0: int, k1: int, ordering: gtsam.Ordering | None = None
) -> np.ndarray:
    """Marginal covariance of q_k for nodes ``[k0, k1)`` from a linearised window.

    One multifrontal elimination of the whole window (COLAMD unless ``ordering`` is
    given), then the covariances are recovered top-down through the Bayes tree in
    covariance form (:func:`bayes_tree_covariances`): each clique's joint covariance
    follows from its conditional and its separator's covariance, which the parent
    clique already holds.  Every clique is visited once, so the cost is that of
    about two eliminations and linear in the window, and the marginals are exact.
    ``gtsam.Marginals`` instead eliminates a clique-sized graph for every queried
    key (about 1 ms per node on paper2021; the earlier blocked sub-graphs of this
    function traded exactness for it and were still 2–3 times slower).
    """
    bayes_tree = linear.eliminateMultifrontal(
        ordering if ordering is not None else gtsam.Ordering.ColamdGaussianFactorGraph(linear)
    )
    zero = linear.gradientAtZero()
    dims = {key: zero.dim(key) for key in linear.keyVector()}
    wanted = [keys.Q(k) for k in range(k0, k1)]
    covariances = bayes_tree_covariances(bayes_tree, dims, wanted)
    return np.stack([covariances[key] for key in wanted])


def bayes_tree_covariances(bayes_tree: gtsam.GaussianBayesTree, dims: dict[int, int], wanted) -> dict[int, np.ndarray]:
    """Marginal covariances of the variables ``wanted`` from a Gaussian Bayes tree.

    A clique holds the conditional ``R x_F + S x_S = d`` (unit noise) of its frontal
    variables F on its separator S, so with ``G = −R⁻¹S``

        Σ_FF = R⁻¹R⁻ᵀ + G Σ_SS Gᵀ,    Σ_FS = G Σ_SS,

    and Σ_SS is a block of the parent clique's joint covariance (S ⊂ F_p ∪ S_p), the
    root's separator being empty.  Cliques are visited parent first; only those on a
    path from the root to a wanted variable are.  ``dims`` maps every key of the tree
    to its dimension.
    """
    from scipy.linalg.lapack import dtrtri

    wanted = set(wanted)
    # Cliques by their first frontal key: conditional, keys, parent.
    cliques: dict[int, tuple] = {}
    children: dict[int, list[int]] = {}
    roots: list[int] = []
    clique_of: dict[int, int] = {}
    for key in dims:
        clique = bayes_tree[key]
        conditional = clique.conditional()
        cid = conditional.firstFrontalKey()
        clique_of[key] = cid
        if cid in cliques:
            continue
        parent = None if clique.isRoot() else clique.parent().conditional().firstFrontalKey()
        cliques[cid] = (conditional, list(conditional.keys()), parent)
        if parent is None:
            roots.append(cid)
        else:
            children.setdefault(parent, []).append(cid)
    needed: set[int] = set()
    for key in wanted:
        cid = clique_of[key]
        while cid is not None and cid not in needed:
            needed.add(cid)
            cid = cliques[cid][2]
    out: dict[int, np.ndarray] = {}
    stack: list[tuple[int, np.ndarray | None]] = [(r, None) for r in roots if r in needed]
    while stack:
        cid, separator_cov = stack.pop()
        conditional, clique_keys, _ = cliques[cid]
        R = conditional.R()
        f = R.shape[0]
        R_inv, info = dtrtri(R, lower=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"singular conditional in the Bayes tree (clique of key {cid})")
        offsets = np.cumsum([0] + [dims[key] for key in clique_keys])
        cov = np.empty((offsets[-1], offsets[-1]))
        if offsets[-1] > f:
            G = -(R_inv @ conditional.S())
            FS = G @ separator_cov
            cov[:f, :f] = R_inv @ R_inv.T + FS @ G.T
            cov[:f, f:] = FS
            cov[f:, :f] = FS.T
            cov[f:, f:] = separator_cov
        else:
            cov[:] = R_inv @ R_inv.T
        position = {key: i for i, key in enumerate(clique_keys)}
        for i, key in enumerate(clique_keys):
            if offsets[i] >= f:
                break
            if key in wanted:
                out[key] = cov[offsets[i] : offsets[i + 1], offsets[i] : offsets[i + 1]].copy()
        for child in children.get(cid, ()):
            if child not in needed:
                continue
            child_conditional, child_keys, _ = cliques[child]
            frontal_dim, acc, index = child_conditional.R().shape[0], 0, []
            for key in child_keys:
                if acc >= frontal_dim:
                    j = position[key]
                    index.append(np.arange(offsets[j], offsets[j + 1]))
                acc += dims[key]
            index = np.concatenate(index)
            stack.append((child, cov[np.ix_(index, index)]))
    return out


class SeriesFit:
    """The Fourier series of a window (EKF-FS's state), fitted to a trajectory.

    Coefficients ``C(j)`` at coefficient nodes ``tau`` and per-node phase and
    frequency ``P(k) = [φ, ω]`` (:mod:`gaitsam.factors.fourier`).  With q and q̇
    fixed, the coefficients enter linearly and each DoF separately, so they are a
    small banded least-squares problem solved here in closed form; the phase chain
    is then refined by Levenberg–Marquardt on a graph of the ``P`` variables alone.
    Alternating this fit with the trajectory solve (block-coordinate descent)
    keeps the 162-dimensional coefficients out of the trajectory's elimination,
    which would otherwise carry them through every clique.

    Parameters
    ----------
    builder : GraphBuilder
    k0, k1 : int
        The window's nodes.
    """

    def __init__(self, builder, k0: int, k1: int) -> None:
        self.builder = builder
        self.config = builder.config
        self.k0, self.k1 = k0, k1
        self.t = builder.nodes.t[k0:k1]
        self.tau = builder.fourier_layout(k0, k1)
        self.harmonics = self.config.fourier_harmonics
        self.q_sigmas, self.v_sigmas = builder.fourier_sigmas()
        slots = [builder.fourier_slot(float(t), self.tau) for t in self.t]
        self.slot = np.array([j for j, _ in slots])
        self.weight = np.array([w for _, w in slots])
        self.coefficients_: np.ndarray | None = None
        self.phase_: np.ndarray | None = None

    def initialise(self, q: np.ndarray, v: np.ndarray) -> SeriesFit:
        """Frequency from the hips' spectrum, phase ``ω (t − t₀)``, then coefficients."""
        from gaitsam.estimators.graph import gait_frequency

        omega = gait_frequency(self.t, q)
        self.phase_ = np.column_stack([omega * (self.t - self.t[0]), np.full(self.t.size, omega)])
        self.fit_coefficients(q, v)
        return self

    def _design(self) -> tuple[np.ndarray, np.ndarray]:
        """Rows of q and q̇ on the stacked coefficients of one DoF (n × nb·(J+1))."""
        from gaitsam.factors import fourier

        nb = 1 + 2 * self.harmonics
        m = nb * self.tau.size
        Aq = np.zeros((self.t.size, m))
        Av = np.zeros((self.t.size, m))
        for i, (j, w) in enumerate(zip(self.slot, self.weight)):
            b0, b1, _ = fourier.basis(self.phase_[i, 0], self.harmonics)
            omega = self.phase_[i, 1]
            Aq[i, j * nb : (j + 1) * nb] = (1 - w) * b0
            Aq[i, (j + 1) * nb : (j + 2) * nb] = w * b0
            Av[i, j * nb : (j + 1) * nb] = (1 - w) * omega * b1
            Av[i, (j + 1) * nb : (j + 2) * nb] = w * omega * b1
        return Aq, Av

    def fit_coefficients(self, q: np.ndarray, v: np.ndarray) -> None:
        """Closed-form coefficients given the phase (the coefficient walk as a regulariser)."""
        cfg = self.config
        nb = 1 + 2 * self.harmonics
        J = self.tau.size
        Aq, Av = self._design()
        f2 = cfg.fourier_velocity_factor**2
        data = Aq.T @ Aq + Av.T @ Av / f2
        walk = np.zeros((nb * J, nb * J))
        for j in range(J - 1):
            dt = self.tau[j + 1] - self.tau[j]
            D = np.zeros((nb, nb * J))
            D[:, j * nb : (j + 1) * nb] = -np.eye(nb)
            D[:, (j + 1) * nb : (j + 2) * nb] = np.eye(nb)
            walk += D.T @ D / (cfg.fourier_coefficient_walk_sigma**2 * dt)
        ridge = 1e-9 * np.eye(nb * J)
        C = np.empty((J, nb, N_DOF))
        for sigma in np.unique(self.q_sigmas):
            dofs = np.flatnonzero(self.q_sigmas == sigma)
            lhs = data / sigma**2 + walk + ridge
            rhs = (Aq.T @ q[:, dofs] + Av.T @ v[:, dofs] / f2) / sigma**2
            C[:, :, dofs] = np.linalg.solve(lhs, rhs).reshape(J, nb, dofs.size)
        self.coefficients_ = C.reshape(J, nb * N_DOF)

    def coefficients_at(self, i: int) -> np.ndarray:
        j, w = self.slot[i], self.weight[i]
        return (1 - w) * self.coefficients_[j] + w * self.coefficients_[j + 1]

    def fit_phase(self, q: np.ndarray, v: np.ndarray) -> None:
        """Phase and frequency per node by LM on the P chain, coefficients fixed."""
        from gaitsam.factors import fourier, priors

        cfg = self.config
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        sig = np.concatenate([self.q_sigmas, self.v_sigmas])
        for i in range(self.t.size):
            k = self.k0 + i
            graph.add(fourier.phase_only_factor(k, q[i], v[i], self.coefficients_at(i), self.harmonics, sig))
            values.insert(keys.P(k), self.phase_[i].copy())
            if i + 1 < self.t.size:
                graph.add(fourier.phase_factor(k, self.t[i + 1] - self.t[i], cfg.phase_sigma, cfg.frequency_walk_sigma))
        graph.add(priors.vector_prior(keys.P(self.k0), self.phase_[0], np.array([1.0, 2.0])))
        values, _, _ = levenberg_marquardt(graph, values, max_iterations=10)
        self.phase_ = np.stack([values.atVector(keys.P(self.k0 + i)) for i in range(self.t.size)])

    def update(self, q: np.ndarray, v: np.ndarray) -> SeriesFit:
        """One block-coordinate round: phase, then coefficients, for a new trajectory."""
        self.fit_phase(q, v)
        self.fit_coefficients(q, v)
        return self

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """q and q̇ of the series at the window's nodes, each (n, 18)."""
        from gaitsam.factors import fourier

        nb = 1 + 2 * self.harmonics
        q = np.empty((self.t.size, N_DOF))
        v = np.empty((self.t.size, N_DOF))
        for i in range(self.t.size):
            b0, b1, _ = fourier.basis(self.phase_[i, 0], self.harmonics)
            c = self.coefficients_at(i).reshape(nb, N_DOF)
            q[i] = b0 @ c
            v[i] = self.phase_[i, 1] * (b1 @ c)
        return q, v


WORKERS_ENV = "GAITSAM_SMOOTHER_WORKERS"
"""Environment variable that sets the worker count when ``SmootherConfig.workers`` is 0
(e.g. ``1`` inside a process pool that already keeps every core busy)."""


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask, not the machine's core count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_workers(workers: int) -> int:
    """The worker count of a config's ``workers``: itself when positive, else the
    environment's ``$GAITSAM_SMOOTHER_WORKERS`` or every available CPU."""
    if workers > 0:
        return workers
    env = os.environ.get(WORKERS_ENV, "").strip()
    if env:
        try:
            value = int(env)
        except ValueError:
            raise ConfigError(f"${WORKERS_ENV} must be a positive integer, got {env!r}") from None
        if value < 1:
            raise ConfigError(f"${WORKERS_ENV} must be a positive integer, got {env!r}")
        return value
    return available_cpus()


def _can_fork() -> bool:
    """Worker processes can be forked here: Linux, not a daemon (Dask workers are), main thread."""
    import multiprocessing
    import sys
    import threading

    return (
        sys.platform.startswith("linux")
        and "fork" in multiprocessing.get_all_start_methods()
        and not multiprocessing.current_process().daemon
        and threading.current_thread() is threading.main_thread()
    )


@dataclass
class WindowSolution:
    """What solving one window returns: plain arrays, so that it crosses process boundaries
    (GTSAM objects do not pickle).  ``q``, ``v`` and ``q_cov`` cover the kept nodes
    ``[keep0, keep1)`` only."""

    keep0: int
    keep1: int
    q: np.ndarray
    v: np.ndarray
    q_cov: np.ndarray | None
    diagnostics: dict
    flips_resolved: int
    cpu_s: float


def solve_window(builder, k0: int, k1: int, keep0: int, keep1: int) -> WindowSolution:
    """Build, solve and (optionally) marginalise the window ``[k0, k1)`` of ``builder``'s session.

    The window initialises itself (inverse geometry from its first seen node), so
    windows are independent and may be solved in any order or at once.
    """
    cfg = builder.config
    flips_before = builder.flips_resolved_
    t_window, c_window = time.perf_counter(), time.process_time()
    Q0, V0 = builder.initial_trajectory(k0, k1)
    fit = SeriesFit(builder, k0, k1).initialise(Q0, V0) if cfg.use_fourier else None
    window = builder.build(k0, k1, Q0, V0, series=None if fit is None else fit.series(), batched_links=True)
    t_built, c_built = time.perf_counter(), time.process_time()
    passes = cfg.flip_passes if cfg.resolve_flips else 1
    if fit is not None:
        passes = max(passes, cfg.fourier_rounds)
    iterations = 0
    values = window.values
    for p in range(passes):
        if p > 0:
            if fit is not None:
                fit.update(*BatchSmoother._trajectory(values, k0, k1))
            series = None if fit is None else fit.series()
            window = builder.build(k0, k1, Q0, V0, estimate=values, series=series, batched_links=True)
        values, linear, report = levenberg_marquardt(
            window.graph,
            window.values,
            links=window.links,
            # Later passes start from a converged solution: a few steps suffice.
            max_iterations=cfg.max_iterations if p == 0 else max(3, cfg.max_iterations // 5),
            lambda_initial=cfg.lambda_initial,
            lambda_max=cfg.lambda_max,
            relative_tolerance=cfg.relative_tolerance,
        )
        iterations += report.iterations
    report.iterations = iterations
    t_solved, c_solved = time.perf_counter(), time.process_time()
    q, v = BatchSmoother._trajectory(values, keep0, keep1)
    q_cov = None
    if cfg.compute_covariance:
        q_cov = q_marginal_covariances(linear, k0, k1)[keep0 - k0 : keep1 - k0]
    t_end, c_end = time.perf_counter(), time.process_time()
    diagnostics = {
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
        "covariance_s": t_end - t_solved,
        # CPU seconds of the process that solved the window (the machine is shared: wall time is noisy).
        "build_cpu_s": c_built - c_window,
        "solve_cpu_s": c_solved - c_built,
        "linearize_cpu_s": report.linearize_cpu_s,
        "sparse_solve_cpu_s": report.solve_cpu_s,
        "covariance_cpu_s": c_end - c_solved,
        "factors": int(window.graph.size()) + (len(window.links) if window.links is not None else 0),
        "variables": int(window.values.size()),
        "pid": os.getpid(),
    }
    return WindowSolution(
        keep0=keep0,
        keep1=keep1,
        q=q,
        v=v,
        q_cov=q_cov,
        diagnostics=diagnostics,
        flips_resolved=builder.flips_resolved_ - flips_before,
        cpu_s=c_end - c_window,
    )


# The builder that forked workers inherit (set by the parent just before the pool forks;
# a GraphBuilder holds GTSAM and Pinocchio objects, which do not pickle).
_FORKED_BUILDER = None


def _solve_forked_window(span: tuple[int, int, int, int]) -> WindowSolution:
    from threadpoolctl import threadpool_limits

    # The workers already fill the CPUs: a BLAS thread pool in each would only oversubscribe them.
    with threadpool_limits(limits=1, user_api="blas"):
        return solve_window(_FORKED_BUILDER, *span)


class BatchSmoother(Estimator):
    """Offline factor-graph smoother of a whole trial (Levenberg–Marquardt).

    Parameters
    ----------
    config : SmootherConfig, optional

    Attributes
    ----------
    windows_ : list of dict
        Per window: node range, LM report, timings (CPU seconds of the process that
        solved it), the solving process id.
    builder_ : GraphBuilder
        The graph builder of the last session (flip counts, node table).

    Notes
    -----
    The factor graph of DESIGN.md ("The factor graph"); the paper's EKF models
    (Mallat et al. 2021, Eq. 3–7) become its motion prior and Fourier factors.
    Windows are solved in parallel worker processes when ``config.workers`` allows
    (see :class:`SmootherConfig`).
    """

    name = "batch"

    def __init__(self, config: SmootherConfig | None = None) -> None:
        self.config = config if config is not None else SmootherConfig()

    def estimate(self, session) -> Trajectory:
        """Smooth ``session`` and return its :class:`Trajectory` (with ``q_cov``)."""
        from gaitsam.estimators.graph import GraphBuilder

        cfg = self.config
        t_start, c_start = time.perf_counter(), time.process_time()
        session, cameras_report = self._refine_cameras(session)
        builder = GraphBuilder(session, cfg)
        self.builder_ = builder
        nodes = builder.nodes
        n = len(nodes)
        workers = resolve_workers(cfg.workers)
        spans = self._windows(nodes.t, workers)
        processes = min(workers, len(spans)) if _can_fork() else 1
        solutions = self._solve_parallel(builder, spans, processes) if processes > 1 else None
        if solutions is None:
            processes = 1
            solutions = [solve_window(builder, *span) for span in spans]
        q = np.empty((n, N_DOF))
        v = np.empty((n, N_DOF))
        q_cov = np.full((n, N_DOF, N_DOF), np.nan) if cfg.compute_covariance else None
        for sol in solutions:
            q[sol.keep0 : sol.keep1] = sol.q
            v[sol.keep0 : sol.keep1] = sol.v
            if q_cov is not None:
                q_cov[sol.keep0 : sol.keep1] = sol.q_cov
        self.windows_ = [sol.diagnostics for sol in solutions]
        if processes > 1:
            builder.flips_resolved_ += sum(sol.flips_resolved for sol in solutions)
        wall = time.perf_counter() - t_start
        # CPU of this process plus that of the workers' window solves.
        cpu = time.process_time() - c_start + (sum(sol.cpu_s for sol in solutions) if processes > 1 else 0.0)
        diagnostics = {
            "wall_time_s": wall,
            "cpu_time_s": cpu,
            "frames_per_s": n / wall if wall > 0 else float("nan"),
            "windows": len(spans),
            "workers": processes,
            "iterations": int(sum(w["iterations"] for w in self.windows_)),
            "converged": bool(all(w["converged"] for w in self.windows_)),
            "final_error": float(sum(w["final_error"] for w in self.windows_)),
            "flips_resolved": int(builder.flips_resolved_),
            "camera_extrinsics": cameras_report,
        }
        return Trajectory(t=nodes.t.copy(), q=q, v=v, q_cov=q_cov, method=self.name or "batch", diagnostics=diagnostics)

    def _refine_cameras(self, session) -> tuple:
        """The session with its cameras' relative extrinsic error removed, and a report.

        The session is returned unchanged, with the reason in the report, where the
        refinement does not apply (it is an improvement, never a reason to fail).
        """
        from gaitsam.vision.extrinsics import ExtrinsicRefinement, ExtrinsicRefinementError, refine_session_cameras

        cfg = self.config
        if not cfg.refine_camera_extrinsics:
            return session, {"applied": False, "reason": "refine_camera_extrinsics = false"}
        if len(session.markers.camera_names()) < 2:
            return session, {"applied": False, "reason": "one camera"}
        refinement = ExtrinsicRefinement(
            rotation_sigma_deg=cfg.camera_rotation_sigma_deg,
            position_sigma_m=cfg.camera_position_sigma_m,
            marker_rotation_sigma_deg=cfg.marker_rotation_sigma_deg,
            marker_position_sigma_m=cfg.marker_position_sigma_m,
            depth_factor=cfg.marker_depth_factor,
            reference_reproj_px=cfg.marker_reference_reproj_px,
        )
        try:
            refined, result = refine_session_cameras(session, refinement)
        except ExtrinsicRefinementError as exc:
            warnings.warn(f"camera extrinsics not refined: {exc}", stacklevel=3)
            return session, {"applied": False, "reason": str(exc)}
        return refined, {"applied": True, **result.report}

    @staticmethod
    def _solve_parallel(builder, spans, processes: int) -> list[WindowSolution] | None:
        """Solve ``spans`` in ``processes`` forked workers (longest windows first).

        Returns None, with a warning, when the workers cannot be started or die (no
        memory to fork, a killed worker): the caller then solves the same windows
        serially.  An exception raised by a window's solve propagates unchanged.
        """
        import concurrent.futures
        import multiprocessing
        import warnings
        from concurrent.futures.process import BrokenProcessPool

        # Imported once here rather than once per worker (0.7 s: the initial trajectory's filter).
        import scipy.signal  # noqa: F401

        global _FORKED_BUILDER
        _FORKED_BUILDER = builder
        order = sorted(range(len(spans)), key=lambda i: spans[i][0] - spans[i][1])
        try:
            context = multiprocessing.get_context("fork")
            with concurrent.futures.ProcessPoolExecutor(max_workers=processes, mp_context=context) as pool:
                futures = {i: pool.submit(_solve_forked_window, spans[i]) for i in order}
                return [futures[i].result() for i in range(len(spans))]
        except (BrokenProcessPool, OSError) as e:
            warnings.warn(
                f"batch smoother: worker processes failed ({e!r}); solving the windows serially", stacklevel=3
            )
            return None
        finally:
            _FORKED_BUILDER = None

    @staticmethod
    def _trajectory(values: gtsam.Values, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        q = np.stack([values.atVector(keys.Q(k)) for k in range(k0, k1)])
        v = np.stack([values.atVector(keys.V(k)) for k in range(k0, k1)])
        return q, v

    def _windows(self, t: np.ndarray, workers: int = 1) -> list[tuple[int, int, int, int]]:
        """Windows ``(k0, k1, keep0, keep1)``: solve ``[k0, k1)``, keep ``[keep0, keep1)``.

        The fewest equal windows of at most ``window_s`` that overlap by
        ``window_overlap_s``; with ``workers`` > 1, at least ``workers`` windows when
        the trial allows windows of ``min_parallel_window_s``.  Consecutive windows
        hand over at the middle of their overlap, where both are far from their own
        edges.
        """
        cfg = self.config
        n = t.size
        duration = float(t[-1] - t[0])
        overlap = cfg.window_overlap_s
        count = 1 if duration <= cfg.window_s else int(np.ceil((duration - overlap) / (cfg.window_s - overlap)))
        if workers > 1:
            # Windows of length L overlapping by o cover count·L − (count − 1)·o.
            fit = int((duration - overlap) // (cfg.min_parallel_window_s - overlap))
            count = max(count, min(workers, fit))
        if count <= 1:
            return [(0, n, 0, n)]
        step = (duration - overlap) / count
        starts = t[0] + step * np.arange(count)
        # One index per hand-over, shared by the window that ends and the one that starts there.
        handover = [int(np.searchsorted(t, s + step + 0.5 * overlap, side="left")) for s in starts[:-1]]
        spans = []
        for i, s in enumerate(starts):
            k0 = int(np.searchsorted(t, s, side="left"))
            k1 = n if i == count - 1 else int(np.searchsorted(t, s + step + overlap, side="right"))
            keep0 = 0 if i == 0 else handover[i - 1]
            keep1 = n if i == count - 1 else handover[i]
            spans.append((k0, k1, keep0, keep1))
        return spans
