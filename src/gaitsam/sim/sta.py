"""Soft-tissue artefact (STA): smooth motion of each VIMU relative to its bone.

Skin-mounted sensors move relative to the underlying bone by millimetres to
centimetres and by a few degrees, mostly as a function of the adjacent joint
angles (Leardini et al. 2005, Gait Posture 21:212; Camomilla et al. 2017,
J Biomech 62:1).  Here each unit's artefact is a 6-vector
``δ = (α, β, γ, d_x, d_y, d_z)`` (Euler XYZ angles in rad, translation in m, in
the unit's own frame):

    δ(t) = C · (θ(t) − θ̄) + n(t),

a linear map ``C`` of the joint angles that deform the tissue under the unit
(hip flexions and pelvic list for the sacrum; knee, ankle and subtalar angles for
a heel) plus a smooth random part ``n``.  ``C`` is drawn at random and scaled so
that the correlated part has the configured fraction of the configured RMS.
Because θ(t) and n(t) have exact derivatives, so has δ, and the IMU signals are
those of the perturbed unit (:mod:`gaitsam.sim.sensors`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.conventions import COORDINATE_INDEX, DEG2RAD
from gaitsam.sim.noise import SmoothNoise

STA_DRIVERS: dict[str, tuple[str, ...]] = {
    "sacrum": ("hip_flexion_r", "hip_flexion_l", "pelvis_list"),
    "heel_r": ("knee_angle_r", "ankle_angle_r", "subtalar_angle_r"),
    "heel_l": ("knee_angle_l", "ankle_angle_l", "subtalar_angle_l"),
}
"""Joint angles whose motion deforms the soft tissue under each unit."""


@dataclass
class StaConfig:
    """Soft-tissue artefact amplitude per unit kind (RMS over the trial).

    Attributes
    ----------
    sacrum_translation_rms, heel_translation_rms : float
        RMS translation of the unit relative to the bone (m, per axis).
    sacrum_rotation_rms_deg, heel_rotation_rms_deg : float
        RMS rotation (deg, per axis).
    correlated_fraction : float
        Share (0–1) of the variance explained by the joint angles; the rest is smooth noise.
    bandwidth_hz : float
        Upper frequency of the random part.
    """

    sacrum_translation_rms: float = 0.0
    sacrum_rotation_rms_deg: float = 0.0
    heel_translation_rms: float = 0.0
    heel_rotation_rms_deg: float = 0.0
    correlated_fraction: float = 0.8
    bandwidth_hz: float = 2.0

    def enabled(self) -> bool:
        return any(
            v > 0
            for v in (
                self.sacrum_translation_rms,
                self.sacrum_rotation_rms_deg,
                self.heel_translation_rms,
                self.heel_rotation_rms_deg,
            )
        )


@dataclass
class UnitArtefact:
    """One unit's artefact model: ``δ = C (θ_drivers − θ̄) + n(t)``."""

    drivers: np.ndarray  # indices into q
    centre: np.ndarray  # θ̄ of the drivers
    gain: np.ndarray  # (6, n_drivers)
    noise: SmoothNoise  # 6 channels

    def evaluate(
        self, t: np.ndarray, q: np.ndarray, v: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """δ, δ̇, δ̈ (each ``(N, 6)``: Euler XYZ angles then translation)."""
        d0 = (q[:, self.drivers] - self.centre) @ self.gain.T + self.noise(t, 0)
        d1 = v[:, self.drivers] @ self.gain.T + self.noise(t, 1)
        d2 = a[:, self.drivers] @ self.gain.T + self.noise(t, 2)
        return d0, d1, d2


def build_artefacts(
    config: StaConfig, rng: np.random.Generator, q_reference: np.ndarray
) -> dict[str, UnitArtefact] | None:
    """Draw each unit's artefact; ``q_reference`` (N, 18) sets θ̄ and the scaling.

    Returns None when the artefact is switched off.
    """
    if not config.enabled():
        return None
    out = {}
    rho = float(np.clip(config.correlated_fraction, 0.0, 1.0))
    for unit, names in STA_DRIVERS.items():
        kind = "sacrum" if unit == "sacrum" else "heel"
        rot = getattr(config, f"{kind}_rotation_rms_deg") * DEG2RAD
        trans = getattr(config, f"{kind}_translation_rms")
        target = np.array([rot, rot, rot, trans, trans, trans])
        drivers = np.array([COORDINATE_INDEX[n] for n in names])
        centre = q_reference[:, drivers].mean(axis=0)
        X = q_reference[:, drivers] - centre
        gain = rng.normal(size=(6, drivers.size))
        rms = np.sqrt(np.mean((X @ gain.T) ** 2, axis=0))
        gain *= (np.sqrt(rho) * target / np.where(rms > 0, rms, 1.0))[:, None]
        noise = SmoothNoise.sample(rng, np.sqrt(1.0 - rho) * target, band_hz=(0.05, config.bandwidth_hz), channels=6)
        out[unit] = UnitArtefact(drivers=drivers, centre=centre, gain=gain, noise=noise)
    return out


# ============================================================================ rotations with derivatives
def _elementary(axis: int, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((angle.size, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[:, axis, axis] = 1.0
    R[:, i, i] = c
    R[:, j, j] = c
    R[:, i, j] = -s
    R[:, j, i] = s
    return R


_HAT = np.zeros((3, 3, 3))
for _k, (_i, _j) in enumerate([(1, 2), (2, 0), (0, 1)]):
    _HAT[_k, _i, _j] = -1.0
    _HAT[_k, _j, _i] = 1.0


def euler_xyz_with_derivatives(
    angles: np.ndarray, rates: np.ndarray, accelerations: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R = Rx(α) Ry(β) Rz(γ)`` and its exact first and second time derivatives.

    Each factor ``R_k = R_k(θ_k)`` has ``Ṙ_k = R_k K θ̇_k`` and
    ``R̈_k = R_k (K θ̈_k + K² θ̇_k²)`` with ``K`` the axis' skew matrix; the product
    rule assembles the rest.  All arrays are ``(N, 3)`` in, ``(N, 3, 3)`` out.
    """
    R, Rd, Rdd = [], [], []
    for k in range(3):
        Rk = _elementary(k, angles[:, k])
        K = _HAT[k]
        w, wd = rates[:, k, None, None], accelerations[:, k, None, None]
        R.append(Rk)
        Rd.append(Rk @ K * w)
        Rdd.append(Rk @ (K * wd + K @ K * w**2))
    A, B, C = R
    Ad, Bd, Cd = Rd
    Add, Bdd, Cdd = Rdd
    R_out = A @ B @ C
    Rd_out = Ad @ B @ C + A @ Bd @ C + A @ B @ Cd
    Rdd_out = Add @ B @ C + A @ Bdd @ C + A @ B @ Cdd + 2.0 * (Ad @ Bd @ C + Ad @ B @ Cd + A @ Bd @ Cd)
    return R_out, Rd_out, Rdd_out
