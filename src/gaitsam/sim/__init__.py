"""Synthetic VIMU treadmill sessions with known truth.

Public API
----------
``simulate_session(preset="paper2021", *, duration=60.0, seed=1, name=None) -> Session``
    ``preset`` is ``"ideal"``, ``"paper2021"``, ``"hard"``, a path to a preset TOML
    (copy one from ``gaitsam/presets/`` and edit it) or a :class:`SimConfig`.
    Deterministic for a seed.

``load_preset(preset) -> SimConfig``, ``SimConfig``, ``PRESETS``
    The configuration, one dataclass per TOML table.

``Simulator(config, seed=1).simulate(duration)``
    The same, keeping the intermediate objects (``gait_``, ``setup_``,
    ``true_subject_``) for inspection.

What a simulated :class:`~gaitsam.session.Session` holds
---------------------------------------------------------
- ``imu[unit]``: IMU samples at ``imu.rate_hz`` on the IMU clock (the reference
  clock: true time), intrinsically *calibrated* (or raw with ``imu.stream = "raw"``;
  both streams are in the truth);
- ``markers``: marker observations per camera on the camera clock (true capture time
  + ``clock.imu_to_camera_offset`` + drift + jitter), poses in R0 through the calibrated
  camera extrinsics, with the IPPE alternative and the noisy corners;
- ``subject``: the *calibrated* subject (the truth plus the preset's calibration
  errors; identical to the truth for ``ideal``);
- ``cameras``: calibrated camera poses; ``belt_speed``; ``imu_to_camera_offset``
  (as a time-offset calibration reports it, or None);
- ``truth``: ``t`` (the IMU times), ``q`` (N, 18), ``subject`` (the true subject) and
  ``sensors``, a dict of arrays:

  - ``v``, ``a`` (N, 18): exact q̇, q̈ (chain rule of the Fourier motion, no finite
    differences);
  - per unit ``<unit>__w_T_unit``, ``__w_T_imu`` (N, 4, 4), ``__w_v_imu`` (N, 3),
    ``__gyro``, ``__acc`` (noise-free IMU signals of the artefact-perturbed unit,
    equal to ``LowerLimbModel(truth.subject).imu_measurements(q, v, a, unit)`` when
    the soft-tissue artefact is off), ``__{acc,gyro}_raw``, ``__*_white_noise``,
    ``__{acc,gyro}_calibrated``, ``__*_bias_walk``, ``__*_saturated``, true and calibrated intrinsics
    ``__*_M``, ``__*_b``, ``__*_M_calibrated``, ``__*_b_calibrated``;
  - per camera ``camera__<cam>__w_T_camera`` (true pose), ``__camera_matrix``,
    ``__image_size``, ``__frame``, ``__t_true`` (true capture times of kept frames),
    ``__t_recorded`` (their timestamps on the camera clock);
  - per marker row (same order as ``markers``): ``markers__t_true``,
    ``markers__true_position``, ``markers__true_quaternion`` (true marker pose at
    capture; :func:`true_marker_poses` gives them as 4×4), ``markers__flipped``,
    ``markers__blur_px`` (corner travel during the exposure);
  - ``anthropometry__height``, ``__pelvis_width`` (inter-ASIS), ``__pelvis_depth``
    (ASIS–PSIS) of the true subject (m), the hip centres following ``hjc_method``;
  - ``belt_speed``, ``imu_to_camera_offset`` (true, at t = 0), ``clock_drift_ppm``, ``right_heel_strikes`` (true
    times), ``phase`` (gait phase at the IMU times, rad, 0 = right heel strike).

Modules, one stage each: :mod:`.motion` (real gait → treadmill walking),
:mod:`.anthropometry` (true and calibrated subject), :mod:`.sta` (soft-tissue
artefact), :mod:`.sensors` (true unit, marker and IMU kinematics), :mod:`.imu` (IMU
errors), :mod:`.cameras` (detection and pose errors), :mod:`.config` (presets),
:mod:`.simulate` (assembly), and :mod:`.from_markers`, where a real marker trial
replaces the model as the motion and multibody kinematics on its markers is the truth.
"""

from gaitsam.sim.config import PRESETS, SimConfig, SimConfigError, load_config, load_preset
from gaitsam.sim.simulate import Simulator, simulate_session, true_marker_poses

__all__ = [
    "PRESETS",
    "SimConfig",
    "SimConfigError",
    "Simulator",
    "load_config",
    "load_preset",
    "simulate_session",
    "true_marker_poses",
]
