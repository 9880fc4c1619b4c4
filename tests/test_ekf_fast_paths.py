"""The EKFs' fast paths against their definitions and the reference paths.

The speed-up of the filter step (issue 15) must leave the estimate as it was: each
fast path here is checked against an analytic answer (quaternion products, cross
products, the linear-Gaussian posterior, the Fourier basis of :mod:`gaitsam.series`)
or against the slower path it replaces (:func:`build_rows` then
:func:`compress_marker_rows`).  Speed itself is measured by ``scripts/bench_ekf_speed.py``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from gaitsam.conventions import MARKER_ROLES, THETA_M, UNIT_NAMES, pose_to_position_quat
from gaitsam.estimators.ekf_ca import ConstantAcceleration, EkfCaConfig
from gaitsam.estimators.ekf_fs import series_time_basis
from gaitsam.estimators.ekf_kernels import compressed_marker_rows, unit_kinematics
from gaitsam.estimators.ekf_kinematics import KinematicPredictor, _skew_rows
from gaitsam.estimators.ekf_markers import MarkerMeasurement, MarkerSet
from gaitsam.estimators.ekf_process import kalman_update
from gaitsam.estimators.ekf_rows import (
    KIND_ACC,
    KIND_C1,
    KIND_C2,
    KIND_GYRO,
    KIND_KNEE,
    KIND_P,
    KIND_Q,
    RowVariances,
    _quat_left_rows,
    _quat_right_vector_part,
    bracelet_table,
    build_rows,
    compress_marker_rows,
)
from gaitsam.estimators.ekf_step_rows import step_rows
from gaitsam.model import LowerLimbModel
from gaitsam.series import fourier_basis_derivatives
from gaitsam.subject import Subject

VARIANCES = RowVariances(p=0.1, q=0.1, acc=0.2, gyro=0.3, theta_legs=np.linspace(1.0, 2.0, 12), c2=1e-3, occluded=1e3)


def _quat_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a ⊗ b (w, x, y, z) through Pinocchio's quaternion product."""
    out = pin.Quaternion(a[0], *a[1:]) * pin.Quaternion(b[0], *b[1:])
    return np.array([out.w, out.x, out.y, out.z])


def test_quaternion_and_skew_matrices_are_the_products_they_stand_for():
    rng = np.random.default_rng(0)
    q, p = rng.normal(size=(6, 4)), rng.normal(size=(6, 4))
    L, R = _quat_left_rows(q), _quat_right_vector_part(q)
    for i in range(6):
        np.testing.assert_allclose(L[i] @ p[i], _quat_product(q[i], p[i]), atol=1e-14)  # q ⊗ p = L(q) p
        pure = np.concatenate([[0.0], p[i, 1:]])
        np.testing.assert_allclose(R[i] @ p[i, 1:], _quat_product(pure, q[i]), atol=1e-14)  # [0, v] ⊗ q = R(q)[:, 1:] v
    v, w = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    S = _skew_rows(v)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", S, w), np.cross(v, w), atol=1e-14)
    np.testing.assert_array_equal(S, -S.transpose(0, 2, 1))


def test_series_time_basis_is_the_project_basis_with_the_chain_rule():
    """Bit for bit gaitsam.series' basis (the EKF-FS estimate depends on it), and its
    time and ω derivatives against central differences."""
    omega, tau, n_h = 5.83, 7.41, 4
    B = series_time_basis(omega, tau, n_h)
    d = fourier_basis_derivatives(omega * tau, n_h, 1)
    np.testing.assert_array_equal(B[0], d[0])
    np.testing.assert_array_equal(B[1], omega * d[1])
    h = 1e-6
    d_dt = (series_time_basis(omega, tau + h, n_h) - series_time_basis(omega, tau - h, n_h)) / (2 * h)
    d_domega = (series_time_basis(omega + h, tau, n_h) - series_time_basis(omega - h, tau, n_h)) / (2 * h)
    np.testing.assert_allclose(B[1:3], d_dt[0:2], atol=1e-6)  # dφ/dt, d²φ/dt²
    np.testing.assert_allclose(B[3:6], d_domega[0:3], atol=2e-5)  # their ω-derivatives


