"""SE(3) and SO(3) maps of many poses at once, in GTSAM's conventions ([ω; v] tangent order).

GTSAM's Python maps take one pose per call (a few µs each); a batch solver linearising
thousands of marker and kinematic-link factors needs them vectorised.  Each function
here equals its GTSAM counterpart to rounding (``tests/test_factors_geometry.py``).
"""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]×`` of (N, 3) vectors: (N, 3, 3)."""
    S = np.zeros((v.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def _skew_vector(M: np.ndarray) -> np.ndarray:
    """``(M − Mᵀ)^∨ / 2`` of (N, 3, 3) matrices: (N, 3)."""
    return 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)


def rotation_logmap(R: np.ndarray) -> np.ndarray:
    """``Rot3.Logmap`` of (N, 3, 3) rotation matrices, vectorised: (N, 3) rotation vectors."""
    R = np.asarray(R, dtype=float)
    cos = np.clip(0.5 * (np.einsum("nii->n", R) - 1.0), -1.0, 1.0)
    theta = np.arccos(cos)
    axis_sin = _skew_vector(R)  # sin(θ) · axis
    sin = np.sin(theta)
    out = np.empty((R.shape[0], 3))
    small = theta < 1e-4
    # θ → 0: ω ≈ (1 + θ²/6) · sin(θ) axis.
    out[small] = axis_sin[small] * (1.0 + theta[small, None] ** 2 / 6.0)
    near_pi = theta > np.pi - 1e-3
    regular = ~(small | near_pi)
    out[regular] = axis_sin[regular] * (theta[regular] / sin[regular])[:, None]
    if np.any(near_pi):
        # sin θ ≈ 0 leaves the axis to the symmetric part, R + Rᵀ = 2cos θ I + 2(1 − cos θ) nnᵀ:
        # n from the largest diagonal entry of nnᵀ, its sign from the antisymmetric part.
        Rp = R[near_pi]
        c = cos[near_pi, None, None]
        nn = (0.5 * (Rp + np.swapaxes(Rp, 1, 2)) - c * np.eye(3)) / (1.0 - c)
        j = np.argmax(np.einsum("nii->ni", nn), axis=1)
        col = nn[np.arange(Rp.shape[0]), :, j]
        axis = col / np.sqrt(np.maximum(nn[np.arange(Rp.shape[0]), j, j], 1e-300))[:, None]
        sign = np.where(np.einsum("ni,ni->n", axis, axis_sin[near_pi]) < 0.0, -1.0, 1.0)
        out[near_pi] = sign[:, None] * axis * theta[near_pi, None]
    return out


def pose_logmap(T: np.ndarray) -> np.ndarray:
    """``Pose3.Logmap`` of (N, 4, 4) poses, vectorised: (N, 6) in GTSAM's [ω; v] order.

    ``v = V(ω)⁻¹ t`` with the closed form of Agrawal (IROS 2006, Eq. 14), as GTSAM.
    """
    T = np.asarray(T, dtype=float)
    w = rotation_logmap(T[:, :3, :3])
    t = T[:, :3, 3]
    theta = np.linalg.norm(w, axis=1)
    u = t.copy()
    big = theta >= 1e-10
    if np.any(big):
        th = theta[big, None]
        axis = w[big] / th
        Wt = np.cross(axis, t[big])
        WWt = np.cross(axis, Wt)
        u[big] = t[big] - 0.5 * th * Wt + (1.0 - th / (2.0 * np.tan(0.5 * th))) * WWt
    return np.concatenate([w, u], axis=1)


def pose_adjoints(T: np.ndarray) -> np.ndarray:
    """``Ad(T)`` (N, 6, 6) of (N, 4, 4) poses in GTSAM's [ω; v] order: ``[[R, 0], [[t]× R, R]]``."""
    T = np.asarray(T, dtype=float)
    R, t = T[:, :3, :3], T[:, :3, 3]
    skew = np.zeros((T.shape[0], 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -t[:, 2], t[:, 1], -t[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = t[:, 2], -t[:, 1], t[:, 0]
    Ad = np.zeros((T.shape[0], 6, 6))
    Ad[:, :3, :3] = R
    Ad[:, 3:, 3:] = R
    Ad[:, 3:, :3] = skew @ R
    return Ad


def rotation_logmap_derivative(w: np.ndarray) -> np.ndarray:
    """``Rot3.LogmapDerivative`` (right Jacobian inverse of SO(3)) of (N, 3) rotation vectors."""
    theta2 = np.einsum("ni,ni->n", w, w)
    W = skew(w)
    out = np.tile(np.eye(3), (w.shape[0], 1, 1))
    big = theta2 > np.finfo(float).eps
    th = np.sqrt(theta2[big])
    coef = 1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))
    Wb = W[big]
    out[big] += 0.5 * Wb + coef[:, None, None] * (Wb @ Wb)
    return out


def pose_logmap_derivative(xi: np.ndarray) -> np.ndarray:
    """``Pose3.LogmapDerivative`` of (N, 6) twists [ω; v]: (N, 6, 6), ``[[Jw, 0], [−Jw Q Jw, Jw]]``.

    ``Q`` is Barfoot's (T-RO 2014, Eq. 102) with the odd terms' signs for the right
    Jacobian, as GTSAM's ``ComputeQforExpmapDerivative`` (Taylor series below 1e-5 rad).
    """
    w, v = xi[:, :3], xi[:, 3:]
    W, V = skew(w), skew(v)
    WV, VW = W @ V, V @ W
    WVW = WV @ W
    WW = W @ W
    A1 = WV + VW - WVW
    A2 = WW @ V + V @ WW - 3.0 * WVW
    A3 = WVW @ W + W @ WVW
    phi = np.linalg.norm(w, axis=1)
    c1 = np.full(phi.shape, 1.0 / 6.0)
    c2 = np.full(phi.shape, -1.0 / 24.0)
    c3 = np.full(phi.shape, 1.0 / 120.0)
    big = phi > 1e-5
    if np.any(big):
        f = phi[big]
        s, c = np.sin(f), np.cos(f)
        f2, f3 = f * f, f**3
        c1[big] = (f - s) / f3
        c2[big] = (1.0 - f2 / 2.0 - c) / f**4
        c3[big] = -0.5 * (c2[big] - 3.0 * (f - s - f3 / 6.0) / f**5)
    Q = -0.5 * V + c1[:, None, None] * A1 + c2[:, None, None] * A2 + c3[:, None, None] * A3
    Jw = rotation_logmap_derivative(w)
    out = np.zeros((xi.shape[0], 6, 6))
    out[:, :3, :3] = Jw
    out[:, 3:, 3:] = Jw
    out[:, 3:, :3] = -Jw @ Q @ Jw
    return out


def relative_poses(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A⁻¹ · B`` of (N, 4, 4) poses."""
    Rt = np.swapaxes(A[:, :3, :3], 1, 2)
    E = np.zeros_like(B)
    E[:, :3, :3] = Rt @ B[:, :3, :3]
    E[:, :3, 3] = np.einsum("nij,nj->ni", Rt, B[:, :3, 3] - A[:, :3, 3])
    E[:, 3, 3] = 1.0
    return E


def inverse_poses(T: np.ndarray) -> np.ndarray:
    """``T⁻¹`` of (N, 4, 4) poses."""
    out = np.zeros_like(T)
    out[:, :3, :3] = np.swapaxes(T[:, :3, :3], 1, 2)
    out[:, :3, 3] = -np.einsum("nij,nj->ni", out[:, :3, :3], T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out
