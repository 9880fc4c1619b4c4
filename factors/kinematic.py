"""Kinematic link: each unit's NavState tied to the forward kinematics of (q_k, q̇_k).

This is the paper's forward kinematic model (Eq. 1) as a soft constraint.  For each
unit u at node k the residual is

    e_pose = Log( T_u(q_k)⁻¹ · X_u,k )                   (6, GTSAM [ω; v] order)
    e_vel  = W_u,k − R_u(q_k) · ν_u(q_k, q̇_k)            (3, world frame)

where ``T_u(q)`` is FK of the unit's IMU frame, ``X_u,k`` its pose variable, ``ν_u``
the LOCAL linear velocity of the IMU origin and ``W_u,k`` the unit's velocity
variable (the velocity half of its NavState).  The noise of this factor is the
soft-tissue motion of the unit on its bone: a few degrees and millimetres.

One residual per unit and node (:class:`KinematicLinkResidual`) keeps the
elimination fill-in small: the units are joined only through q_k and q̇_k.  They are
linearised together (:class:`KinematicLinkBatch`): one Pinocchio pass per node
(``computeForwardKinematicsDerivatives``, 15–19 µs) serves its units, and the SE(3)
algebra of every link runs at once in numpy.

Jacobians (right perturbations everywhere):

- ``∂e_pose/∂X = Jr⁻¹(e)``; ``∂e_pose/∂q = −Jr⁻¹(e) · Ad(E⁻¹) · J_local`` with
  ``E = T⁻¹X`` and ``J_local`` the frame's LOCAL Jacobian in [ω; v] rows;
- ``∂e_vel/∂W = I``; ``∂e_vel/∂q̇ = −R J_lin``;
  ``∂e_vel/∂q = −R (∂ν/∂q − [ν]× J_ω)`` (docs/engineering-notes.md: the LOCAL_WORLD_ALIGNED
  velocity derivative of Pinocchio is not the derivative of the world velocity).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
import pinocchio as pin

from gaitsam.config import check_positive_fields

from . import keys
from .adapter import Bundle, GenericBatch, Residual, ResidualBatch, jacobian_factor
from .family import Family
from .geometry import inverse_poses, pose_adjoints, pose_logmap, pose_logmap_derivative, relative_poses, skew

_LOCAL = pin.ReferenceFrame.LOCAL
_PIN_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])


@dataclass
class LinkConfig:
    """``[link]``: soft-tissue noise of the kinematic link (standard deviations per axis).

    Attributes
    ----------
    rotation_sigma_deg, position_sigma_m, velocity_sigma_mps
        Soft-tissue motion of a unit on its bone, and what the calibrated subject's
        geometry errors leave.  A tight rotation link (1°) lets the gyroscope-driven
        unit orientations set the joint angles; loosening it to absorb the 2°
        sensor-placement error of paper2021 made every estimate worse (5° → 1°:
        4.15° → 3.4° mean RMSD, seeds 1–3, one node per capture,
        ``scripts/results/accuracy_budget.json``, tuned on seeds 11–13).
    """

    rotation_sigma_deg: float = 1.0
    position_sigma_m: float = 0.01
    velocity_sigma_mps: float = 0.3

    def __post_init__(self) -> None:
        check_positive_fields(self, ("rotation_sigma_deg", "position_sigma_m", "velocity_sigma_mps"), "link.")

    def sigmas(self) -> np.ndarray:
        """``[rotation × 3 (rad), position × 3 (m), velocity × 3 (m/s)]``: the one conversion."""
        return np.concatenate(
            [
                np.full(3, np.deg2rad(self.rotation_sigma_deg)),
                np.full(3, self.position_sigma_m),
                np.full(3, self.velocity_sigma_mps),
            ]
        )


class _Kinematics:
    """The model's frames of the linked units, and one scratch ``pin.Data`` (allocated once)."""

    def __init__(self, model, units: Sequence[str]) -> None:
        self.model = model
        self.units = tuple(units)
        self.fids = [model.frame_id(f"{u}_imu") for u in self.units]
        self.perm = model._pin_from_gaitsam
        self.back = model._gaitsam_from_pin
        self.zero = np.zeros(len(self.perm))
        self._cache: tuple[bytes, list] | None = None

    def frame(self, q: np.ndarray, v: np.ndarray, i: int) -> tuple:
        """(T, world velocity, ∂T (6×18, [ω; v]), ∂vel/∂q, ∂vel/∂q̇) of unit i; one Pinocchio pass per (q, q̇)."""
        key = q.tobytes() + v.tobytes()
        if self._cache is None or self._cache[0] != key:
            pm, pd = self.model.model, self.model.data
            pin.computeForwardKinematicsDerivatives(pm, pd, q[self.perm], v[self.perm], self.zero)
            frames = []
            for fid in self.fids:
                oMf = pin.updateFramePlacement(pm, pd, fid)
                R = oMf.rotation.copy()
                nu = pin.getFrameVelocity(pm, pd, fid, _LOCAL).linear.copy()
                J = pin.getFrameJacobian(pm, pd, fid, _LOCAL)
                v_dq, v_dv = pin.getFrameVelocityDerivatives(pm, pd, fid, _LOCAL)
                frames.append(
                    (
                        gtsam.Pose3(gtsam.Rot3(R), oMf.translation.copy()),
                        R @ nu,
                        J[_PIN_TO_GTSAM][:, self.back],
                        (R @ (v_dq[:3] - pin.skew(nu) @ J[3:]))[:, self.back],
                        (R @ v_dv[:3])[:, self.back],
                    )
                )
            self._cache = (key, frames)
        return self._cache[1][i]


