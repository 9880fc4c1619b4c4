"""Smooth random signals with analytic derivatives and integrals.

The simulator's slow variations (cadence drift, stride-to-stride amplitude and
offset changes, soft-tissue artefact, the subject drifting on the belt) must be
smooth functions of time whose derivatives are exact, so that the IMU signals
computed from them are the true derivatives of the motion, never finite
differences.  A sum of sinusoids with random frequencies in a band and random
phases is such a signal: a band-limited, stationary, zero-mean process whose
value, derivatives and integral are closed-form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SmoothNoise:
    """``x(t) = Σ_k a_k sin(ω_k t + ψ_k)`` for ``D`` independent channels.

    Attributes
    ----------
    amplitude : (K, D) array
    omega : (K, D) array
        Angular frequencies (rad/s).
    phase : (K, D) array
    """

    amplitude: np.ndarray
    omega: np.ndarray
    phase: np.ndarray

    @classmethod
    def sample(
        cls,
        rng: np.random.Generator,
        std: float | np.ndarray,
        *,
        band_hz: tuple[float, float],
        channels: int = 1,
        components: int = 16,
    ) -> SmoothNoise:
        """Draw a process whose standard deviation is ``std`` (per channel) with its
        power spread evenly over ``band_hz = (f_min, f_max)``."""
        f_min, f_max = band_hz
        if not 0.0 < f_min < f_max:
            raise ValueError(f"band_hz must satisfy 0 < f_min < f_max, got {band_hz}")
        std = np.broadcast_to(np.asarray(std, dtype=float), (channels,))
        freq = rng.uniform(f_min, f_max, size=(components, channels))
        phase = rng.uniform(0.0, 2.0 * np.pi, size=(components, channels))
        # Equal amplitudes a with K a²/2 = std² give the requested variance.
        amplitude = np.tile(std * np.sqrt(2.0 / components), (components, 1))
        return cls(amplitude=amplitude, omega=2.0 * np.pi * freq, phase=phase)

    @classmethod
    def zero(cls, channels: int = 1) -> SmoothNoise:
        return cls(np.zeros((1, channels)), np.ones((1, channels)), np.zeros((1, channels)))

    @property
    def channels(self) -> int:
        return self.amplitude.shape[1]

    def __call__(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """The ``order``-th time derivative at times ``t``, shape ``(N, D)``."""
        t = np.asarray(t, dtype=float).reshape(-1, 1, 1)
        arg = self.omega * t + self.phase + order * np.pi / 2.0
        return np.sum(self.amplitude * self.omega**order * np.sin(arg), axis=1)

    def integral(self, t: np.ndarray) -> np.ndarray:
        """``∫_0^t x(s) ds``, shape ``(N, D)``."""
        t = np.asarray(t, dtype=float).reshape(-1, 1, 1)
        a_w = self.amplitude / self.omega
        return np.sum(a_w * (np.cos(self.phase) - np.cos(self.omega * t + self.phase)), axis=1)
