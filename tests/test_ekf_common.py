"""EKF measurement model, update and configuration (paper Eq. 3, 8; Sec. II.D).

Jacobians are checked against central finite differences of the same rows;
the batched predictor against :class:`LowerLimbModel`; the Joseph update
against the closed-form linear-Gaussian posterior.
"""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.conventions import MARKER_ROLES, THETA_M, UNIT_NAMES, pose_to_position_quat
from gaitsam.estimators.base import ConfigError, load_config
from gaitsam.estimators.ekf_ca import EkfCa, EkfCaConfig
from gaitsam.estimators.ekf_fs import EkfFs, EkfFsConfig
from gaitsam.estimators.ekf_kinematics import KinematicPredictor
from gaitsam.estimators.ekf_markers import MarkerMeasurement
from gaitsam.estimators.ekf_process import kalman_update
from gaitsam.estimators.ekf_rows import (
    KIND_C1,
    KIND_C2,
    KIND_Q,
    RowVariances,
    build_rows,
)
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject


@pytest.fixture(scope="module")
def model() -> LowerLimbModel:
    return LowerLimbModel(Subject())


def _state(seed: int = 3):
    rng = np.random.default_rng(seed)
    q = THETA_M.copy()
    q[4] = 0.93  # pelvis_ty: standing height
    q += 0.1 * rng.normal(size=18)
    return q, 0.5 * rng.normal(size=18), 2.0 * rng.normal(size=18), 0.1 * rng.normal(size=9)


def _bracelet(subject: Subject) -> dict:
    out = {}
    for u in UNIT_NAMES:
        out[u] = {}
        for role in ("left", "right"):
            p, quat = pose_to_position_quat(subject.units[u].unit_T_marker(role))
            out[u][role] = np.concatenate([p, quat])
    return out


def _markers(model: LowerLimbModel, q_true: np.ndarray) -> list[MarkerMeasurement]:
    out = []
    for u in UNIT_NAMES:
        for role in MARKER_ROLES:
            p, quat = pose_to_position_quat(model.marker_pose(q_true, u, role))
            out.append(MarkerMeasurement(u, role, p, quat))
    return out


VARIANCES = RowVariances(p=0.1, q=0.1, acc=0.1, gyro=0.1, theta_legs=np.ones(12), c2=1e-3, occluded=1e3)


@pytest.mark.parametrize("form", ["squared", "linear"])
def test_measurement_jacobians_match_finite_differences(model, form):
    q, v, a, b = _state()
    q_meas = q + 0.02  # measurements away from the prediction: non-zero c2 residuals
    predictor = KinematicPredictor(model)
    kwargs = dict(
        markers=_markers(model, q_meas),
        imu=[(u, np.array([0.3, 9.6, 0.2]), np.array([0.1, -0.2, 0.3])) for u in UNIT_NAMES],
        with_c1=True,
        variances=VARIANCES,
        bracelet=_bracelet(model.subject),
        constraint_form=form,
    )
    rows = build_rows(predictor, q, v, a, b, **kwargs)
    assert len(rows) == 3 * (3 + 4) + 3 * 14 + 3 * 6 + 12  # p, q, c2 (42 rows), a, Ω, c1

    def h(args):
        return -build_rows(predictor, *args, jacobians=False, **kwargs).innovation

    eps = 1e-6
    for index, H in enumerate((rows.H_q, rows.H_v, rows.H_a, rows.H_b)):
        numeric = np.zeros_like(H)
        for j in range(H.shape[1]):
            plus = [x.copy() for x in (q, v, a, b)]
            minus = [x.copy() for x in (q, v, a, b)]
            plus[index][j] += eps
            minus[index][j] -= eps
            numeric[:, j] = (h(plus) - h(minus)) / (2 * eps)
        np.testing.assert_allclose(H, numeric, atol=1e-6, rtol=1e-6)


def test_batched_predictor_matches_the_model(model):
    q, v, a, _ = _state(5)
    predictor = KinematicPredictor(model)
    for jacobians in (True, False):
        poses, imus = predictor.evaluate(q, v, a, UNIT_NAMES, UNIT_NAMES, jacobians=jacobians)
        for u in UNIT_NAMES:
            gyro, acc = model.imu_measurements(q, v, a, u)
            np.testing.assert_allclose(imus[u].gyro, gyro, atol=1e-12)
            np.testing.assert_allclose(imus[u].acc, acc, atol=1e-12)
            T, J = model.frame_pose_jacobian(q, u)
            np.testing.assert_allclose(poses[u].p, T[:3, 3], atol=1e-12)
            if jacobians:
                # model's J is GTSAM [ω; v]; ours is Pinocchio [v; ω]
                np.testing.assert_allclose(poses[u].J_local, np.vstack([J[3:], J[:3]]), atol=1e-12)
                jac = model.imu_measurement_jacobians(q, v, a, u)
                np.testing.assert_allclose(imus[u].acc_dq, jac.acc_dq, atol=1e-10)
                np.testing.assert_allclose(imus[u].gyro_dv, jac.gyro_dv, atol=1e-10)


