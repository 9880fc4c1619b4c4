"""EKF-CA and EKF-FS on sessions with a known truth (paper Eq. 4–8).

Short sessions are built here from the model itself: forward kinematics of a
smooth periodic q(t) gives the marker poses (60 Hz) and
:meth:`LowerLimbModel.imu_measurements` the IMU signals (100 Hz), so the truth
is exact.  The "ideal" configurations set R to the (zero) sensor noise level
and a weak c1: the paper's defaults are tuned for real sensors, whose c1 pull
biases a noise-free estimate by design.
"""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX as CI
from gaitsam.conventions import MARKER_ROLES, THETA_M, pose_to_position_quat
from gaitsam.estimators.base import load_config
from gaitsam.estimators.ekf_ca import ConstantAcceleration, EkfCa, EkfCaConfig
from gaitsam.estimators.ekf_common import wrap_angle
from gaitsam.estimators.ekf_fs import EkfFs, EkfFsConfig, FourierSeries, series_time_basis
from gaitsam.estimators.ekf_kinematics import KinematicPredictor
from gaitsam.estimators.ekf_rows import RowVariances, build_rows
from gaitsam.estimators.registry import make_estimator
from gaitsam.gait.metrics import joint_errors
from gaitsam.model import LowerLimbModel
from gaitsam.series import fourier_basis
from gaitsam.session import ImuStream, MarkerObservations, Session, SessionTruth
from gaitsam.sim import simulate_session
from gaitsam.subject import Subject

STRIDE_HZ = 0.9

IDEAL_CA = dict(
    q_theta=1e-5,
    q_theta_dot=1e-2,
    q_theta_ddot=10.0,
    r_p=1e-6,
    r_q=1e-6,
    r_a=1e-3,
    r_omega=1e-4,
    r_theta=[1e4] * 6,
    knee_extension_limit_deg=0.0,
    knee_limit_std_deg=0.1,
)
# N_H = 8: the ideal preset's gait (OpenSim gait2392) needs more than the paper's 4 harmonics
# for sub-degree accuracy (scripts/harmonic_selection.py).
IDEAL_FS = dict(n_harmonics=8, q=1e-4, r=1e-5, r_theta=[1e3] * 6, knee_extension_limit_deg=0.0, knee_limit_std_deg=0.1)
# During an occlusion the leg leans on its IMU and the c1 pull: less trusted IMU, paper's R_θ ratios.
OCCLUSION_CA = {**IDEAL_CA, "r_a": 1.0, "r_omega": 0.1, "r_theta": [1, 1, 1, 10, 1, 10]}
OCCLUSION_FS = {**IDEAL_FS, "n_harmonics": 4, "q": 1e-3, "r": 1e-3}


def gait_like(t: np.ndarray):
    """A smooth periodic q(t), q̇, q̈ with gait-like amplitudes (legs in anti-phase)."""
    w = 2 * np.pi * STRIDE_HZ
    t = np.atleast_1d(t)[:, None]
    base = THETA_M.copy()
    base[CI["pelvis_ty"]] = 0.95
    base[[CI["knee_angle_r"], CI["knee_angle_l"]]] = np.deg2rad(-30.0)
    amp = np.zeros(18)
    amp[[CI["hip_flexion_r"], CI["hip_flexion_l"]]] = np.deg2rad(20.0)
    amp[[CI["knee_angle_r"], CI["knee_angle_l"]]] = np.deg2rad(25.0)
    amp[[CI["ankle_angle_r"], CI["ankle_angle_l"]]] = np.deg2rad(10.0)
    amp[CI["pelvis_ty"]] = 0.02
    amp[CI["pelvis_tilt"]] = np.deg2rad(2.0)
    phase = np.zeros(18)
    phase[12:] = np.pi
    wq = np.full(18, w)
    wq[CI["pelvis_ty"]] = 2 * w
    arg = wq * t + phase
    return base + amp * np.sin(arg), amp * wq * np.cos(arg), -amp * wq**2 * np.sin(arg)


