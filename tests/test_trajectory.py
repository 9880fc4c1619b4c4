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