def test_quaternion_sign_is_resolved_against_the_prediction(model):
    q, v, a, b = _state()
    predictor = KinematicPredictor(model)
    markers = _markers(model, q + 0.01)
    flipped = [MarkerMeasurement(m.unit, m.role, m.position, -m.quaternion) for m in markers]
    common = dict(imu=[], with_c1=False, variances=VARIANCES, bracelet=_bracelet(model.subject))
    rows = build_rows(predictor, q, v, a, b, markers=markers, **common)
    rows_flipped = build_rows(predictor, q, v, a, b, markers=flipped, **common)
    np.testing.assert_allclose(rows_flipped.innovation, rows.innovation, atol=1e-12)
    np.testing.assert_allclose(rows_flipped.H_q, rows.H_q, atol=1e-12)
    # The quaternion innovation is small (0.01 rad perturbation), never ~2 as with a wrong sign.
    assert np.abs(rows.innovation[rows.kind == KIND_Q]).max() < 0.05
    assert np.abs(rows.innovation[rows.kind == KIND_C2]).max() < 5e-3  # a wrong sign gives ~4


def test_c1_rows_pull_towards_theta_m(model):
    q, v, a, b = _state()
    predictor = KinematicPredictor(model)
    common = dict(markers=[], imu=[], with_c1=True, variances=VARIANCES, bracelet=_bracelet(model.subject))
    sq = build_rows(predictor, q, v, a, b, constraint_form="squared", **common)
    lin = build_rows(predictor, q, v, a, b, constraint_form="linear", **common)
    d = q[6:] - THETA_M[6:]
    assert np.all(sq.kind == KIND_C1)
    np.testing.assert_allclose(sq.innovation, -(d**2))  # y = 0, h = (θ − θ_M)²
    np.testing.assert_allclose(lin.innovation, -d)


def test_joseph_update_equals_the_linear_gaussian_posterior():
    rng = np.random.default_rng(0)
    n, m = 6, 4
    A = rng.normal(size=(n, n))
    P = A @ A.T + np.eye(n)
    x = rng.normal(size=n)
    H = rng.normal(size=(m, n))
    r = np.array([0.1, 0.2, 0.3, 0.4])
    z = rng.normal(size=m)
    # Information form: P⁺ = (P⁻¹ + Hᵀ R⁻¹ H)⁻¹, x⁺ = x + P⁺ Hᵀ R⁻¹ (z − Hx)
    P_post = np.linalg.inv(np.linalg.inv(P) + H.T @ np.diag(1 / r) @ H)
    x_post = x + P_post @ H.T @ ((z - H @ x) / r)
    for joseph in (True, False):
        xx, PP = x.copy(), P.copy()
        res = kalman_update(xx, PP, PP @ H.T, H @ PP @ H.T, z - H @ x, r, joseph=joseph)
        np.testing.assert_allclose(xx, x_post, atol=1e-10)
        np.testing.assert_allclose(PP, P_post, atol=1e-10)
        S = H @ P @ H.T + np.diag(r)
        nu = z - H @ x
        assert res.nis == pytest.approx(nu @ np.linalg.solve(S, nu))
        assert res.dof == m


@pytest.mark.parametrize(
    ("cls", "overrides", "message"),
    [
        (EkfCaConfig, {"r_p": -0.1}, "r_p must be positive"),
        (EkfCaConfig, {"q_theta": 0.0}, "q_theta must be positive"),
        (EkfCaConfig, {"r_theta": [0.1, 0.1, 0.1]}, "r_theta must have 6 values, got 3"),
        (EkfCaConfig, {"occlusion": "ignore"}, "occlusion must be one of ['hold', 'drop']"),
        (EkfCaConfig, {"r_c2": float("nan")}, "r_c2 must be finite"),
        (EkfFsConfig, {"r": -1.0}, "r must be positive"),
        (EkfFsConfig, {"r_theta": [1, 1, 1, 10, 1, 10, 1]}, "r_theta must have 6 values, got 7"),
        (EkfFsConfig, {"n_harmonics": 0}, "n_harmonics must be an integer ≥ 1"),
        (EkfFsConfig, {"stepping": "grid"}, "stepping must be one of"),
    ],
)
def test_bad_configurations_are_refused_with_a_clear_message(cls, overrides, message):
    with pytest.raises(ConfigError) as err:
        load_config(cls, None, overrides)
    assert message in str(err.value)