def make_session(duration: float, *, occluded: tuple[str, float, float] | None = None, flip_quaternions=False):
    subject = Subject()
    model = LowerLimbModel(subject)
    t_imu = np.arange(0.0, duration, 0.01)
    Q, V, A = gait_like(t_imu)
    imu = {}
    for unit in subject.units:
        g = np.array([np.concatenate(model.imu_measurements(q, v, a, unit)) for q, v, a in zip(Q, V, A)])
        imu[unit] = ImuStream(t_imu, g[:, 3:], g[:, :3])
    t_cam = np.arange(0.0, duration, 1.0 / 60.0)
    Qc = gait_like(t_cam)[0]
    rows: dict[str, list] = {
        k: [] for k in ("t", "frame", "camera", "unit", "role", "marker_id", "position", "quaternion")
    }
    for k, (t, q) in enumerate(zip(t_cam, Qc)):
        for unit in subject.units:
            if occluded and occluded[0] == unit and occluded[1] <= t < occluded[2]:
                continue
            for role in MARKER_ROLES:
                p, quat = pose_to_position_quat(model.marker_pose(q, unit, role))
                if flip_quaternions and (k + len(role)) % 2:
                    quat = -quat
                for key, value in zip(rows, (t, k, "cam0", unit, role, 0, p, quat)):
                    rows[key].append(value)
    markers = MarkerObservations(**{k: np.asarray(v) for k, v in rows.items()})
    return Session(imu=imu, markers=markers, subject=subject, truth=SessionTruth(t_cam, Qc))


@pytest.fixture(scope="module")
def session4():
    return make_session(4.0)


@pytest.fixture(scope="module")
def ideal_session():
    return simulate_session("ideal", duration=3.0, seed=1)


def without_unit(session: Session, unit: str, t0: float, t1: float) -> Session:
    """The session with every marker of ``unit`` removed in [t0, t1): a full occlusion."""
    obs = session.markers
    keep = ~((obs.unit == unit) & (obs.t >= t0) & (obs.t < t1))
    return Session(imu=session.imu, markers=obs.select(keep), subject=session.subject, truth=session.truth)


def _errors(traj, session, skip=1.0):
    return joint_errors(traj.t, traj.q, session.truth.t, session.truth.q, skip_s=skip)


@pytest.mark.parametrize(
    ("cls", "config_cls", "overrides"), [(EkfCa, EkfCaConfig, IDEAL_CA), (EkfFs, EkfFsConfig, IDEAL_FS)]
)
def test_filters_converge_to_the_truth_on_ideal_data(ideal_session, cls, config_cls, overrides):
    est = cls(load_config(config_cls, None, {**overrides, "track_residuals": True}))
    traj = est.estimate(ideal_session)
    err = _errors(traj, ideal_session)
    assert err["mean_angle_rmsd_deg"] < 0.5
    assert err["mean_translation_rmsd_cm"] < 0.5
    assert traj.q_cov.shape == (traj.t.size, 18, 18)
    assert np.all(np.diagonal(traj.q_cov, axis1=1, axis2=2) > 0)
    d = traj.diagnostics
    assert d["nis"].shape == d["step_t"].shape and np.isfinite(d["nis"]).mean() > 0.99
    assert d["innovation_rms_by_kind"].shape == (d["step_t"].size, len(d["innovation_kinds"]))
    for unit in ("sacrum", "heel_r", "heel_l"):
        assert d[f"residual_p_{unit}_rms"] < 0.01  # posterior tracking of the marker positions (m)
        assert d[f"residual_gyro_{unit}"].shape[1] == 4  # t + 3 axes


