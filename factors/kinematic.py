"""Kinematic link: each unit's NavState tied to the forward kinematics of (q_k, q̇_k).

This is the paper's forward kinematic model (Eq. 1) as a soft constraint.  For each
unit u at node k the residual is

    e_pose = Log( T_u(q_k)⁻¹ · X_u,k )                   (6, GTSAM [ω; v] order)
    e_vel  = W_u,k − R_u(q_k) · ν_u(q_k, q̇_k)            (3, world frame)

where ``T_u(q)`` is FK of the unit's IMU frame, ``X_u,k`` its pose variable, ``ν_u``
the LOCAL linear velocity of the IMU origin and ``W_u,k`` the unit's velocity
variable (the velocity half of its NavState).  The noise of this factor is the
soft-tissue motion of the unit on its bone: a few degrees and millimetres.

One factor serves all units of one node, so the one Pinocchio pass
(``computeForwardKinematicsDerivatives``, 15–19 µs) is shared by the three units.

Jacobians (right perturbations everywhere):

- ``∂e_pose/∂X = Jr⁻¹(e)``; ``∂e_pose/∂q = −Jr⁻¹(e) · Ad(E⁻¹) · J_local`` with
  ``E = T⁻¹X`` and ``J_local`` the frame's LOCAL Jacobian in [ω; v] rows;
- ``∂e_vel/∂W = I``; ``∂e_vel/∂q̇ = −R J_lin``;
  ``∂e_vel/∂q = −R (∂ν/∂q − [ν]× J_ω)`` (ENGINEERING-NOTES: the LOCAL_WORLD_ALIGNED
  velocity derivative of Pinocchio is not the derivative of the world velocity).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
import pinocchio as pin

from . import keys
from .marker import pose_adjoints, pose_logmap

_LOCAL = pin.ReferenceFrame.LOCAL
_PIN_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


@dataclass(frozen=True)
class LinkSigmas:
    """Soft-tissue noise of the kinematic link of one unit (standard deviations).

    Attributes
    ----------
    rotation : float
        rad, per axis (soft tissue moves a heel unit 1–3° on the bone).
    position : float
        m, per axis.
    velocity : float
        m/s, per axis.
    """

    rotation: float = np.deg2rad(2.0)
    position: float = 0.004
    velocity: float = 0.05

    def vector(self) -> np.ndarray:
        return np.concatenate([np.full(3, self.rotation), np.full(3, self.position), np.full(3, self.velocity)])


def kinematic_link_error(
    model,
    units: Sequence[str],
    q: np.ndarray,
    v: np.ndarray,
    poses: Sequence[gtsam.Pose3],
    velocities: Sequence[np.ndarray],
    want_jacobians: bool = False,
) -> tuple[np.ndarray, list[np.ndarray] | None]:
    """Residual of the kinematic link of ``units`` at one node, and its Jacobians.

    Parameters
    ----------
    model : gaitsam.model.LowerLimbModel
    units : sequence of str
        Units linked at this node, in the order of ``poses`` and ``velocities``.
    q, v : (18,) arrays
        Joint coordinates and velocities (gaitsam order).
    poses : sequence of gtsam.Pose3
        ``w_T_imu`` variables of the units.
    velocities : sequence of (3,) arrays
        World velocities of the IMU origins.
    want_jacobians : bool
        Also return the Jacobian blocks.

    Returns
    -------
    error : (9 · n_units,) array
        ``[e_pose (6), e_vel (3)]`` per unit.
    jacobians : list of arrays or None
        Blocks in key order ``[q, v, X_0, W_0, X_1, W_1, ...]``: ``H_q`` and ``H_v``
        are (9n × 18); ``H_X`` of unit i is (9n × 6) and ``H_W`` (9n × 3), zero outside
        the unit's rows.
    """
    n = len(units)
    pm, pd = model.model, model.data
    qp, vp = model.to_pin(q), model.to_pin(v)
    pin.computeForwardKinematicsDerivatives(pm, pd, qp, vp, np.zeros_like(qp))
    pin.updateFramePlacements(pm, pd)
    error = np.empty(9 * n)
    if want_jacobians:
        H_q = np.zeros((9 * n, 18))
        H_v = np.zeros((9 * n, 18))
        H_units: list[np.ndarray] = []
    for i, unit in enumerate(units):
        fid = model.frame_id(f"{unit}_imu")
        oMf = pd.oMf[fid]
        T = gtsam.Pose3(gtsam.Rot3(oMf.rotation), oMf.translation)
        R = oMf.rotation
        nu = pin.getFrameVelocity(pm, pd, fid, _LOCAL)
        r = slice(9 * i, 9 * i + 6)
        rv = slice(9 * i + 6, 9 * i + 9)
        if want_jacobians:
            H_between = np.zeros((6, 6), order="F")
            E = T.between(poses[i], H_between, None)
            H_log = np.zeros((6, 6), order="F")
            error[r] = gtsam.Pose3.Logmap(E, H_log)
        else:
            error[r] = gtsam.Pose3.Logmap(T.between(poses[i]))
        error[rv] = np.asarray(velocities[i]) - R @ nu.linear
        if want_jacobians:
            J_local = pin.getFrameJacobian(pm, pd, fid, _LOCAL)  # [v; ω] rows, Pinocchio columns
            v_dq, v_dv = pin.getFrameVelocityDerivatives(pm, pd, fid, _LOCAL)
            # T.between(X) = T⁻¹X; its derivative w.r.t. T is −Ad(E⁻¹), and T(q+dq) = T·Exp(J dq).
            H_q[r] = model.jacobian_to_gaitsam(H_log @ H_between @ J_local[_PIN_TO_GTSAM])
            dvel_dq = R @ (v_dq[:3] - pin.skew(nu.linear) @ J_local[3:])
            H_q[rv] = -model.jacobian_to_gaitsam(dvel_dq)
            H_v[rv] = -model.jacobian_to_gaitsam(R @ v_dv[:3])
            H_X = np.zeros((9 * n, 6))
            H_X[r] = H_log
            H_W = np.zeros((9 * n, 3))
            H_W[rv] = np.eye(3)
            H_units += [H_X, H_W]
    if not want_jacobians:
        return error, None
    return error, [H_q, H_v, *H_units]


def kinematic_link_keys(units: Sequence[str], k: int) -> list[int]:
    """Keys of the all-units kinematic link at node k: ``[q_k, v_k, X_u,k, W_u,k, ...]``."""
    out = [keys.Q(k), keys.V(k)]
    for unit in units:
        out += [keys.X(unit, k), keys.W(unit, k)]
    return out


class _NodeKinematics:
    """FK, Jacobians and velocity derivatives of one node, shared by its units' factors.

    Linearisation visits the factors of a node one after the other, so caching the
    last (q, q̇) lets the three unit factors share one Pinocchio pass.
    """

    def __init__(self, model, units: Sequence[str]) -> None:
        self.model = model
        self.units = tuple(units)
        self._key: bytes | None = None
        self._frames: list | None = None

    def frames(self, q: np.ndarray, v: np.ndarray, with_jacobians: bool = True) -> list:
        key = q.tobytes() + v.tobytes() + (b"J" if with_jacobians else b"e")
        if key != self._key:
            if with_jacobians:
                self._frames = _frame_kinematics(self.model, self.units, q, v)
            else:
                self._frames = _frame_motion(self.model, self.units, q, v)
            self._key = key
        return self._frames


def _frame_motion(model, units: Sequence[str], q: np.ndarray, v: np.ndarray) -> list:
    """Per unit: (T as Pose3, world velocity), without derivatives (error evaluation only)."""
    pm, pd = model.model, model.data
    pin.forwardKinematics(pm, pd, model.to_pin(q), model.to_pin(v))
    pin.updateFramePlacements(pm, pd)
    out = []
    for unit in units:
        fid = model.frame_id(f"{unit}_imu")
        oMf = pd.oMf[fid]
        nu = pin.getFrameVelocity(pm, pd, fid, _LOCAL).linear
        out.append((gtsam.Pose3(gtsam.Rot3(oMf.rotation), oMf.translation), oMf.rotation @ nu, None, None, None))
    return out


def _frame_kinematics(model, units: Sequence[str], q: np.ndarray, v: np.ndarray) -> list:
    """Per unit: (T as Pose3, R, ν_lin, ∂T (6×18, [ω; v]), ∂vel/∂q, ∂vel/∂q̇), gaitsam columns."""
    pm, pd = model.model, model.data
    qp, vp = model.to_pin(q), model.to_pin(v)
    pin.computeForwardKinematicsDerivatives(pm, pd, qp, vp, np.zeros_like(qp))
    pin.updateFramePlacements(pm, pd)
    out = []
    for unit in units:
        fid = model.frame_id(f"{unit}_imu")
        oMf = pd.oMf[fid]
        R = oMf.rotation.copy()
        nu = pin.getFrameVelocity(pm, pd, fid, _LOCAL).linear.copy()
        J_local = pin.getFrameJacobian(pm, pd, fid, _LOCAL)
        v_dq, v_dv = pin.getFrameVelocityDerivatives(pm, pd, fid, _LOCAL)
        dvel_dq = R @ (v_dq[:3] - pin.skew(nu) @ J_local[3:])
        g = model.jacobian_to_gaitsam
        out.append(
            (
                gtsam.Pose3(gtsam.Rot3(R), oMf.translation.copy()),
                R @ nu,
                g(J_local[_PIN_TO_GTSAM]),
                g(dvel_dq),
                g(R @ v_dv[:3]),
            )
        )
    return out


def unit_link_error(frame, pose: gtsam.Pose3, velocity: np.ndarray, want_jacobians: bool = False):
    """Residual (9,) of one unit's link from its cached frame kinematics; blocks [q, v, X, W]."""
    T, vel, J, dvel_dq, dvel_dv = frame
    e = np.empty(9)
    if not want_jacobians:
        e[:6] = gtsam.Pose3.Logmap(T.between(pose))
        e[6:] = np.asarray(velocity) - vel
        return e, None
    H_between = np.zeros((6, 6), order="F")
    E = T.between(pose, H_between, None)
    H_log = np.zeros((6, 6), order="F")
    e[:6] = gtsam.Pose3.Logmap(E, H_log)
    e[6:] = np.asarray(velocity) - vel
    H_q = np.empty((9, 18))
    H_q[:6] = H_log @ H_between @ J
    H_q[6:] = -dvel_dq
    H_v = np.zeros((9, 18))
    H_v[6:] = -dvel_dv
    H_X = np.zeros((9, 6))
    H_X[:6] = H_log
    H_W = np.zeros((9, 3))
    H_W[6:] = np.eye(3)
    return e, [H_q, H_v, H_X, H_W]


