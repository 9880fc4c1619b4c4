"""Plausibility before certification: checks on what goes in and on what comes out.

Three levels, each returning messages that name the file (or unit, camera,
coordinate), the value found, what was expected and the fix:

- :func:`imu_unit_problems` and :func:`marker_unit_problems` hold for *any* session
  (a walking trial, a static calibration posture, a unit waved for its clock
  offset): units that cannot be right (an accelerometer in g, milli-g or cm/s², a
  gyroscope in deg/s, an IMU clock in milliseconds, marker positions in millimetres).
  :meth:`gaitsam.session.Session.load` refuses them.
- :func:`check_inputs` holds for a walking trial about to be estimated: every unit
  seen by a camera, IMU and camera clocks that overlap, no stuck IMU, the sacrum
  within a leg's length of the heels, accelerometers that agree with the markers on
  where gravity is (which catches scalar-last quaternions), a trial long enough.
  ``problems`` are impossible inputs, refused before the estimation; ``warnings``
  are degraded ones (an IMU covering 2 of 10 s), printed and written to the
  results folder's ``diagnostics.json``.
- :func:`check_outputs` holds for an estimate before it is certified ``COMPLETE``:
  finite coordinates inside anatomical ranges, and a model that follows the markers.
  A result that fails is written but flagged (:mod:`gaitsam.results`).

Every threshold is a named constant below, with the figures it was set from: the
valid simulated presets (``ideal``, ``paper2021``, ``hard``, seeds 1–3, and the
shipped sample) pass every check with no warning, and each malformed input of
issue 19 (``tests/corpus``) is refused or flagged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gaitsam.conventions import (
    ACC_UNITS,
    COORDINATE_NAMES,
    GRAVITY_MAGNITUDE,
    GYRO_UNITS,
    N_DOF,
    ROTATION_INDICES,
    quat_to_matrix,
)

# =========================================================================== thresholds
GYRO_DEG_S_THRESHOLD = 35.0
"""rad/s: a 99th-percentile |gyro| above this (2000 °/s) means the file is in °/s.
Heel angular rates in gait peak near 10 rad/s (presets: 99th percentile 7.5–8.5)."""
SACRUM_GYRO_DEG_S_THRESHOLD = 12.0
"""rad/s: the same for the sacrum of a walking trial (presets: 99th percentile 0.8–1.0 rad/s;
in deg/s a slow walker's 0.3 rad/s reads 17)."""
ACC_IN_G_RANGE = (0.5, 2.0)
"""A median |acc| in this range (instead of ≈ 9.81) means the file is in g."""
ACC_NO_GRAVITY_MAX = 0.5
"""A median |acc| below this (m/s²) means gravity was removed ("free acceleration")."""
ACC_MEDIAN_RANGE = (3.0, 40.0)
"""m/s²: the median |acc| of any recording (9.81 at rest; presets in gait 9.8–13.9)."""
IMU_RATE_RANGE_HZ = (10.0, 5000.0)
"""IMU sample rates gaitsam can use; a clock in milliseconds reads 0.1 Hz for 100 Hz."""
CAMERA_RATE_RANGE_HZ = (5.0, 1000.0)
"""Camera frame rates (presets: 59.3–60.5 Hz)."""
MARKER_MEDIAN_DISTANCE_MAX_M = 50.0
"""A marker seen by a lab camera lies within metres of R0's origin; a median distance
beyond this means positions in millimetres or centimetres."""
SACRUM_HEEL_RANGE_M = (0.3, 2.0)
"""Median sacrum-to-heel marker distance of a walking trial (presets: 0.92–1.04 m)."""
GRAVITY_ANGLE_WARN_DEG = 50.0
GRAVITY_ANGLE_MAX_DEG = 75.0
"""Median angle between the measured specific force and the gravity the markers predict
in the IMU frame (presets: 10–28°; swapped quaternion order 130–170°)."""
GRAVITY_CHECK_MIN_FRAMES = 30
MIN_CAMERA_FRAMES = 2
MIN_TRIAL_S = 1.0
"""Shortest trial that can be estimated (s of camera frames)."""
SHORT_TRIAL_S = 5.0
"""Below this, few or no strides are detected: a warning."""
IMU_COVERAGE_WARN = 0.9
"""Warn when an IMU covers less than this fraction of the cameras' time span."""
STUCK_RUN_WARN_S = 0.5
"""Warn when all six IMU channels repeat the same value for this long (presets: never twice)."""
OCCLUSION_WARN = 0.5
"""Warn when a unit is unseen in more than this fraction of camera frames (presets: ≤ 25 %)."""

# Anatomical ranges of the estimate (degrees, OpenSim signs; metres for the pelvis
# translations).  Generous: they bound what a human joint can do, not normal gait.
PLAUSIBLE_RANGES: dict[str, tuple[float, float]] = {
    "pelvis_tilt": (-90.0, 90.0),
    "pelvis_list": (-90.0, 90.0),
    "pelvis_rotation": (-1080.0, 1080.0),  # three turns of an overground walk
    "pelvis_tx": (-1000.0, 1000.0),
    "pelvis_ty": (-0.5, 3.0),  # pelvis height above R0's floor
    "pelvis_tz": (-1000.0, 1000.0),
    **{
        f"{name}_{side}": bounds
        for side in ("r", "l")
        for name, bounds in (
            ("hip_flexion", (-60.0, 150.0)),
            ("hip_adduction", (-70.0, 70.0)),
            ("hip_rotation", (-90.0, 90.0)),
            ("knee_angle", (-170.0, 30.0)),
            ("ankle_angle", (-80.0, 80.0)),
            ("subtalar_angle", (-80.0, 80.0)),
        )
    },
}
MARKER_RESIDUAL_MAX_M = 0.5
"""Flag an estimate whose forward kinematics misses a unit's observed central marker by
more than this (median over the trial): half a leg's length, it does not follow them.
Batch and EKF-FS on the presets: 0.3–4.3 cm; EKF-CA at the paper's V_opt: 11–73 cm."""
MARKER_RESIDUAL_WARN_M = 0.1
"""Warn above this median residual (a degraded estimate)."""


@dataclass
class CheckReport:
    """What a check found: ``problems`` refuse (or flag), ``warnings`` degrade."""

    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    measured: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def as_dict(self) -> dict:
        return {"problems": list(self.problems), "warnings": list(self.warnings), "measured": self.measured}


class InputCheckError(ValueError):
    """Inputs that cannot be estimated; ``problems`` lists why, each with the fix."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


# =========================================================================== any session
def _rate(t: np.ndarray) -> float | None:
    dt = np.diff(np.asarray(t, dtype=float))
    dt = dt[np.isfinite(dt) & (dt > 0)]
    return float(1.0 / np.median(dt)) if dt.size else None


def _clock_hint(rate: float, low: float, high: float) -> str:
    for factor, unit in ((1e3, "milliseconds"), (1e6, "microseconds"), (1e9, "nanoseconds")):
        if low <= rate * factor <= high:
            return f"t looks like {unit}: divide t by {factor:g}"
    return "t must be in seconds"


def imu_unit_problems(file: str, t: np.ndarray, acc: np.ndarray, gyro: np.ndarray, lines: np.ndarray) -> list[str]:
    """Units an IMU stream of any session cannot have: g, milli-g, deg/s, a clock not in seconds.

    ``lines`` are the file lines of the samples (for the messages).  Non-finite
    values are left to the format checks.
    """
    problems: list[str] = []
    if t.size < 2:
        return [f"{file}: line 2: {t.size} sample(s); an IMU stream needs at least two samples, or drop the unit"]
    gyro_norm = np.linalg.norm(gyro, axis=1)
    acc_norm = np.linalg.norm(acc, axis=1)
    if np.isfinite(gyro_norm).all() and np.percentile(gyro_norm, 99) > GYRO_DEG_S_THRESHOLD:
        i = int(np.argmax(gyro_norm))
        problems.append(
            f"{file}: line {lines[i]}: gyro looks like deg/s, not the declared {GYRO_UNITS}: 99th percentile "
            f"|gyro| = {np.percentile(gyro_norm, 99):.1f} > {GYRO_DEG_S_THRESHOLD} rad/s (largest here, "
            f"{gyro_norm[i]:.1f}); multiply gyro_x/y/z by pi/180"
        )
    if np.isfinite(acc_norm).all():
        median = float(np.median(acc_norm))
        i = int(np.argmin(np.abs(acc_norm - median)))
        if ACC_IN_G_RANGE[0] <= median <= ACC_IN_G_RANGE[1]:
            problems.append(
                f"{file}: line {lines[i]}: acc looks like g, not the declared {ACC_UNITS}: median |acc| = "
                f"{median:.3f} instead of about {GRAVITY_MAGNITUDE}; multiply acc_x/y/z by {GRAVITY_MAGNITUDE}"
            )
        elif median < ACC_NO_GRAVITY_MAX:
            problems.append(
                f"{file}: line {lines[i]}: median |acc| = {median:.3f} m/s², so gravity seems removed; the "
                "accelerometer columns must be the raw specific force (gravity included, about 9.81 at rest)"
            )
        elif not ACC_MEDIAN_RANGE[0] <= median <= ACC_MEDIAN_RANGE[1]:
            ratio = median / GRAVITY_MAGNITUDE
            if 70 <= ratio <= 200:
                hint = "milli-g (multiply acc_x/y/z by 0.00981) or cm/s² (multiply by 0.01)"
            elif 700 <= ratio <= 2000:
                hint = "mm/s² (multiply acc_x/y/z by 0.001)"
            else:
                hint = "a unit that is not m/s²"
            problems.append(
                f"{file}: line {lines[i]}: median |acc| = {median:.4g}, not the declared {ACC_UNITS} (about "
                f"{GRAVITY_MAGNITUDE} at rest, 9-14 in walking): it looks like {hint}"
            )
    rate = _rate(t)
    if rate is not None and not IMU_RATE_RANGE_HZ[0] <= rate <= IMU_RATE_RANGE_HZ[1]:
        problems.append(
            f"{file}: line 3: the IMU rate is {rate:.4g} Hz (median interval of t), outside "
            f"{IMU_RATE_RANGE_HZ[0]:g}–{IMU_RATE_RANGE_HZ[1]:g} Hz; {_clock_hint(rate, *IMU_RATE_RANGE_HZ)}"
        )
    return problems


def marker_unit_problems(file: str, t: np.ndarray, camera: np.ndarray, position: np.ndarray) -> list[str]:
    """Units the marker stream of any session cannot have: positions not in metres, a clock not in seconds."""
    problems: list[str] = []
    finite = np.isfinite(position).all(axis=1)
    if finite.any():
        distance = float(np.median(np.linalg.norm(position[finite], axis=1)))
        if distance > MARKER_MEDIAN_DISTANCE_MAX_M:
            hint = "millimetres: divide" if distance > 5e3 else "centimetres or millimetres: divide"
            factor = "1000" if distance > 5e3 else "100 (cm) or 1000 (mm)"
            problems.append(
                f"{file}: px, py, pz: the markers lie a median {distance:.4g} from R0's origin, where a camera "
                f"sees metres; positions look like {hint} px, py, pz by {factor}"
            )
    for cam in np.unique(camera):
        frames = np.unique(t[camera == cam])
        rate = _rate(frames)
        if rate is not None and frames.size >= 3 and not CAMERA_RATE_RANGE_HZ[0] <= rate <= CAMERA_RATE_RANGE_HZ[1]:
            problems.append(
                f"{file}: camera {str(cam)!r}: the frame rate is {rate:.4g} Hz (median interval of t), outside "
                f"{CAMERA_RATE_RANGE_HZ[0]:g}–{CAMERA_RATE_RANGE_HZ[1]:g} Hz; "
                f"{_clock_hint(rate, *CAMERA_RATE_RANGE_HZ)}"
            )
    return problems


# =========================================================================== walking trials
def _file(session: Any, role: str, default: str) -> str:
    files = getattr(session, "source_files", {}) or {}
    return str(files.get(role, default))


def check_inputs(session: Any) -> CheckReport:
    """Checks of a walking trial before it is estimated (see the module docstring).

    Returns a :class:`CheckReport`; its ``problems`` mean the trial cannot be
    estimated (callers raise :class:`InputCheckError`), its ``warnings`` that the
    estimate will be degraded.
    """
    report = CheckReport()
    markers = session.markers
    markers_file = _file(session, "markers", "markers.csv")
    frame_times = np.unique(markers.t[np.isfinite(markers.t)]) if len(markers) else np.zeros(0)
    captures = np.unique(markers.frame).size if len(markers) else 0
    if captures == 0 and session.imu:
        _check_imu_only(session, markers_file, report)
        return report
    if captures < MIN_CAMERA_FRAMES:
        report.problems.append(
            f"{markers_file}: {captures} camera frame(s); a trial needs at least {MIN_CAMERA_FRAMES} "
            f"(and {MIN_TRIAL_S:g} s) of marker observations"
        )
        return report
    cam_start, cam_end = float(frame_times[0]), float(frame_times[-1])
    span = cam_end - cam_start
    report.measured["camera_span_s"] = span
    if span < MIN_TRIAL_S:
        report.problems.append(
            f"{markers_file}: the camera frames span {span:.3g} s; a trial needs at least {MIN_TRIAL_S:g} s"
        )
        return report
    if span < SHORT_TRIAL_S:
        report.warnings.append(
            f"{markers_file}: the trial lasts {span:.1f} s; below {SHORT_TRIAL_S:g} s few or no strides are found"
        )
    _check_units_seen(session, markers_file, report)
    for unit, stream in session.imu.items():
        _check_imu_stream(session, unit, stream, cam_start, cam_end, report)
    _check_distances(session, markers_file, report)
    for unit in session.imu:
        _check_gravity(session, unit, report)
    _check_frozen_cameras(markers, markers_file, report)
    return report


def _check_imu_only(session: Any, markers_file: str, report: CheckReport) -> None:
    """A trial without any camera frame (no markers.csv, or cameras that saw nothing): the
    IMUs, the kinematic chain and the gait priors alone (docs/live-lab.md, "Without cameras")."""
    spans = [(float(s.t[0]), float(s.t[-1])) for s in session.imu.values() if len(s.t) > 1]
    if not spans or max(b - a for a, b in spans) < MIN_TRIAL_S:
        report.problems.append(
            f"{markers_file}: no camera frame, and the IMU streams last under {MIN_TRIAL_S:g} s; nothing to estimate"
        )
        return
    start, end = min(a for a, _ in spans), max(b for _, b in spans)
    report.measured["camera_span_s"] = 0.0
    report.warnings.append(
        f"{markers_file}: no camera frame; estimated from the IMUs alone: joint angles about 3 times less accurate "
        "and the pelvis's position in R0 unobserved (docs/live-lab.md, Without cameras)"
    )
    for unit, stream in session.imu.items():
        _check_imu_stream(session, unit, stream, start, end, report)  # each stream against the others' span
        _check_gravity(session, unit, report)


def _check_units_seen(session: Any, markers_file: str, report: CheckReport) -> None:
    markers = session.markers
    all_frames = np.unique(markers.frame)
    n_frames = int(markers.frame.max() - markers.frame.min() + 1) if all_frames.size else 0
    for unit in session.imu:
        seen = np.unique(markers.frame[markers.unit == unit]).size
        if seen == 0:
            report.problems.append(
                f"{markers_file}: unit {unit!r} is never seen by any camera; its segment cannot be estimated "
                "— check its marker ids and bracelet, or drop it from session.toml [units] names"
            )
        elif n_frames and 1.0 - seen / n_frames > OCCLUSION_WARN:
            report.warnings.append(
                f"{markers_file}: unit {unit!r} is unseen in {100 * (1 - seen / n_frames):.0f} % of the camera "
                "frames; its segment rests on its IMU alone there"
            )


def _longest_run(same: np.ndarray) -> int:
    """Length of the longest run of True in a boolean array."""
    if not same.any():
        return 0
    padded = np.concatenate([[False], same, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return int((edges[1::2] - edges[::2]).max())


def _check_imu_stream(
    session: Any, unit: str, stream: Any, cam_start: float, cam_end: float, report: CheckReport
) -> None:
    file = _file(session, f"imu/{unit}", f"imu_{unit}.csv")
    t = np.asarray(stream.t, dtype=float)
    if t.size < 2:
        report.problems.append(f"{file}: {t.size} sample(s); an IMU stream needs at least two")
        return
    overlap = min(cam_end, float(t[-1])) - max(cam_start, float(t[0]))
    span = cam_end - cam_start
    if overlap <= 0:
        report.problems.append(
            f"{file}: the IMU samples ({t[0]:.6g}–{t[-1]:.6g} s) never overlap the camera frames "
            f"({cam_start:.6g}–{cam_end:.6g} s); put both on one clock (t in seconds from the same start)"
        )
        return
    coverage = overlap / span
    report.measured[f"imu_coverage/{unit}"] = coverage
    if coverage < IMU_COVERAGE_WARN:
        report.warnings.append(
            f"{file}: the IMU covers {overlap:.1f} s of the {span:.1f} s the cameras saw ({100 * coverage:.0f} %); "
            "outside it the estimate rests on the markers alone"
        )
    samples = np.column_stack([stream.acc, stream.gyro])
    same = np.all(np.diff(samples, axis=0) == 0, axis=1)
    rate = _rate(t) or 100.0
    if same.all():
        report.problems.append(
            f"{file}: all {t.size} samples are identical ({samples[0].tolist()}): the IMU is stuck or the "
            "stream is a placeholder; record it again or drop the unit"
        )
        return
    run = _longest_run(same)
    if run / rate >= STUCK_RUN_WARN_S:
        report.warnings.append(
            f"{file}: all six channels repeat one value for {run / rate:.2f} s ({run + 1} samples): the IMU "
            "stalled there (a real IMU always has noise)"
        )
    names = ("acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z")
    dead = [names[k] for k in range(6) if np.all(samples[:, k] == samples[0, k])]
    if dead:
        report.warnings.append(f"{file}: {', '.join(dead)} never change{'s' * (len(dead) == 1)}: a dead axis?")
    if unit == "sacrum":
        p99 = float(np.percentile(np.linalg.norm(stream.gyro, axis=1), 99))
        if p99 > SACRUM_GYRO_DEG_S_THRESHOLD:
            report.problems.append(
                f"{file}: gyro looks like deg/s, not {GYRO_UNITS}: the sacrum turns at a 99th percentile "
                f"{p99:.1f} rad/s in this walk, where gait gives about 1; multiply gyro_x/y/z by pi/180"
            )


def _central(session: Any, unit: str) -> Any:
    obs = session.markers.for_unit(unit)
    return obs.select(obs.role == "central")


def _check_distances(session: Any, markers_file: str, report: CheckReport) -> None:
    if "sacrum" not in session.imu:
        return
    sacrum = _central(session, "sacrum")
    for heel in ("heel_r", "heel_l"):
        if heel not in session.imu:
            continue
        other = _central(session, heel)
        key_s = np.char.add(sacrum.camera.astype(str), np.char.mod("#%d", sacrum.frame))
        key_h = np.char.add(other.camera.astype(str), np.char.mod("#%d", other.frame))
        _, i_s, i_h = np.intersect1d(key_s, key_h, return_indices=True)
        if i_s.size < 3:
            continue
        d = float(np.median(np.linalg.norm(sacrum.position[i_s] - other.position[i_h], axis=1)))
        report.measured[f"sacrum_{heel}_distance_m"] = d
        low, high = SACRUM_HEEL_RANGE_M
        if d > 50 * high:
            report.problems.append(
                f"{markers_file}: the sacrum and {heel} markers are a median {d:.4g} apart, where a leg is about "
                "1 m: positions look like millimetres (divide px, py, pz by 1000) or centimetres (by 100)"
            )
        elif not low <= d <= 5 * high:
            report.problems.append(
                f"{markers_file}: the sacrum and {heel} markers are a median {d:.3g} m apart; a leg is about 1 m: "
                "check the units of px, py, pz and which marker belongs to which unit"
            )
        elif not low <= d <= high:
            report.warnings.append(
                f"{markers_file}: the sacrum and {heel} markers are a median {d:.2f} m apart, outside "
                f"{low}–{high} m for a walking adult"
            )


def _gravity_angles(rotations: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Angle (deg) between measured specific force and the IMU-frame "up" of ``rotations`` (w_R_imu)."""
    up = np.einsum("nji,j->ni", rotations, np.array([0.0, 1.0, 0.0]))  # w_R_imuᵀ · Y
    norm = np.linalg.norm(acc, axis=1)
    cos = np.einsum("ni,ni->n", acc, up) / np.where(norm > 0, norm, np.nan)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _check_gravity(session: Any, unit: str, report: CheckReport) -> None:
    """The accelerometer and the central marker's orientation must agree on where "up" is."""
    placement = session.subject.units.get(unit)
    if placement is None:
        return
    obs = _central(session, unit)
    stream = session.imu[unit]
    inside = (obs.t >= stream.t[0]) & (obs.t <= stream.t[-1]) & np.isfinite(obs.quaternion).all(axis=1)
    if inside.sum() < GRAVITY_CHECK_MIN_FRAMES:
        return
    obs = obs.select(inside)
    acc = np.column_stack([np.interp(obs.t, stream.t, stream.acc[:, k]) for k in range(3)])
    unit_R_imu = np.asarray(placement.unit_T_imu, dtype=float)[:3, :3]
    as_written = np.nanmedian(_gravity_angles(quat_to_matrix(obs.quaternion) @ unit_R_imu, acc))
    report.measured[f"gravity_angle_deg/{unit}"] = float(as_written)
    if as_written <= GRAVITY_ANGLE_WARN_DEG:
        return
    file = _file(session, "markers", "markers.csv")
    scalar_last = obs.quaternion[:, [3, 0, 1, 2]]
    swapped = np.nanmedian(_gravity_angles(quat_to_matrix(scalar_last) @ unit_R_imu, acc))
    if as_written > GRAVITY_ANGLE_MAX_DEG and swapped < GRAVITY_ANGLE_WARN_DEG:
        report.problems.append(
            f"{file}: unit {unit!r}: the quaternions look scalar-last (x, y, z, w): read as written, the markers "
            f"put gravity a median {as_written:.0f}° from what the accelerometer measures, read scalar-last "
            f"{swapped:.0f}°; write qw,qx,qy,qz with the scalar first"
        )
    elif as_written > GRAVITY_ANGLE_MAX_DEG:
        report.problems.append(
            f"{file}: unit {unit!r}: the markers and the IMU disagree on where gravity is (median "
            f"{as_written:.0f}° apart): check the quaternion columns, the IMU's axes and the subject's unit_T_imu"
        )
    else:
        report.warnings.append(
            f"{file}: unit {unit!r}: the markers and the IMU put gravity a median {as_written:.0f}° apart "
            f"(walking trials: 10–30°); check the subject's unit_T_imu calibration"
        )


def _check_frozen_cameras(markers: Any, markers_file: str, report: CheckReport) -> None:
    for camera in markers.camera_names():
        obs = markers.for_camera(camera)
        frames, first = np.unique(obs.frame, return_index=True)
        if frames.size < 3:
            continue
        # A frozen camera repeats the same poses frame after frame: compare each frame's first row.
        rows = np.column_stack([obs.position[first], obs.quaternion[first]])
        same = np.all(np.diff(rows, axis=0) == 0, axis=1)
        rate = _rate(obs.t[first]) or 60.0
        run = _longest_run(same)
        if run / rate >= STUCK_RUN_WARN_S:
            report.warnings.append(
                f"{markers_file}: camera {camera!r} repeats the same marker pose for {run / rate:.2f} s "
                f"({run + 1} frames): a frozen video?"
            )


def require_estimable(session: Any) -> CheckReport:
    """:func:`check_inputs`, raising :class:`InputCheckError` when the trial cannot be estimated."""
    report = check_inputs(session)
    if report.problems:
        raise InputCheckError(report.problems)
    return report


# =========================================================================== estimates
def marker_residuals(trajectory: Any, session: Any) -> dict[str, np.ndarray]:
    """Distance (m) from each observed central marker to its unit's forward kinematics, per unit.

    The estimate is interpolated (linearly, per coordinate) to the observation times
    inside its time span.
    """
    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(session.subject)
    out: dict[str, np.ndarray] = {}
    t = np.asarray(trajectory.t, dtype=float)
    for unit in session.imu:
        obs = _central(session, unit)
        obs = obs.select((obs.t >= t[0]) & (obs.t <= t[-1]))
        if not len(obs):
            continue
        times, inverse = np.unique(obs.t, return_inverse=True)
        q = np.column_stack([np.interp(times, t, trajectory.q[:, j]) for j in range(N_DOF)])
        predicted = model.unit_poses_batch(q, unit)[:, :3, 3]
        out[unit] = np.linalg.norm(predicted[inverse] - obs.position, axis=1)
    return out


def check_outputs(trajectory: Any, session: Any) -> CheckReport:
    """Checks of an estimate before it is certified; ``problems`` flag it (see the module docstring)."""
    report = CheckReport()
    q = np.asarray(trajectory.q, dtype=float)
    if q.shape[0] < 2:
        report.problems.append(f"the estimate has {q.shape[0]} sample(s); a trial gives at least two")
        return report
    bad = ~np.isfinite(q)
    if bad.any():
        names = sorted({COORDINATE_NAMES[j] for j in np.flatnonzero(bad.any(axis=0))})
        report.problems.append(
            f"the estimate is NaN or infinite in {bad.any(axis=1).sum()} sample(s) ({', '.join(names)})"
        )
        return report
    shown = q.copy()
    shown[:, ROTATION_INDICES] = np.degrees(q[:, ROTATION_INDICES])
    for j, name in enumerate(COORDINATE_NAMES):
        low, high = PLAUSIBLE_RANGES[name]
        lo, hi = float(shown[:, j].min()), float(shown[:, j].max())
        if lo < low or hi > high:
            unit = " m" if j not in set(ROTATION_INDICES.tolist()) else "°"
            worst = lo if lo < low else hi
            k = int(np.argmin(shown[:, j]) if lo < low else np.argmax(shown[:, j]))
            report.problems.append(
                f"{name} reaches {worst:.6g}{unit} at t = {float(trajectory.t[k]):.3f} s, outside the anatomical "
                f"range {low:g} to {high:g}{unit}: not a human motion"
            )
    try:
        residuals = marker_residuals(trajectory, session)
    except (ValueError, KeyError) as e:  # a subject without that unit's placement: nothing to compare
        report.warnings.append(f"marker residuals not computed ({e})")
        residuals = {}
    for unit, d in residuals.items():
        median = float(np.median(d))
        report.measured[f"marker_residual_median_m/{unit}"] = median
        if median > MARKER_RESIDUAL_MAX_M:
            report.problems.append(
                f"the model misses unit {unit}'s central marker by a median {100 * median:.1f} cm "
                f"(more than {100 * MARKER_RESIDUAL_MAX_M:g} cm): the estimate does not follow the markers"
            )
        elif median > MARKER_RESIDUAL_WARN_M:
            report.warnings.append(
                f"the model misses unit {unit}'s central marker by a median {100 * median:.1f} cm "
                f"(the batch smoother: under 5 cm on simulated trials): a degraded estimate"
            )
    return report


__all__ = [
    "CheckReport",
    "InputCheckError",
    "check_inputs",
    "check_outputs",
    "imu_unit_problems",
    "marker_residuals",
    "marker_unit_problems",
    "require_estimable",
]