def test_paper_defaults_run_and_stay_bounded(session4):
    """The paper's own tunings run on this data; the EKF-FS stays within a few degrees."""
    fs = make_estimator("ekf-fs").estimate(session4)
    assert _errors(fs, session4)["mean_angle_rmsd_deg"] < 5.0
    ca = make_estimator("ekf-ca", overrides={"stepping": "camera"}).estimate(session4)
    assert np.all(np.isfinite(ca.q))
    assert fs.method == "ekf-fs" and ca.method == "ekf-ca"


@pytest.mark.parametrize(
    ("cls", "config_cls", "overrides", "occlusion"),
    [
        (EkfCa, EkfCaConfig, OCCLUSION_CA, "hold"),
        (EkfCa, EkfCaConfig, OCCLUSION_CA, "drop"),
        (EkfFs, EkfFsConfig, OCCLUSION_FS, "hold"),
        pytest.param(EkfFs, EkfFsConfig, OCCLUSION_FS, "drop", marks=pytest.mark.slow),
    ],
)
def test_full_occlusion_of_a_unit_for_seconds_does_not_diverge(cls, config_cls, overrides, occlusion):
    """A heel unit unseen for 3 s (all three markers): the filter coasts on the IMU and c1,
    stays finite and bounded, and tracks the unit's markers again once they are back.

    Through the gap the leg drifts (tens of degrees: the IMU alone does not hold a 6-DoF
    leg); after it, the EKF-CA may settle on another inverse-kinematics solution of the same
    heel pose (hip rotated by 180°, or the hyperextended knee), which the squared c1 pull
    cannot undo; it then tracks the markers but not the angles (reported in the benchmark).
    """
    session = without_unit(simulate_session("ideal", duration=6.0, seed=2), "heel_l", 1.5, 4.5)
    est = cls(load_config(config_cls, None, {**overrides, "occlusion": occlusion, "track_residuals": True}))
    traj = est.estimate(session)
    assert not traj.diagnostics["diverged"] and np.all(np.isfinite(traj.q)) and np.all(np.isfinite(traj.q_cov))
    assert np.all(np.abs(traj.q[:, 3:6]) < 5.0)  # pelvis stays on the treadmill (m)
    rp = traj.diagnostics["residual_p_heel_l"]
    # No central-marker residual of the occluded unit during the gap (nor of the paper's held rows).
    assert not np.any((rp[:, 0] >= 1.5) & (rp[:, 0] < 4.5))
    # Re-acquired: from a second after the gap (60 paper steps), the heel markers are tracked again.
    back = rp[:, 0] >= 5.5
    assert back.sum() > 20
    assert np.sqrt(np.mean(np.sum(rp[back, 1:] ** 2, axis=1))) < 0.01
    if cls is EkfFs:
        truth = np.column_stack([np.interp(traj.t, session.truth.t, session.truth.q[:, j]) for j in range(18)])
        error_deg = np.rad2deg(np.abs(wrap_angle(traj.q - truth))[:, 12:])
        assert error_deg[traj.t >= 5.5].max() < 15.0


def test_flipped_measured_quaternions_give_the_same_estimate():
    plain = make_session(1.5)
    flipped = make_session(1.5, flip_quaternions=True)
    assert np.any(flipped.markers.quaternion[:, 0] < 0)
    est = EkfCa(load_config(EkfCaConfig, None, IDEAL_CA))
    np.testing.assert_allclose(est.estimate(flipped).q, est.estimate(plain).q, atol=1e-9)