class KinematicLinkResidual(Residual):
    """One unit's link at one node: keys ``[q_k, q̇_k, X_u,k, W_u,k]``, 9 rows ``[e_pose; e_vel]``."""

    __slots__ = ("_kinematics", "k", "unit")

    def __init__(self, kinematics: _Kinematics, unit: int, k: int, noise) -> None:
        u = kinematics.units[unit]
        super().__init__([keys.Q(k), keys.V(k), keys.X(u, k), keys.W(u, k)], noise)
        self.k, self.unit, self._kinematics = int(k), int(unit), kinematics

    def evaluate(self, values, jacobians=False):
        q, v = values.atVector(self.keys[0]), values.atVector(self.keys[1])
        X, W = values.atPose3(self.keys[2]), values.atVector(self.keys[3])
        T, vel, J, dvel_dq, dvel_dv = self._kinematics.frame(q, v, self.unit)
        e = np.empty(9)
        if not jacobians:
            e[:6] = gtsam.Pose3.Logmap(T.between(X))
            e[6:] = W - vel
            return e, None
        H_between = np.zeros((6, 6), order="F")
        E = T.between(X, H_between, None)
        H_log = np.zeros((6, 6), order="F")
        e[:6] = gtsam.Pose3.Logmap(E, H_log)
        e[6:] = W - vel
        H_q = np.empty((9, J.shape[1]))
        H_q[:6] = H_log @ H_between @ J
        H_q[6:] = -dvel_dq
        H_v = np.zeros((9, J.shape[1]))
        H_v[6:] = -dvel_dv
        H_X = np.zeros((9, 6))
        H_X[:6] = H_log
        H_W = np.zeros((9, 3))
        H_W[6:] = np.eye(3)
        return e, [H_q, H_v, H_X, H_W]

    VECTORISED_FROM = 16
    """Fewer links than this are linearised one by one (the vectorised form's fixed cost is
    higher: 0.33 ms against 0.18 ms for one node's three links)."""

    @classmethod
    def batch(cls, residuals):
        if len(residuals) < cls.VECTORISED_FROM:
            return GenericBatch(residuals)
        return KinematicLinkBatch(residuals)


