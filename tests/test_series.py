"""The one Fourier basis (gaitsam.series) against analytic values and finite differences."""

import numpy as np
import pytest

from gaitsam.series import design_matrix, evaluate_series, fit_series, fourier_basis, fourier_basis_derivatives


def test_basis_values_are_the_harmonic_major_cosines_and_sines():
    phi = 0.7
    b = fourier_basis(phi, 3)
    expected = [1.0, np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi), np.cos(3 * phi), np.sin(3 * phi)]
    np.testing.assert_allclose(b, expected, atol=1e-15)
    assert fourier_basis(np.array([phi, 1.0]), 3).shape == (2, 7)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_phase_derivatives_match_central_differences(order):
    phi, eps = np.linspace(-3.0, 3.0, 13), 1e-4
    lower = fourier_basis(phi, 4, order - 1)
    numerical = (fourier_basis(phi + eps, 4, order - 1) - fourier_basis(phi - eps, 4, order - 1)) / (2 * eps)
    np.testing.assert_allclose(fourier_basis(phi, 4, order), numerical, atol=1e-6 * (1 + np.abs(lower).max()) * 16)
    stacked = fourier_basis_derivatives(phi, 4, 3)
    np.testing.assert_array_equal(stacked[order], fourier_basis(phi, 4, order))


def test_fit_recovers_known_coefficients_and_design_uses_omega_t():
    rng = np.random.default_rng(0)
    coefficients = rng.normal(size=(9, 2))
    t = np.linspace(0.0, 3.0, 300)
    omega = 2 * np.pi * 0.9
    y = design_matrix(t, omega, 4) @ coefficients
    np.testing.assert_allclose(fit_series(omega * t, y, 4), coefficients, atol=1e-10)
    np.testing.assert_allclose(evaluate_series(coefficients, omega * t, 4), y, atol=1e-12)
    with pytest.raises(ValueError, match="rows"):
        evaluate_series(coefficients[:5], 0.0, 4)
