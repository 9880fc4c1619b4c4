"""`SmootherConfig`: every switch and weight of the factor-graph smoothers, one section per table.

The batch smoother, ``isam2`` and ``fixed-lag`` read the same config: one section per
factor family, each defined beside its family in :mod:`gaitsam.factors` (and the
node layout beside :mod:`gaitsam.estimators.nodes`), plus the two solvers' own
sections here.  In TOML every section is a table::

    [marker]
    position_sigma_m = 0.003
    [motion]
    enabled = false
    [fourier]
    enabled = true

Angles are in degrees and lengths in metres in the config only (the names say so);
each section converts its values to SI and GTSAM noise once.  The shipped presets
(``gaitsam/configs/<method>.toml``) are complete, commented examples.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from gaitsam.config import ConfigError, check_bool, check_count, check_positive, check_positive_fields
from gaitsam.estimators.nodes import NodeConfig
from gaitsam.factors.bracelet import BraceletConfig
from gaitsam.factors.camera import CameraConfig
from gaitsam.factors.fourier import FourierConfig
from gaitsam.factors.imu import ImuConfig
from gaitsam.factors.kinematic import LinkConfig
from gaitsam.factors.marker import MarkerConfig
from gaitsam.factors.priors import KneeLimitConfig, MeanAngleConfig, MotionConfig
from gaitsam.factors.stance import StanceConfig

BATCH_STARTS = ("inverse-geometry", "ekf-ca", "ekf-fs")


@dataclass
class BatchConfig:
    """``[batch]``: the offline solver (Levenberg–Marquardt over windows, marginals).

    Attributes
    ----------
    max_iterations, lambda_initial, lambda_max, relative_tolerance
        Levenberg–Marquardt (:func:`gaitsam.estimators.lm.levenberg_marquardt`).
    window_s, window_overlap_s
        Long trials are solved in windows of at most this length, overlapping by this
        much (equal windows, handed over at mid-overlap).  A worker's memory is that
        of its window (about 0.22 MB a node): 32 s keeps a long trial's windows as
        long as the two of a 60 s trial on two workers, so a 10-minute trial needs
        little more memory than a minute's.
    workers, min_parallel_window_s
        Windows solved at once in worker processes: 0 means every CPU this process may
        run on, or ``$GAITSAM_SMOOTHER_WORKERS`` when set; 1 solves serially.  With
        more than one worker, a trial of at least ``2 × min_parallel_window_s`` is cut
        into at least as many windows as workers, so the window layout, and with it
        the estimate to within the windowing difference (hundredths of a degree on
        paper2021), follows the worker count: set ``workers`` explicitly for the same
        answer on every machine (:mod:`gaitsam.estimators.windows`).
    compute_covariance
        Marginal covariance of q per node (``Trajectory.q_cov``).
    start
        Where Levenberg–Marquardt starts (:mod:`gaitsam.estimators.initial`):
        ``"inverse-geometry"``, each node's observed unit poses solved for q and
        smoothed; or a forward pass of a filter over the trial, ``"ekf-ca"`` (EKF-CA
        with the project's tuned noise, ``configs/ekf-ca-tuned.toml``) or ``"ekf-fs"``
        (the paper's EKF-FS), with inverse geometry for any window the filter does not
        cover plausibly.  Per-node inverse geometry cannot tell a flexed knee from
        one held near extension by a calibration error, and holds an occluded leg at
        θ_M; a filter carries the motion through both, and the optimum it leads to is
        closer to the truth.
    """

    max_iterations: int = 30
    lambda_initial: float = 1e-3
    lambda_max: float = 1e6
    relative_tolerance: float = 1e-3
    window_s: float = 32.0
    window_overlap_s: float = 4.0
    workers: int = 0
    min_parallel_window_s: float = 20.0
    compute_covariance: bool = True
    start: str = "ekf-ca"

    def __post_init__(self) -> None:
        check_count("batch.max_iterations", self.max_iterations)
        if self.start not in BATCH_STARTS:
            raise ConfigError(f"batch.start must be one of {', '.join(BATCH_STARTS)}, got {self.start!r}")
        check_positive_fields(
            self, ("lambda_initial", "lambda_max", "relative_tolerance", "window_s", "min_parallel_window_s"), "batch."
        )
        check_positive("batch.window_overlap_s", self.window_overlap_s, allow_zero=True)
        check_count("batch.workers", self.workers, minimum=0)
        check_bool("batch.compute_covariance", self.compute_covariance)
        if self.window_overlap_s >= self.window_s / 2:
            raise ConfigError(
                f"batch.window_overlap_s ({self.window_overlap_s}) must be less than half of "
                f"batch.window_s ({self.window_s})"
            )
        if self.window_overlap_s >= self.min_parallel_window_s / 2:
            raise ConfigError(
                f"batch.window_overlap_s ({self.window_overlap_s}) must be less than half of "
                f"batch.min_parallel_window_s ({self.min_parallel_window_s})"
            )


PYTHON_FACTOR_FORMS = ("relinearize", "custom")


@dataclass
class OnlineConfig:
    """``[online]``: the incremental solvers (``isam2``, ``fixed-lag``).

    Attributes
    ----------
    lag_s
        Fixed-lag window (rounded up to whole blocks of ``marginalize_every_s``).
    smoothed_lag_s
        Age of a node at which its smoothed estimate is released (``pop_smoothed``);
        for the fixed-lag smoother at most ``lag_s``.
    marginalize_every_s
        Fixed-lag smoother: variables are time-stamped in blocks of this length, so
        that a whole block is marginalised at once (each marginalisation re-eliminates
        the window: 11 ms per frame with a 1 s lag when done at every frame).
    python_factors
        How the Python residuals (kinematic link, knee limit, Fourier, markers with
        variable transforms) reach iSAM2: ``relinearize`` linearises them here and
        swaps the linearisation whenever the estimate moves it by more than
        ``relinearize_threshold`` (at most every ``relinearize_skip`` frames, within
        ``relinearize_horizon_s`` of the newest node); ``custom`` hands them over as
        ``CustomFactor``s, which iSAM2 relinearises itself.
    relinearize_threshold, relinearize_skip, relinearize_horizon_s
        When a variable has moved far enough from its linearisation point to be
        linearised again (per component, rad or m), how often it is checked, and how
        far back (the swapped residuals).
    relinearize_recent_threshold
        The Python residuals' threshold inside the horizon; a node leaving it is
        checked once more against ``relinearize_threshold``.  Most of a node's moves
        happen while it is recent, and each swap costs a linearisation and an update
        that re-eliminates the tree down to that node: a coarse threshold there and a
        fine one at the end keeps the final estimate and saves most of the swaps
        (seed 1, 20 s: 5860 → 2044 nodes linearised again, CPU 22.6 → 18.2 s run
        alternately).  Final / filtered RMSD, 30 s, against 0.01 throughout: seeds 1–3
        2.848/3.753/2.982° / 3.013/3.839/3.181° against 2.854/3.742/2.972° /
        3.075/3.870/3.233°; held out 21–23 2.956/3.078/2.863° / 3.110/3.200/2.950°
        against 2.945/3.074/2.857° / 3.135/3.246/2.959°.  0.05 throughout saved 35 %
        but lost 0.03–0.05° of the final estimate (0.21° on an ideal session).
    newest_iterations, newest_threshold
        Gauss-Newton steps on a new node before its filtered estimate is read: after the
        first, its Python residuals are linearised again (when it moved further than
        ``newest_threshold``) and the update repeated on them alone.  1 reads the
        estimate after one linearisation at the prediction.  Each extra step costs about
        as much CPU as the update itself (its back-substitution spans the window), so it
        is taken only for a node the update moved by more than 0.05 (rad or m): 13–19 %
        of the nodes, with the filtered RMSD of a step on every node (seeds 1–3, 30 s:
        3.075/3.870/3.233° against 3.081/3.861/3.228° and 3.130/3.956/3.303° with one
        step; held out 21–23: 3.135/3.246/2.959° against 3.130/3.241/2.941° and
        3.204/3.320/3.048°).
    relinearize_builtin, relinearize_builtin_threshold
        Let iSAM2 relinearise the built-in factors (marker poses, IMU preintegration)
        too, when a unit pose, velocity, bias, bracelet or camera variable moved by more
        than ``relinearize_builtin_threshold`` (checked every ``relinearize_skip``
        updates).  Without it they stay linearised where each node was predicted: on a
        real-motion trial (the Motion Analysis C3D, seeds 1–5), where the c1 prior
        pulls q and with it the unit poses away from the markers' poses, the fixed-lag
        smoother's final RMSD was 5.89° against the batch's 4.74°; with it, 4.95°.  On
        paper2021 (30 s, seeds 1–3) the final estimate is unchanged (2.853/3.758/2.979°
        against 2.848/3.753/2.982°), the filtered one better (2.953/3.841/3.078°
        against 3.013/3.839/3.181°), at no more CPU; held out 21–23: 2.942/3.081/2.860°
        final, 3.098/3.202/2.949° filtered, against 2.956/3.078/2.863° and
        3.110/3.200/2.950°.
    wildfire_threshold
        iSAM2's back-substitution stops where the update falls below this.
    filtered_std
        Marginal standard deviation of the filtered q (one covariance query per frame).
    knee_branch_margin_deg
        The predicted knee of a new node is kept flexed by at least this much (OpenSim
        knee_angle ≤ −margin), so that the first linearisation cannot cross the
        straight leg onto the hyperextended mirror branch; None turns the guard off.
    """

    lag_s: float = 1.0
    smoothed_lag_s: float = 0.5
    marginalize_every_s: float = 1.0
    python_factors: str = "relinearize"
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    relinearize_horizon_s: float = 0.25
    relinearize_recent_threshold: float = 0.05
    newest_iterations: int = 2
    newest_threshold: float = 0.05
    relinearize_builtin: bool = True
    relinearize_builtin_threshold: float = 0.05
    wildfire_threshold: float = 0.01
    filtered_std: bool = False
    knee_branch_margin_deg: float | None = 2.0

    def __post_init__(self) -> None:
        check_positive_fields(self, ("lag_s",), "online.")
        check_positive_fields(
            self,
            (
                "smoothed_lag_s",
                "marginalize_every_s",
                "relinearize_threshold",
                "relinearize_horizon_s",
                "relinearize_recent_threshold",
                "relinearize_builtin_threshold",
                "newest_threshold",
                "wildfire_threshold",
            ),
            "online.",
            allow_zero=True,
        )
        check_count("online.relinearize_skip", self.relinearize_skip)
        check_count("online.newest_iterations", self.newest_iterations)
        check_bool("online.filtered_std", self.filtered_std)
        check_bool("online.relinearize_builtin", self.relinearize_builtin)
        if self.python_factors not in PYTHON_FACTOR_FORMS:
            raise ConfigError(
                f"online.python_factors must be one of {PYTHON_FACTOR_FORMS}, got {self.python_factors!r}"
            )
        if self.knee_branch_margin_deg is not None:
            check_positive("online.knee_branch_margin_deg", self.knee_branch_margin_deg, allow_zero=True)


RENAMED_FIELDS: dict[str, str] = {
    "marker_rotation_sigma_deg": "marker.rotation_sigma_deg",
    "marker_position_sigma_m": "marker.position_sigma_m",
    "marker_reference_reproj_px": "marker.reference_reproj_px",
    "marker_depth_factor": "marker.depth_factor",
    "marker_kernel": "marker.kernel",
    "marker_kernel_threshold": "marker.kernel_threshold",
    "resolve_flips": "marker.resolve_flips",
    "flip_passes": "marker.flip_passes",
    "refine_camera_extrinsics": "camera.refine",
    "camera_rotation_sigma_deg": "camera.rotation_sigma_deg",
    "camera_position_sigma_m": "camera.position_sigma_m",
    "bracelet_variables": "bracelet.variables",
    "bracelet_rotation_sigma_deg": "bracelet.rotation_sigma_deg",
    "bracelet_position_sigma_m": "bracelet.position_sigma_m",
    "link_rotation_sigma_deg": "link.rotation_sigma_deg",
    "link_position_sigma_m": "link.position_sigma_m",
    "link_velocity_sigma_mps": "link.velocity_sigma_mps",
    "use_imu": "imu.enabled",
    "acc_noise_density": "imu.acc_noise_density",
    "gyro_noise_density": "imu.gyro_noise_density",
    "acc_bias_random_walk": "imu.acc_bias_random_walk",
    "gyro_bias_random_walk": "imu.gyro_bias_random_walk",
    "integration_sigma": "imu.integration_sigma",
    "imu_max_gap_s": "imu.max_gap_s",
    "node_merge_tolerance_s": "nodes.merge_tolerance_s",
    "shift_observations_to_nodes": "nodes.shift_observations",
    "bias_interval": "imu.bias_interval",
    "acc_bias_prior_sigma": "imu.acc_bias_prior_sigma",
    "gyro_bias_prior_sigma": "imu.gyro_bias_prior_sigma",
    "use_mean_angle_prior": "mean_angle.enabled",
    "mean_angle_sigma_deg": "mean_angle.sigma_deg",
    "mean_angle_rate_hz": "mean_angle.rate_hz",
    "mean_angle_relative_variances": "mean_angle.relative_variances",
    "use_knee_limit": "knee_limit.enabled",
    "knee_limit_deg": "knee_limit.limit_deg",
    "knee_limit_sigma_deg": "knee_limit.sigma_deg",
    "use_motion_prior": "motion.enabled",
    "motion_angular_density": "motion.angular_density",
    "motion_translation_density": "motion.translation_density",
    "use_fourier": "fourier.enabled",
    "fourier_harmonics": "fourier.harmonics",
    "fourier_node_spacing_s": "fourier.node_spacing_s",
    "fourier_angle_sigma_deg": "fourier.angle_sigma_deg",
    "fourier_translation_sigma_m": "fourier.translation_sigma_m",
    "fourier_velocity_factor": "fourier.velocity_factor",
    "fourier_coefficient_walk_sigma": "fourier.coefficient_walk_sigma",
    "phase_sigma": "fourier.phase_sigma",
    "frequency_walk_sigma": "fourier.frequency_walk_sigma",
    "fourier_rounds": "fourier.rounds",
    "max_iterations": "batch.max_iterations",
    "lambda_initial": "batch.lambda_initial",
    "lambda_max": "batch.lambda_max",
    "relative_tolerance": "batch.relative_tolerance",
    "window_s": "batch.window_s",
    "window_overlap_s": "batch.window_overlap_s",
    "workers": "batch.workers",
    "min_parallel_window_s": "batch.min_parallel_window_s",
    "compute_covariance": "batch.compute_covariance",
    "lag_s": "online.lag_s",
    "relinearize_threshold": "online.relinearize_threshold",
    "relinearize_skip": "online.relinearize_skip",
}
"""The flat fields of SmootherConfig before its sections (gaitsam 0.1 configs) and where each lives now (``section.field``),
so that an old config file or ``--set`` gets the new spelling in its error."""


@dataclass
class SmootherConfig:
    """Every switch and weight of the factor-graph smoothers (batch and online).

    Loadable from TOML with :func:`gaitsam.estimators.base.load_config`, one table per
    section; each section's fields are documented on its class.

    Attributes
    ----------
    nodes : NodeConfig
    marker : gaitsam.factors.marker.MarkerConfig
    bracelet : gaitsam.factors.bracelet.BraceletConfig
    camera : gaitsam.factors.camera.CameraConfig
    imu : gaitsam.factors.imu.ImuConfig
    link : gaitsam.factors.kinematic.LinkConfig
    mean_angle : gaitsam.factors.priors.MeanAngleConfig
    knee_limit : gaitsam.factors.priors.KneeLimitConfig
    motion : gaitsam.factors.priors.MotionConfig
    fourier : gaitsam.factors.fourier.FourierConfig
    stance : gaitsam.factors.stance.StanceConfig
    batch : BatchConfig
    online : OnlineConfig
    """

    nodes: NodeConfig = field(default_factory=NodeConfig)
    marker: MarkerConfig = field(default_factory=MarkerConfig)
    bracelet: BraceletConfig = field(default_factory=BraceletConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    mean_angle: MeanAngleConfig = field(default_factory=MeanAngleConfig)
    knee_limit: KneeLimitConfig = field(default_factory=KneeLimitConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    fourier: FourierConfig = field(default_factory=FourierConfig)
    stance: StanceConfig = field(default_factory=StanceConfig)
    batch: BatchConfig = field(default_factory=BatchConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)

    # Read by gaitsam.config: an old flat field's error names its new place.
    renamed_fields: ClassVar[dict[str, str]] = RENAMED_FIELDS

    def __post_init__(self) -> None:
        if not (self.motion.enabled or self.fourier.enabled):
            raise ConfigError(
                "enable motion.enabled or fourier.enabled: without either the joint velocities are not defined"
            )