def kinematic_link_factors(
    model, units: Sequence[str], k: int, sigmas: dict[str, LinkSigmas] | LinkSigmas
) -> list[gtsam.CustomFactor]:
    """The kinematic link at node k as one ``CustomFactor`` per unit, keys ``[q_k, v_k, X_u,k, W_u,k]``.

    One factor per unit keeps the elimination fill-in small (the units are joined
    only through q_k, q̇_k); a shared cache keeps it to one Pinocchio pass per node.
    ``sigmas`` is one :class:`LinkSigmas` for every unit or one per unit name.
    """
    units = tuple(units)
    if isinstance(sigmas, LinkSigmas):
        sigmas = dict.fromkeys(units, sigmas)
    node = _NodeKinematics(model, units)
    out = []
    for i, unit in enumerate(units):
        factor_keys = [keys.Q(k), keys.V(k), keys.X(unit, k), keys.W(unit, k)]

        def error_function(this, values, H, i=i, factor_keys=factor_keys):
            frame = node.frames(values.atVector(factor_keys[0]), values.atVector(factor_keys[1]), H is not None)[i]
            e, jac = unit_link_error(
                frame, values.atPose3(factor_keys[2]), values.atVector(factor_keys[3]), H is not None
            )
            if H is not None:
                H[0], H[1], H[2], H[3] = jac
            return e

        noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas[unit].vector())
        out.append(gtsam.CustomFactor(noise, factor_keys, error_function))
    return out