@pytest.mark.parametrize("joseph", [True, False])
def test_inverse_factor_update_is_the_linear_gaussian_posterior(joseph):
    """The update EKF-FS uses (inverted Cholesky factor) against the information form."""
    rng = np.random.default_rng(2)
    n, m = 40, 12
    A = rng.normal(size=(n, n))
    P0 = A @ A.T / n + 0.1 * np.eye(n)
    H, r = rng.normal(size=(m, n)), rng.uniform(0.1, 1.0, m)
    x0, nu = rng.normal(size=n), rng.normal(size=m)
    info = np.linalg.inv(P0) + H.T @ np.diag(1 / r) @ H
    P_post = np.linalg.inv(info)
    x_post = x0 + P_post @ H.T @ (nu / r)
    out = []
    for inverse_factor in (False, True):
        x, P = x0.copy(), P0.copy()
        res = kalman_update(x, P, P @ H.T, H @ P @ H.T, nu, r, joseph=joseph, inverse_factor=inverse_factor)
        assert res.ok
        np.testing.assert_allclose(x, x_post, atol=1e-10)
        np.testing.assert_allclose(P, P_post, atol=1e-10)
        out.append(res.nis)
    S = H @ P0 @ H.T + np.diag(r)
    assert out[0] == pytest.approx(float(nu @ np.linalg.solve(S, nu)), rel=1e-10)
    assert out[1] == pytest.approx(out[0], rel=1e-10)


@pytest.mark.parametrize("form", ["squared", "linear"])
def test_step_rows_are_the_compressed_full_rows(form):
    """The hot path (marker rows built and compressed by the compiled kernel, Jacobian written in
    place) gives the rows of build_rows followed by compress_marker_rows: two cameras, a held
    marker, both pose solutions of a flipped marker, IMU samples of every unit, c1 and the knee
    limit."""
    model = LowerLimbModel(Subject())
    predictor = KinematicPredictor(model)
    rng = np.random.default_rng(5)
    q = THETA_M + 0.1 * rng.normal(size=18)
    q[4] = 0.93
    v, a, b = 0.5 * rng.normal(size=18), 2.0 * rng.normal(size=18), 0.1 * rng.normal(size=9)
    q[[9, 15]] = 0.2  # both knees beyond a 5° extension limit
    markers = []
    for camera in range(2):
        q_meas = q + 0.02 * rng.normal(size=18)
        for u in UNIT_NAMES:
            for role in MARKER_ROLES[camera:]:
                p, quat = pose_to_position_quat(model.marker_pose(q_meas, u, role))
                markers.append(
                    MarkerMeasurement(u, role, p, quat, alt_position=p + 0.01, alt_quaternion=-quat[[0, 2, 1, 3]])
                )
    markers[4].held = True
    ms = MarkerSet.from_measurements(markers, predictor.units)
    bracelet = {
        u: {
            role: np.concatenate(pose_to_position_quat(model.subject.units[u].unit_T_marker(role)))
            for role in ("left", "right")
        }
        for u in UNIT_NAMES
    }
    imu = [(u, rng.normal(size=3) + [0.0, 9.8, 0.0], rng.normal(size=3)) for u in UNIT_NAMES]
    common = dict(with_c1=True, variances=VARIANCES, knee_limit=(np.deg2rad(5.0), 1e-4))
    full = compress_marker_rows(
        build_rows(predictor, q, v, a, b, markers=ms, imu=imu, bracelet=bracelet, constraint_form=form, **common)
    )
    fast_step = step_rows(
        predictor, q, v, a, b, markers=ms, imu_unit=np.array([predictor.units.index(s[0]) for s in imu]),
        imu_acc=np.array([s[1] for s in imu]), imu_gyro=np.array([s[2] for s in imu]),
        ref_table=bracelet_table(bracelet, predictor.units), squared=form == "squared", **common,
    )  # fmt: skip
    fast = fast_step.rows
    assert len(fast) == len(full) == 6 * 3 + 6 * 3 + 12 + 2
    assert fast.n_measurements == full.n_measurements
    # build_rows sorts the markers (central first), so the per-unit sums add in another order.
    np.testing.assert_allclose(fast.Hz, full.Hz, atol=1e-9)
    np.testing.assert_allclose(fast.innovation, full.innovation, atol=1e-9)
    np.testing.assert_array_equal(fast.variance, full.variance)
    np.testing.assert_array_equal(fast.kind, full.kind)
    np.testing.assert_array_equal(fast.unit, full.unit)
    assert fast.nis_offset == pytest.approx(full.nis_offset, rel=1e-8, abs=1e-9)
    # The diagnostics' Σν² per kind are those of the original rows.
    original = build_rows(predictor, q, v, a, b, markers=ms, imu=imu, bracelet=bracelet, constraint_form=form, **common)
    for kind in (KIND_P, KIND_Q, KIND_C2, KIND_ACC, KIND_GYRO, KIND_C1, KIND_KNEE):
        sel = original.kind == kind
        assert fast_step.kind_counts[kind] == np.count_nonzero(sel)
        assert fast_step.kind_sum_squares[kind] == pytest.approx(
            float(np.sum(original.innovation[sel] ** 2)), rel=1e-12
        )