@pytest.mark.parametrize(
    "est",
    [
        EkfCa(),
        EkfCa(EkfCaConfig(stepping="camera")),
        EkfCa(EkfCaConfig(stepping="event")),
        EkfFs(EkfFsConfig(omega_window_s=1.4)),
    ],
)
def test_online_push_matches_offline_estimate(est):
    """The online form, fed the session's stream, gives the offline estimate to round-off,
    with the IMU clock offset applied (measurements re-ordered) and EKF-FS's ω_0 from the
    first seconds of the gyroscopes (held, then filtered at once)."""
    session = make_session(2.0)
    session.imu_to_camera_offset = 0.004
    offline = est.estimate(session)
    online = est.online(session)
    pushed = [online.push(m) for m in session.measurement_stream()]
    estimates = [e for e in pushed if e is not None]
    traj = online.finish()
    assert estimates and estimates[-1].q_std.shape == (18,)
    if isinstance(est, EkfFs):  # nothing comes out during the warm-up, then all of it at once
        assert pushed[: 3 * 100].count(None) == 3 * 100 and est.omega0_source_ == "imu"
    np.testing.assert_array_equal(traj.t, offline.t)
    np.testing.assert_allclose(traj.q, offline.q, atol=1e-12, rtol=0)
    np.testing.assert_allclose(traj.q_cov, offline.q_cov, atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="time order"):
        online.push(next(iter(session.markers.frames())))


def test_constant_acceleration_prediction_is_exact_for_a_parabola():
    proc = ConstantAcceleration(EkfCaConfig())
    x, P = proc.initial_state(np.full(18, 0.1), 0.0)
    x[18:36], x[36:54] = 0.5, -2.0
    for _ in range(7):
        proc.predict(x, P, 0.013)
    t = 7 * 0.013
    np.testing.assert_allclose(x[:18], 0.1 + 0.5 * t - t**2)
    np.testing.assert_allclose(x[18:36], 0.5 - 2.0 * t)
    assert np.all(np.diag(P) > 1.0)


def test_fourier_basis_derivatives_match_finite_differences():
    w, t, n_h, eps = 5.3, 1.7, 4, 1e-6
    B = series_time_basis(w, t, n_h)
    dt = (series_time_basis(w, t + eps, n_h) - series_time_basis(w, t - eps, n_h)) / (2 * eps)
    dw = (series_time_basis(w + eps, t, n_h) - series_time_basis(w - eps, t, n_h)) / (2 * eps)
    # The values are gaitsam.series' basis at the phase ωt (harmonic-major: 1, cos, sin, cos 2, …).
    np.testing.assert_allclose(B[0], fourier_basis(w * t, n_h), atol=1e-15)
    np.testing.assert_allclose(B[0][1:3], [np.cos(w * t), np.sin(w * t)], atol=1e-15)
    np.testing.assert_allclose(B[1], dt[0], atol=1e-6)
    np.testing.assert_allclose(B[2], dt[1], atol=1e-5)
    np.testing.assert_allclose(B[3:6], dw[0:3], atol=1e-4)


def test_fourier_state_jacobian_matches_finite_differences():
    """H = ∂h/∂x chained through the series (coefficients and ω), against finite differences."""
    subject = Subject()
    model = LowerLimbModel(subject)
    predictor = KinematicPredictor(model)
    proc = FourierSeries(EkfFsConfig(n_harmonics=2), omega0=5.6)
    rng = np.random.default_rng(2)
    q0 = gait_like(np.array([0.0]))[0][0]
    x, _ = proc.initial_state(q0, 0.0)
    x[18 : proc.n_coef] = 0.05 * rng.normal(size=proc.n_coef - 18)
    x[proc.i_omega + 1 :] = 0.05 * rng.normal(size=9)
    t = 0.8
    imu = [(u, np.array([0.2, 9.7, -0.1]), np.array([0.3, 0.1, -0.2])) for u in subject.units]
    markers = make_session(0.05).markers
    from gaitsam.estimators.ekf_markers import MarkerMeasurement

    mks = [
        MarkerMeasurement(str(markers.unit[i]), str(markers.role[i]), markers.position[i], markers.quaternion[i])
        for i in range(9)
    ]
    var = RowVariances(p=0.1, q=0.1, acc=0.1, gyro=0.1, theta_legs=np.ones(12), c2=1e-3, occluded=1e3)
    kw = dict(markers=mks, imu=imu, with_c1=True, variances=var, bracelet=_bracelet(subject))

    def h(x):
        q, v, a, b = proc.joint_state(x, t)
        return -build_rows(predictor, q, v, a, b, jacobians=False, **kw).innovation

    q, v, a, b = proc.joint_state(x, t)
    H = proc.state_jacobian(build_rows(predictor, q, v, a, b, **kw), x, t)
    numeric = np.zeros_like(H)
    eps = 1e-6
    for j in range(proc.n):
        e = np.zeros(proc.n)
        e[j] = eps
        numeric[:, j] = (h(x + e) - h(x - e)) / (2 * eps)
    np.testing.assert_allclose(H, numeric, atol=2e-6, rtol=1e-5)


