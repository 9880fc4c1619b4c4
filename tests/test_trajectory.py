"""Trajectory: shape checks, lossless save/load, interpolation."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.trajectory import Trajectory, TrajectoryError


def make(n: int = 50, with_cov: bool = True) -> Trajectory:
    rng = np.random.default_rng(3)
    t = np.arange(n) / 60.0
    q = rng.normal(size=(n, 18))
    A = rng.normal(size=(n, 18, 18))
    cov = np.einsum("nij,nkj->nik", A, A) if with_cov else None
    return Trajectory(
        t=t,
        q=q,
        v=rng.normal(size=(n, 18)),
        q_cov=cov,
        method="test",
        diagnostics={"nis": rng.random(n), "iterations": 7, "converged": True},
    )


def test_save_load_is_lossless(tmp_path):
    traj = make()
    path = traj.save(tmp_path / "trajectory.npz")
    back = Trajectory.load(path)
    np.testing.assert_array_equal(back.t, traj.t)
    np.testing.assert_array_equal(back.q, traj.q)
    np.testing.assert_array_equal(back.v, traj.v)
    assert back.a is None
    np.testing.assert_array_equal(back.q_cov, traj.q_cov)
    np.testing.assert_array_equal(back.diagnostics["nis"], traj.diagnostics["nis"])
    assert back.diagnostics["iterations"] == 7 and back.diagnostics["converged"] is True
    assert back.method == "test"


def test_standard_deviation_from_covariance():
    traj = make()
    np.testing.assert_allclose(traj.q_std() ** 2, np.diagonal(traj.q_cov, axis1=1, axis2=2))
    assert make(with_cov=False).q_std() is None


def test_shape_errors_are_explained():
    with pytest.raises(TrajectoryError, match=r"expected \(3, 18\)"):
        Trajectory(t=np.arange(3.0), q=np.zeros((3, 17)))
    with pytest.raises(TrajectoryError, match="strictly increasing"):
        Trajectory(t=np.array([0.0, 0.1, 0.1]), q=np.zeros((3, 18)))
    with pytest.raises(TrajectoryError, match="q_cov"):
        Trajectory(t=np.arange(3.0), q=np.zeros((3, 18)), q_cov=np.zeros((3, 18)))


def test_interpolation_is_linear():
    t = np.array([0.0, 1.0])
    q = np.stack([np.zeros(18), np.arange(18.0)])
    traj = Trajectory(t=t, q=q)
    np.testing.assert_allclose(traj.interpolate(np.array([0.5])), 0.5 * np.arange(18.0)[None])


def test_load_rejects_foreign_files(tmp_path):
    path = tmp_path / "x.npz"
    np.savez(path, a=np.zeros(3))
    with pytest.raises(TrajectoryError, match=r"Trajectory\.save"):
        Trajectory.load(path)
    with pytest.raises(TrajectoryError, match="not found"):
        Trajectory.load(tmp_path / "missing.npz")


def test_covariance_stored_as_upper_triangle_round_trips(tmp_path):
    # The matrices come back symmetric and equal to what was saved, their uncertainty bands identical;
    # float32 keeps the bands to 7 digits at about half the size again.
    traj = make(n=200)
    full = tmp_path / "full.npz"
    np.savez_compressed(full, q_cov=traj.q_cov)
    back = Trajectory.load(traj.save(tmp_path / "trajectory.npz"))
    np.testing.assert_array_equal(back.q_cov, traj.q_cov)
    np.testing.assert_array_equal(back.q_std(), traj.q_std())
    small = Trajectory.load(traj.save(tmp_path / "float32.npz", covariance_dtype="float32"))
    np.testing.assert_array_equal(small.q_cov, np.swapaxes(small.q_cov, 1, 2))
    np.testing.assert_allclose(small.q_std(), traj.q_std(), rtol=1e-7)
    np.testing.assert_allclose(small.q_cov, traj.q_cov, rtol=1e-6, atol=1e-6 * np.abs(traj.q_cov).max())
    traj.q_cov, cov = None, traj.q_cov
    rest = traj.save(tmp_path / "without.npz").stat().st_size
    traj.q_cov = cov
    size = {name: (tmp_path / f"{name}.npz").stat().st_size - rest for name in ("trajectory", "float32")}
    assert size["trajectory"] < 0.9 * full.stat().st_size
    assert size["float32"] < 0.5 * full.stat().st_size
    with pytest.raises(ValueError, match="covariance dtype"):
        traj.save(tmp_path / "x.npz", covariance_dtype="float16")


def test_trajectory_with_full_covariance_matrices_still_loads(tmp_path):
    # trajectory.npz as gaitsam wrote it before the upper triangle: the full (N, 18, 18) q_cov.
    import json

    traj = make()
    meta = {"method": "batch", "coordinates": list(traj.coordinate_names), "diagnostics": {"iterations": 3}}
    path = tmp_path / "trajectory.npz"
    np.savez_compressed(
        path, t=traj.t, q=traj.q, v=traj.v, q_cov=traj.q_cov,
        meta_json=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    )  # fmt: skip
    back = Trajectory.load(path)
    np.testing.assert_array_equal(back.q_cov, traj.q_cov)
    assert back.method == "batch" and back.diagnostics["iterations"] == 3


def test_damaged_upper_triangle_is_named(tmp_path):
    traj = make()
    path = traj.save(tmp_path / "trajectory.npz")
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["q_cov_upper"] = arrays["q_cov_upper"][:, :170]
    np.savez_compressed(path, **arrays)
    with pytest.raises(TrajectoryError, match=r"trajectory.npz: q_cov_upper has shape \(50, 170\)"):
        Trajectory.load(path)