def test_a_unit_whose_rows_do_not_fix_its_pose_takes_the_qr_path():
    """A unit seen only through held markers whose variance is infinite: its Aᵀ R⁻¹ A is zero, the
    compiled kernel declines (ok False) and the rows are those of the QR compression."""
    model = LowerLimbModel(Subject())
    predictor = KinematicPredictor(model)
    q = THETA_M.copy()
    q[4] = 0.93
    v, a, b = np.zeros(18), np.zeros(18), np.zeros(9)
    bracelet = {
        u: {
            r: np.concatenate(pose_to_position_quat(model.subject.units[u].unit_T_marker(r))) for r in ("left", "right")
        }
        for u in UNIT_NAMES
    }
    markers = []
    for u in UNIT_NAMES:
        for role in MARKER_ROLES:
            p, quat = pose_to_position_quat(model.marker_pose(q + 0.01, u, role))
            markers.append(MarkerMeasurement(u, role, p, quat, held=u == "heel_r"))
    ms = MarkerSet.from_measurements(markers, predictor.units)
    ref_table = bracelet_table(bracelet, predictor.units)
    variances = RowVariances(p=0.1, q=0.1, acc=0.2, gyro=0.3, theta_legs=np.ones(12), c2=1e-3, occluded=np.inf)
    kin = predictor.evaluate_units(q, v, a, imu=False)
    n = len(predictor.units)
    H, z, units, sums = np.empty((6 * n, 18)), np.empty(6 * n), np.empty(n, dtype=np.int64), np.empty(3)
    *_, ok = compressed_marker_rows(
        ms.unit, ms.role, ms.position, ms.quaternion, ms.held, ms.alt_position, ms.alt_quaternion,
        kin.R, kin.p, kin.quat, kin.J_local, ref_table, 0.1, 0.1, 1e-3, np.inf, True, H, z, units, sums,
    )  # fmt: skip
    assert not ok
    common = dict(with_c1=False, variances=variances, knee_limit=None)
    full = compress_marker_rows(build_rows(predictor, q, v, a, b, markers=ms, imu=[], bracelet=bracelet, **common))
    fast = step_rows(
        predictor, q, v, a, b, markers=ms, imu_unit=np.zeros(0, int), imu_acc=np.zeros((0, 3)),
        imu_gyro=np.zeros((0, 3)), ref_table=ref_table, squared=True, **common,
    ).rows  # fmt: skip
    assert len(fast) == len(full) == 18
    np.testing.assert_allclose(fast.Hz, full.Hz, atol=1e-9)
    np.testing.assert_allclose(fast.innovation, full.innovation, atol=1e-9)
    heel_r = np.flatnonzero(fast.unit == predictor.units.index("heel_r"))
    assert heel_r.size == 6 and not fast.Hz[heel_r].any()  # no information on heel_r's pose
    assert np.abs(fast.Hz[fast.unit != predictor.units.index("heel_r")]).max() > 1.0


def test_compiled_unit_quaternions_are_pinocchios():
    """Every branch of the rotation → quaternion conversion (positive trace, and each largest
    diagonal) gives Pinocchio's (Eigen's) quaternion, sign included."""
    rng = np.random.default_rng(7)
    rotations = [pin.exp3(rng.normal(size=3)) for _ in range(20)]
    rotations += [pin.exp3(np.pi * 0.97 * axis) for axis in np.eye(3)]  # trace < 0, each axis largest
    R = np.array(rotations)
    quat, J = np.empty((len(R), 4)), np.empty((len(R), 6, 18))
    unit_kinematics(R, np.zeros((len(R), 6, 18)), np.arange(18), quat, J)
    for Ri, qi in zip(R, quat):
        xyzw = pin.Quaternion(Ri).coeffs()
        np.testing.assert_allclose(qi, [xyzw[3], *xyzw[:3]], atol=1e-15)