def kinematic_link_factor(
    model, units: Sequence[str], k: int, sigmas: dict[str, LinkSigmas] | LinkSigmas
) -> gtsam.CustomFactor:
    """The kinematic link of all ``units`` at node k as one ``gtsam.CustomFactor``.

    Same residual as :func:`kinematic_link_factors`, stacked; handy for an online
    estimator that linearises a node at once.  ``sigmas`` as there.
    """
    units = tuple(units)
    if isinstance(sigmas, LinkSigmas):
        sigmas = dict.fromkeys(units, sigmas)
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.concatenate([sigmas[u].vector() for u in units]))
    factor_keys = kinematic_link_keys(units, k)

    def error_function(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> np.ndarray:
        q = values.atVector(factor_keys[0])
        v = values.atVector(factor_keys[1])
        poses = [values.atPose3(factor_keys[2 + 2 * i]) for i in range(len(units))]
        vels = [values.atVector(factor_keys[3 + 2 * i]) for i in range(len(units))]
        error, jac = kinematic_link_error(model, units, q, v, poses, vels, H is not None)
        if H is not None:
            for i, block in enumerate(jac):
                H[i] = block
        return error

    return gtsam.CustomFactor(noise, factor_keys, error_function)


class KinematicLinkBatch:
    """The kinematic links of a whole window, linearised outside GTSAM.

    Same residual, Jacobians and noise as :func:`kinematic_link_factors`, but
    evaluated node by node with one reused ``pin.Data`` and handed to GTSAM as
    ``JacobianFactor``s: no ``CustomFactor`` call overhead, no cache keyed on the
    state bytes.  The diagonal noise lets each unit's link split exactly into a pose
    part on ``(q_k, X_u,k)`` and a velocity part on ``(q_k, q̇_k, W_u,k)``, both within
    the three-key Python ``JacobianFactor`` constructor (ENGINEERING-NOTES).

    Parameters
    ----------
    model : gaitsam.model.LowerLimbModel
    units : sequence of str
    nodes : sequence of int
        Nodes k with a link.
    sigmas : LinkSigmas or dict of LinkSigmas
    """

    def __init__(self, model, units: Sequence[str], nodes: Sequence[int], sigmas) -> None:
        self.model = model
        self.units = tuple(units)
        self.nodes = [int(k) for k in nodes]
        if isinstance(sigmas, LinkSigmas):
            sigmas = dict.fromkeys(self.units, sigmas)
        self._inv_sigma = {u: 1.0 / sigmas[u].vector() for u in self.units}
        self._inv_sigma_stack = np.stack([self._inv_sigma[u] for u in self.units])
        self._fids = [model.frame_id(f"{u}_imu") for u in self.units]
        self._keys = [(keys.Q(k), keys.V(k), [(keys.X(u, k), keys.W(u, k)) for u in self.units]) for k in self.nodes]
        self._pin_from_gaitsam = model._pin_from_gaitsam
        self._gaitsam_from_pin = model._gaitsam_from_pin
        self._zero = np.zeros(len(self._pin_from_gaitsam))
        self._pose_noise = gtsam.noiseModel.Unit.Create(6)
        self._vel_noise = gtsam.noiseModel.Unit.Create(3)

    def __len__(self) -> int:
        return len(self.nodes) * len(self.units)

    def _gather(self, values: gtsam.Values, with_derivatives: bool) -> dict:
        """FK of every node (one Pinocchio pass each) and the unit variables, as arrays (N, U, ...)."""
        pm, pd = self.model.model, self.model.data
        perm = self._pin_from_gaitsam
        n, m = len(self._keys), len(self.units)
        R = np.empty((n, m, 3, 3))
        p = np.empty((n, m, 3))
        nu = np.empty((n, m, 3))
        X = np.empty((n, m, 4, 4))
        W = np.empty((n, m, 3))
        if with_derivatives:
            J = np.empty((n, m, 6, perm.size))
            v_dq = np.empty((n, m, 3, perm.size))
            v_dv = np.empty((n, m, 3, perm.size))
        for i, (kq, kv, unit_keys) in enumerate(self._keys):
            q, v = values.atVector(kq)[perm], values.atVector(kv)[perm]
            if with_derivatives:
                pin.computeForwardKinematicsDerivatives(pm, pd, q, v, self._zero)
            else:
                pin.forwardKinematics(pm, pd, q, v)
            for j, (fid, (kx, kw)) in enumerate(zip(self._fids, unit_keys)):
                oMf = pin.updateFramePlacement(pm, pd, fid)
                R[i, j] = oMf.rotation
                p[i, j] = oMf.translation
                nu[i, j] = pin.getFrameVelocity(pm, pd, fid, _LOCAL).linear
                X[i, j] = values.atPose3(kx).matrix()
                W[i, j] = values.atVector(kw)
                if with_derivatives:
                    J[i, j] = pin.getFrameJacobian(pm, pd, fid, _LOCAL)
                    dq, dv = pin.getFrameVelocityDerivatives(pm, pd, fid, _LOCAL)
                    v_dq[i, j] = dq[:3]
                    v_dv[i, j] = dv[:3]
        out = {"R": R, "p": p, "nu": nu, "X": X, "W": W}
        if with_derivatives:
            out.update(J=J, v_dq=v_dq, v_dv=v_dv)
        return out

    @staticmethod
    def _residuals(g: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``E = T⁻¹X`` (N·U, 4, 4), ``e_pose = Log(E)`` (N·U, 6) and ``e_vel`` (N·U, 3)."""
        R = g["R"].reshape(-1, 3, 3)
        Rt = np.swapaxes(R, 1, 2)
        X = g["X"].reshape(-1, 4, 4)
        E = np.zeros_like(X)
        E[:, :3, :3] = Rt @ X[:, :3, :3]
        E[:, :3, 3] = np.einsum("nij,nj->ni", Rt, X[:, :3, 3] - g["p"].reshape(-1, 3))
        E[:, 3, 3] = 1.0
        e_vel = g["W"].reshape(-1, 3) - np.einsum("nij,nj->ni", R, g["nu"].reshape(-1, 3))
        return E, pose_logmap(E), e_vel

    def error(self, values: gtsam.Values) -> float:
        """``½ Σ ‖whitened residual‖²`` over every link (GTSAM's factor error)."""
        if not self._keys:
            return 0.0
        _, e_pose, e_vel = self._residuals(self._gather(values, with_derivatives=False))
        w = np.tile(self._inv_sigma_stack, (len(self._keys), 1))
        return 0.5 * float(np.sum((w[:, :6] * e_pose) ** 2) + np.sum((w[:, 6:] * e_vel) ** 2))

    def linearize(self, values: gtsam.Values, out: gtsam.GaussianFactorGraph) -> None:
        """Append the whitened linearisation of every link at ``values`` to ``out``.

        The Pinocchio passes go node by node; the SE(3) algebra of all links at once
        (:func:`pose_logmap_derivative`, ``∂(T⁻¹X)/∂T = −Ad(E⁻¹)``).
        """
        if not self._keys:
            return
        g = self._gather(values, with_derivatives=True)
        back = self._gaitsam_from_pin
        E, e_pose, e_vel = self._residuals(g)
        H_log = pose_logmap_derivative(e_pose)
        E_inv = np.zeros_like(E)
        E_inv[:, :3, :3] = np.swapaxes(E[:, :3, :3], 1, 2)
        E_inv[:, :3, 3] = -np.einsum("nij,nj->ni", E_inv[:, :3, :3], E[:, :3, 3])
        E_inv[:, 3, 3] = 1.0
        H_between = -pose_adjoints(E_inv)
        J = g["J"].reshape(-1, 6, back.size)
        R = g["R"].reshape(-1, 3, 3)
        nu = g["nu"].reshape(-1, 3)
        w = np.tile(self._inv_sigma_stack, (len(self._keys), 1))
        wp, wv = w[:, :6, None], w[:, 6:, None]
        # Rows of unit_link_error: pose [q, X], velocity [q, q̇, W]; b = −e.
        Hq_pose = wp * (H_log @ H_between @ J[:, _PIN_TO_GTSAM])[:, :, back]
        H_X = wp * H_log
        Hq_vel = -wv * (R @ (g["v_dq"].reshape(-1, 3, back.size) - _skew(nu) @ J[:, 3:]))[:, :, back]
        Hv_vel = -wv * (R @ g["v_dv"].reshape(-1, 3, back.size))[:, :, back]
        H_W = wv * np.eye(3)
        b_pose = -w[:, :6] * e_pose
        b_vel = -w[:, 6:] * e_vel
        i = 0
        for kq, kv, unit_keys in self._keys:
            for kx, kw in unit_keys:
                out.push_back(gtsam.JacobianFactor(kq, Hq_pose[i], kx, H_X[i], b_pose[i], self._pose_noise))
                out.push_back(gtsam.JacobianFactor(kq, Hq_vel[i], kv, Hv_vel[i], kw, H_W[i], b_vel[i], self._vel_noise))
                i += 1


def _skew(v: np.ndarray) -> np.ndarray:
    """``[v]×`` of (N, 3) vectors: (N, 3, 3)."""
    S = np.zeros((v.shape[0], 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return S


def rotation_logmap_derivative(w: np.ndarray) -> np.ndarray:
    """``Rot3.LogmapDerivative`` (right Jacobian inverse of SO(3)) of (N, 3) rotation vectors."""
    theta2 = np.einsum("ni,ni->n", w, w)
    W = _skew(w)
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
    W, V = _skew(w), _skew(v)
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