class KinematicLinkBatch(ResidualBatch):
    """Kinematic links linearised outside GTSAM, all at once.

    Same residual, Jacobians and noise as :class:`KinematicLinkResidual`, but each
    node's Pinocchio pass serves all its units, with one reused ``pin.Data``, and the
    SE(3) algebra of every link runs vectorised (:mod:`gaitsam.factors.geometry`).
    The diagonal noise lets each link split exactly into a pose part on
    ``(q_k, X_u,k)`` and a velocity part on ``(q_k, q̇_k, W_u,k)``, both within the
    three-key Python ``JacobianFactor`` constructor.
    """

    def __init__(self, residuals: Sequence[KinematicLinkResidual]) -> None:
        super().__init__(residuals)
        self._kinematics = residuals[0]._kinematics if residuals else None
        order = sorted(range(len(self.residuals)), key=lambda i: self.residuals[i].k)
        self._order = np.array(order, dtype=np.int64)
        self._nodes: list[tuple[int, int, list[int]]] = []  # (q key, v key, residual indices)
        for i in order:
            r = self.residuals[i]
            if not self._nodes or self._nodes[-1][0] != r.keys[0]:
                self._nodes.append((r.keys[0], r.keys[1], []))
            self._nodes[-1][2].append(i)
        self._inv_sigma = np.stack([1.0 / r.noise.sigmas() for r in self.residuals]) if residuals else None

    def _gather(self, values: gtsam.Values, with_derivatives: bool) -> dict:
        """FK of every node (one Pinocchio pass each) and the unit variables, per residual."""
        kin = self._kinematics
        pm, pd = kin.model.model, kin.model.data
        perm = kin.perm
        n = len(self.residuals)
        R = np.empty((n, 3, 3))
        p = np.empty((n, 3))
        nu = np.empty((n, 3))
        X = np.empty((n, 4, 4))
        W = np.empty((n, 3))
        if with_derivatives:
            J = np.empty((n, 6, perm.size))
            v_dq = np.empty((n, 3, perm.size))
            v_dv = np.empty((n, 3, perm.size))
        for kq, kv, members in self._nodes:
            q, v = values.atVector(kq)[perm], values.atVector(kv)[perm]
            if with_derivatives:
                pin.computeForwardKinematicsDerivatives(pm, pd, q, v, kin.zero)
            else:
                pin.forwardKinematics(pm, pd, q, v)
            for i in members:
                r = self.residuals[i]
                fid = kin.fids[r.unit]
                oMf = pin.updateFramePlacement(pm, pd, fid)
                R[i] = oMf.rotation
                p[i] = oMf.translation
                nu[i] = pin.getFrameVelocity(pm, pd, fid, _LOCAL).linear
                X[i] = values.atPose3(r.keys[2]).matrix()
                W[i] = values.atVector(r.keys[3])
                if with_derivatives:
                    J[i] = pin.getFrameJacobian(pm, pd, fid, _LOCAL)
                    dq, dv = pin.getFrameVelocityDerivatives(pm, pd, fid, _LOCAL)
                    v_dq[i] = dq[:3]
                    v_dv[i] = dv[:3]
        out = {"R": R, "p": p, "nu": nu, "X": X, "W": W}
        if with_derivatives:
            out.update(J=J, v_dq=v_dq, v_dv=v_dv)
        return out

    @staticmethod
    def _residuals(g: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``E = T⁻¹X`` (N, 4, 4), ``e_pose = Log(E)`` (N, 6) and ``e_vel`` (N, 3)."""
        T = np.zeros_like(g["X"])
        T[:, :3, :3] = g["R"]
        T[:, :3, 3] = g["p"]
        T[:, 3, 3] = 1.0
        E = relative_poses(T, g["X"])
        e_vel = g["W"] - np.einsum("nij,nj->ni", g["R"], g["nu"])
        return E, pose_logmap(E), e_vel

    def error(self, values: gtsam.Values) -> float:
        """``½ Σ ‖whitened residual‖²`` over every link (GTSAM's factor error)."""
        if not self.residuals:
            return 0.0
        _, e_pose, e_vel = self._residuals(self._gather(values, with_derivatives=False))
        w = self._inv_sigma
        return 0.5 * float(np.sum((w[:, :6] * e_pose) ** 2) + np.sum((w[:, 6:] * e_vel) ** 2))

    def jacobian_factors(self, values: gtsam.Values) -> list[list[gtsam.JacobianFactor]]:
        """Per link, its pose and velocity parts linearised at ``values`` (whitened).

        ``∂(T⁻¹X)/∂T = −Ad(E⁻¹)`` and ``T(q + dq) = T · Exp(J dq)``; the velocity
        derivative is ``R (∂ν/∂q − [ν]× J_ω)`` (Pinocchio's LOCAL_WORLD_ALIGNED velocity
        derivative is not the derivative of the world velocity).
        """
        if not self.residuals:
            return []
        back = self._kinematics.back
        g = self._gather(values, with_derivatives=True)
        E, e_pose, e_vel = self._residuals(g)
        H_log = pose_logmap_derivative(e_pose)
        H_between = -pose_adjoints(inverse_poses(E))
        J = g["J"]
        R = g["R"]
        w = self._inv_sigma
        wp, wv = w[:, :6, None], w[:, 6:, None]
        Hq_pose = wp * (H_log @ H_between @ J[:, _PIN_TO_GTSAM])[:, :, back]
        H_X = wp * H_log
        Hq_vel = -wv * (R @ (g["v_dq"] - skew(g["nu"]) @ J[:, 3:]))[:, :, back]
        Hv_vel = -wv * (R @ g["v_dv"])[:, :, back]
        H_W = wv * np.eye(3)
        b_pose = -w[:, :6] * e_pose
        b_vel = -w[:, 6:] * e_vel
        out = []
        for i, r in enumerate(self.residuals):
            kq, kv, kx, kw = r.keys
            out.append(
                [
                    jacobian_factor([kq, kx], [Hq_pose[i], H_X[i]], b_pose[i]),
                    jacobian_factor([kq, kv, kw], [Hq_vel[i], Hv_vel[i], H_W[i]], b_vel[i]),
                ]
            )
        return out


class LinkFamily(Family):
    """The kinematic link of every unit at every node.

    Parameters
    ----------
    config : LinkConfig
    model : gaitsam.model.LowerLimbModel
    units : sequence of str
    """

    name = "link"

    def __init__(self, config: LinkConfig, model, units: Sequence[str]) -> None:
        self.config = config
        self.kinematics = _Kinematics(model, units)
        self.noise = gtsam.noiseModel.Diagonal.Sigmas(config.sigmas())

    def node(self, k: int, values) -> Bundle:
        return Bundle(
            residuals=[
                KinematicLinkResidual(self.kinematics, i, k, self.noise) for i in range(len(self.kinematics.units))
            ]
        )