def _bracelet(subject):
    out = {}
    for u, unit in subject.units.items():
        out[u] = {}
        for role in ("left", "right"):
            p, quat = pose_to_position_quat(unit.unit_T_marker(role))
            out[u][role] = np.concatenate([p, quat])
    return out


def test_fs_estimates_the_stride_pulsation(session4):
    est = EkfFs()
    traj = est.estimate(session4)
    assert traj.diagnostics["omega0_source"] == "imu"
    assert traj.diagnostics["omega0"] == pytest.approx(2 * np.pi * STRIDE_HZ, rel=0.03)
    assert traj.diagnostics["state_dimension"] == (1 + 2 * 4) * 18 + 1 + 9


def test_trajectory_with_diagnostics_round_trips(tmp_path):
    from gaitsam.trajectory import Trajectory

    session = make_session(0.5)
    traj = EkfCa().estimate(session)
    back = Trajectory.load(traj.save(tmp_path / "trajectory.npz"))
    np.testing.assert_array_equal(back.q, traj.q)
    np.testing.assert_array_equal(back.q_cov, traj.q_cov)
    np.testing.assert_array_equal(back.diagnostics["nis"], traj.diagnostics["nis"])
    assert back.diagnostics["stepping"] == "capture" and back.method == "ekf-ca"


@pytest.mark.parametrize(
    ("cls", "config_cls", "overrides"),
    [(EkfCa, EkfCaConfig, {**IDEAL_CA, "stepping": "camera"}), (EkfFs, EkfFsConfig, {"omega_from_imu": False})],
)
def test_fast_update_gives_the_estimate_of_the_literal_equation_8(session4, cls, config_cls, overrides):
    """Compressed marker rows, the joint-space products of EKF-FS, the structured F P Fᵀ
    of EKF-CA and the rank-m Joseph downdate give Eq. 8's estimate with dense matrices."""
    fast = cls(load_config(config_cls, None, overrides)).estimate(session4)
    literal = cls(load_config(config_cls, None, {**overrides, "update_form": "literal"})).estimate(session4)
    np.testing.assert_allclose(fast.q, literal.q, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.q_cov, literal.q_cov, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.diagnostics["nis"], literal.diagnostics["nis"], rtol=1e-6)
    assert np.array_equal(fast.diagnostics["nis_dof"], literal.diagnostics["nis_dof"])


def test_constant_acceleration_covariance_prediction_is_f_p_ft():
    """The block-structured prediction equals Eq. 4 with Eq. 5's F as a dense matrix."""
    proc = ConstantAcceleration(EkfCaConfig())
    rng = np.random.default_rng(3)
    A = rng.normal(size=(proc.n, proc.n))
    P0 = A @ A.T
    x, P = rng.normal(size=proc.n), P0.copy()
    dt, n = 0.0167, 18
    F = np.eye(proc.n)
    F[:n, n : 2 * n] = F[n : 2 * n, 2 * n : 3 * n] = dt * np.eye(n)
    F[:n, 2 * n : 3 * n] = 0.5 * dt * dt * np.eye(n)
    x_expected = F @ x
    proc.predict(x, P, dt)
    np.testing.assert_allclose(x, x_expected, atol=1e-12)
    np.testing.assert_allclose(P, F @ P0 @ F.T + np.diag(proc._q_rate * dt), atol=1e-10)