def test_constant_acceleration_predict_is_eq5():
    """EKF-CA's compiled predict is x ← F x, P ← F P Fᵀ + Q dt with Eq. 5's F written out."""
    config = EkfCaConfig()
    model = ConstantAcceleration(config)
    rng = np.random.default_rng(11)
    n, dt = model.n, 1.0 / 60.0
    A = rng.normal(size=(n, n))
    P0 = A @ A.T / n + np.eye(n)
    x0 = rng.normal(size=n)
    F = np.eye(n)
    for i in range(18):
        F[i, 18 + i], F[i, 36 + i], F[18 + i, 36 + i] = dt, 0.5 * dt * dt, dt
    x, P = x0.copy(), P0.copy()
    model.predict(x, P, dt)
    np.testing.assert_allclose(x, F @ x0, atol=1e-14)
    np.testing.assert_allclose(P, F @ P0 @ F.T + np.diag(model._q_rate * dt), atol=1e-12)
    np.testing.assert_allclose(P, P.T, atol=1e-14)


def test_a_capture_keeps_the_models_markers_in_frame_order_and_the_cache_answers_alike():
    """Two cameras' frames, one row of a unit and one of a role the model does not have: the
    MarkerSet holds the others in frame order, and a later capture with the same names (read
    from the per-name-sequence cache) gets its own positions."""
    from gaitsam.estimators.ekf_fs import EkfFs
    from gaitsam.estimators.ekf_stepping import EkfRun
    from gaitsam.session import CameraFrame, MarkerObservations

    run = EkfRun(EkfFs(), Subject())

    def frame(camera, names, shift):
        n = len(names)
        obs = MarkerObservations(
            t=np.zeros(n), frame=np.zeros(n, int), camera=np.full(n, camera), unit=np.array([u for u, _ in names]),
            role=np.array([r for _, r in names]), marker_id=np.arange(n), position=shift + np.arange(3 * n).reshape(n, 3),
            quaternion=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        )  # fmt: skip
        return CameraFrame(t=0.0, camera=camera, observations=obs)

    cam0 = [("heel_l", "left"), ("wrist", "central"), ("sacrum", "central")]
    cam1 = [("heel_r", "top"), ("heel_r", "central")]
    for shift in (0.0, 100.0):  # the second capture is answered from the cache
        ms = run._measurements_of([frame("cam0", cam0, shift), frame("cam1", cam1, shift)])
        assert [run.units[u] for u in ms.unit] == ["heel_l", "sacrum", "heel_r"]
        assert [MARKER_ROLES[r] for r in ms.role] == ["left", "central", "central"]
        np.testing.assert_array_equal(ms.position[:, 0], shift + np.array([0.0, 6.0, 3.0]))
    assert len(run._index_cache) == 1


def test_online_filters_load_every_kernel_at_construction(monkeypatch):
    """The online filter warms the kernels at construction, for exactly the argument types the
    filters call them with: a run adds no other compiled signature."""
    from gaitsam.estimators import ekf_estimator, ekf_kernels
    from gaitsam.estimators.ekf_ca import EkfCa
    from gaitsam.estimators.ekf_fs import EkfFs, EkfFsConfig
    from test_ekf_filters import make_session

    calls = []
    monkeypatch.setattr(ekf_estimator, "warm_kernels", lambda: calls.append(ekf_kernels.warm_kernels()))
    declared = {
        name: [tuple(ekf_kernels._ARG_TYPES[a] for a in sig.split())]
        for name, sig in ekf_kernels._CALL_SIGNATURES.items()
    }
    session = make_session(1.5)
    for k, est in enumerate((EkfCa(), EkfFs(EkfFsConfig(omega_window_s=1.0)))):
        online = est.online(session)
        assert len(calls) == k + 1
        warmed = {n: list(getattr(ekf_kernels, n).signatures) for n in declared}
        assert all(set(declared[n]) <= set(warmed[n]) for n in declared)
        assert sum(online.push(m) is not None for m in session.measurement_stream()) > 0
        online.finish()
        # (Other tests may have compiled other types in this process; the filter adds none.)
        assert {n: list(getattr(ekf_kernels, n).signatures) for n in declared} == warmed
