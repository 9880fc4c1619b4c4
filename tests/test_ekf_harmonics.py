"""Harmonic selection (paper Eq. 10, Fig. 5): exact recovery of a known series."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.estimators.ekf_fs import series_time_basis
from gaitsam.estimators.harmonics import fit_fourier_series, harmonic_selection, plot_harmonic_selection


def _series(t, omega, coef):
    n_h = (coef.shape[0] - 1) // 2
    B = np.stack([series_time_basis(omega, tk, n_h)[:3] for tk in t])
    out = B @ coef
    return out[:, 0], out[:, 1], out[:, 2]


@pytest.fixture(scope="module")
def known():
    rng = np.random.default_rng(0)
    omega, n_h = 2 * np.pi * 0.93, 3
    coef = np.zeros((1 + 2 * n_h, 18))
    coef[0] = rng.normal(scale=0.2, size=18)
    for n in range(1, n_h + 1):  # decaying harmonics, like gait
        coef[2 * n - 1] = rng.normal(scale=0.3 / n**2, size=18)  # a_n (gaitsam.series order)
        coef[2 * n] = rng.normal(scale=0.3 / n**2, size=18)  # b_n
    t = np.arange(0.0, 12.0, 0.01)
    return t, omega, coef, _series(t, omega, coef)


def test_fit_recovers_the_pulsation_and_coefficients(known):
    t, omega, coef, (q, v, a) = known
    fit = fit_fourier_series(t, q, 3)
    assert fit.omega == pytest.approx(omega, rel=1e-6)
    np.testing.assert_allclose(fit.coefficients, coef, atol=1e-6)
    qf, vf, af = fit.evaluate(t)  # the vectorised evaluation agrees with the EKF's basis
    np.testing.assert_allclose(qf, q, atol=1e-6)
    np.testing.assert_allclose(vf, v, atol=1e-5)
    np.testing.assert_allclose(af, a, atol=1e-4)


def test_selection_error_drops_to_zero_at_the_true_order(known, tmp_path):
    t, _, _, (q, v, a) = known
    table = harmonic_selection(t, q, v, a, harmonics=range(1, 5))
    angle = [r["angle_rmsd_deg"] for r in table]
    assert angle[0] > angle[1] > angle[2] and angle[2] < 1e-4 and angle[3] < 1e-4
    acc = [r["acceleration_rmsd_deg"] for r in table]
    assert acc[1] > 10 * acc[2]  # accelerations need the higher harmonics most
    png = plot_harmonic_selection([table], tmp_path / "fig5.png", chosen=3)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