def test_bad_config_file_names_the_file_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("r_a = -2.0\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.toml: r_a must be positive"):
        load_config(EkfCaConfig, path)
    path.write_text("r_typo = 1.0\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"unknown field\(s\) r_typo"):
        load_config(EkfCaConfig, path)


def test_shipped_configs_are_the_paper_defaults(repo_root):
    ca = load_config(EkfCaConfig, repo_root / "src/gaitsam/configs/ekf-ca.toml")
    np.testing.assert_allclose(
        ca.vector(), [165.23, 3.18, 0.17, 0.13, 0.17, 1.09, 0.46, 0.09, 0.04, 0.03, 2.32, 0.1, 1]
    )
    np.testing.assert_allclose(ca.vector(), EkfCaConfig().vector())
    fs = load_config(EkfFsConfig, repo_root / "src/gaitsam/configs/ekf-fs.toml")
    assert (fs.n_harmonics, fs.q, fs.r, fs.r_c2) == (4, 0.01, 0.1, 1e-3)
    np.testing.assert_allclose(fs.r_theta, [1, 1, 1, 10, 1, 10])
    assert isinstance(EkfCa(ca).config, EkfCaConfig) and isinstance(EkfFs(fs).config, EkfFsConfig)


def test_tuning_vector_round_trip():
    cfg = EkfCaConfig()
    V = cfg.vector() * 2.0
    np.testing.assert_allclose(cfg.with_vector(V).vector(), V)
    with pytest.raises(ConfigError, match="13 values"):
        cfg.with_vector(V[:12])


def test_compressed_marker_rows_give_the_same_update(model):
    """Each unit's marker rows through their 6×6 information factor: the same x, P and NIS."""
    from gaitsam.estimators.ekf_ca import ConstantAcceleration
    from gaitsam.estimators.ekf_rows import compress_marker_rows

    q, v, a, b = _state(7)
    predictor = KinematicPredictor(model)
    markers = _markers(model, q + 0.03)
    markers[2].held = True  # an occluded unit's held row (R = 1e3) goes in as well
    rows = build_rows(
        predictor,
        q,
        v,
        a,
        b,
        markers=markers,
        imu=[(u, np.array([0.3, 9.6, 0.2]), np.array([0.1, -0.2, 0.3])) for u in UNIT_NAMES],
        with_c1=True,
        variances=VARIANCES,
        bracelet=_bracelet(model.subject),
    )
    small = compress_marker_rows(rows)
    assert len(small) == 6 * 3 + 6 * 3 + 12 and small.n_measurements == len(rows)
    proc = ConstantAcceleration(EkfCaConfig())
    rng = np.random.default_rng(1)
    A = rng.normal(size=(proc.n, proc.n))
    P0 = 0.01 * A @ A.T + 0.1 * np.eye(proc.n)
    x0 = rng.normal(size=proc.n)
    out = []
    for r in (rows, small):
        x, P = x0.copy(), P0.copy()
        PHt, HPHt = proc.innovation_terms(P, r, x, 0.0)
        res = kalman_update(x, P, PHt, HPHt, r.innovation, r.variance)
        out.append((x, P, res.nis + r.nis_offset))
    np.testing.assert_allclose(out[1][0], out[0][0], atol=1e-10)
    np.testing.assert_allclose(out[1][1], out[0][1], atol=1e-10)
    assert out[1][2] == pytest.approx(out[0][2], rel=1e-9)


def test_fourier_joint_space_products_equal_the_dense_ones(model):
    """EKF-FS's P Hᵀ, H P Hᵀ and q covariance through the 63-column joint space."""
    from gaitsam.estimators.ekf_fs import FourierSeries

    proc = FourierSeries(EkfFsConfig(), omega0=5.9)
    rng = np.random.default_rng(4)
    x, _ = proc.initial_state(np.full(18, 0.1), 0.3)
    x[18 : proc.n_coef] = 0.05 * rng.normal(size=proc.n_coef - 18)
    A = rng.normal(size=(proc.n, proc.n))
    P = A @ A.T / proc.n
    q, v, a, b = proc.joint_state(x, 1.7)
    rows = build_rows(
        KinematicPredictor(model),
        q,
        v,
        a,
        b,
        markers=_markers(model, q + 0.02),
        imu=[(u, np.array([0.3, 9.6, 0.2]), np.array([0.1, -0.2, 0.3])) for u in UNIT_NAMES],
        with_c1=True,
        variances=VARIANCES,
        bracelet=_bracelet(model.subject),
    )
    H = proc.state_jacobian(rows, x, 1.7)
    PHt, HPHt = proc.innovation_terms(P, rows, x, 1.7)
    np.testing.assert_allclose(PHt, P @ H.T, atol=1e-12)
    np.testing.assert_allclose(HPHt, H @ P @ H.T, atol=1e-11)
    J = proc.theta_jacobian(x, 1.7)
    np.testing.assert_allclose(proc.q_covariance(x, P, 1.7), J @ P @ J.T, atol=1e-12)
