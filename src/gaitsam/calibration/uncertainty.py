"""The calibration's uncertainty in the per-sample covariance of the joint coordinates.

A trial is estimated with one calibrated subject, whose error is constant over the trial
and which walking cannot identify: each unit's pose gives 6 measurements for the 6
coordinates it hangs on (18 for 18), so an error of a unit's pose on its segment, of a hip
centre or of a segment length moves q without leaving a residual.  The estimator's
covariance therefore knows nothing of it, and its bands are overconfident.

This stage adds it.  The calibration's covariance ``C`` (:func:`calibration_covariance`)
is over the 28 calibrated quantities of :func:`parameter_names`, from the Monte Carlo
through the calibration that ``gaitsam calibrate subject`` runs
(:func:`gaitsam.calibration.chain.calibration_uncertainty`).  Each principal direction
``m_k = √λ_k v_k`` of ``C`` is one plausible calibration error.  For each, at every
sampled frame, the estimate's own unit poses ``Z_u = T_u(q̂; subject)`` are solved again
for q by the model's inverse geometry with the subject moved by ``±m_k``; linearised at
``q̂`` (the moves are a degree or a few millimetres), that is one Gauss-Newton step::

    Δq(±m_k) = −(Jᵀ W J + P)⁻¹ Jᵀ W r(±m_k),   r_u = Log(Z_u⁻¹ T_u(q̂; subject ± m_k))

(``J`` the units' LOCAL pose Jacobians, ``W`` the inverse geometry's weights, ``P`` a weak
pull on the legs that bounds the step near a straight knee).  The central difference
``d_k = (Δq(+m_k) − Δq(−m_k)) / 2`` is the coordinates' response, and

    Σ_cal(t) = Σ_k d_k d_kᵀ,      Σ(t) = Σ_est(t) + Σ_cal(t)

per sample: on the diagonal ``σ² = σ_est² + σ_cal²``.  ``q`` is not changed.  The
frames are taken every ``step_s`` (the response follows the posture, which changes over a
stride, not a sample) and ``Σ_cal`` is interpolated linearly between them (a convex
combination of covariances stays one).

Inverse geometry follows the unit poses exactly; an estimator does not (its motion model, its
joint priors such as the mean-angle prior, its IMU factors resist part of a constant offset),
so ``Σ_cal`` from inverse geometry can be wider than the error the calibration actually puts
into an estimate (``scripts/bench_calibration_response.py`` measures both).  Given a way to
estimate the trial again (``reestimate``, a function of a subject), the stage measures the
estimator's own response (:func:`estimator_response_scale`): it estimates the trial with a
few calibration errors ``θ_s ~ N(0, C)`` and compares, per DoF, the estimates' moves with the
inverse geometry's response to the *same* ``θ_s`` at the same frames.  The ratio ``s_j`` of
their RMS scales the response, ``Σ_cal ← S Σ_cal S`` with ``S = diag(s)``: the posture-dependent
shape stays inverse geometry's, the size becomes the estimator's.  Paired on the same errors,
the ratio needs only a few samples.

Where the subject carries no uncertainty (a subject file written without it, or with
``--uncertainty-samples 0``; the statistical perturbation of a simulator preset) the
stage says so in its report and the bands stay the estimator's own.
"""

from __future__ import annotations

import copy
import math
import time

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from gaitsam.conventions import COORDINATE_INDEX, COORDINATE_NAMES, N_DOF, UNIT_NAMES, is_angular
from gaitsam.model import KNEE_FLEXION_LIMIT_RAD
from gaitsam.subject import Subject

STEP_S = 0.05
"""Frames sampled for the propagation: one every this (the result is interpolated between).  The
response of the sagittal angles changes fast near a straight knee: against every 0.02 s, the
σ interpolated from every 0.05 s is within 10–25 % on 95 % of the samples, from every 0.1 s within
40–70 %."""
POSITION_SIGMA_M = 0.01
ROTATION_SIGMA_RAD = np.deg2rad(3.0)
"""The inverse geometry's weights of a unit pose (as :meth:`LowerLimbModel.inverse_geometry`)."""
KNEE_LIMIT_SIGMA_RAD = np.deg2rad(1.0)
"""The soft knee-extension limit of the inverse geometry (beyond ``KNEE_FLEXION_LIMIT_RAD``)."""
GN_ITERATIONS = 3
STEP_TOLERANCE = 1e-4
DAMPING = 1e-6
"""Gauss-Newton steps of the re-solve (at most; it stops when a step moves q by less than
STEP_TOLERANCE, rad or m), and their Levenberg-Marquardt damping (relative)."""
EIGENVALUE_FLOOR = 1e-14
"""Principal directions of the calibration covariance below this variance are dropped."""

_AXES = ("x", "y", "z")
SIDES = ("r", "l")


def parameter_names(units: tuple[str, ...] = UNIT_NAMES) -> list[str]:
    """The calibrated quantities whose covariance the stage propagates, in order.

    Per unit ``{unit}.rotation_{x,y,z}`` (rad: the error of its pose on its segment, a
    rotation about the segment's axes, ``R = Exp(ω) R_calibrated``) and
    ``{unit}.position_{x,y,z}`` (m, in the segment frame); per side
    ``hip_centre_{side}.{x,y,z}`` (m, in the sacrum unit's frame, where the estimator sees
    it), ``femur_length_{side}`` and ``tibia_length_{side}`` (m).
    """
    names = [f"{u}.{kind}_{a}" for u in units for kind in ("rotation", "position") for a in _AXES]
    names += [f"hip_centre_{s}.{a}" for s in SIDES for a in _AXES]
    names += [f"{seg}_length_{s}" for s in SIDES for seg in ("femur", "tibia")]
    return names


def _hip_in_sacrum(subject: Subject, side: str) -> np.ndarray:
    T = subject.units["sacrum"].segment_T_unit
    return T[:3, :3].T @ (subject.hip_centre(side) - T[:3, 3])


def calibration_parameters(sample: Subject, reference: Subject) -> np.ndarray:
    """The vector of :func:`parameter_names` taking ``reference`` to ``sample``."""
    out = []
    for u in reference.units:
        R_ref, R = reference.units[u].segment_T_unit[:3, :3], sample.units[u].segment_T_unit[:3, :3]
        out += list(Rotation.from_matrix(R @ R_ref.T).as_rotvec())
        out += list(sample.units[u].segment_T_unit[:3, 3] - reference.units[u].segment_T_unit[:3, 3])
    for side in SIDES:
        out += list(_hip_in_sacrum(sample, side) - _hip_in_sacrum(reference, side))
    for side in SIDES:
        for seg in ("femur", "tibia"):
            out.append(getattr(sample, f"{seg}_length_{side}") - getattr(reference, f"{seg}_length_{side}"))
    return np.asarray(out, dtype=float)


def perturbed_subject(reference: Subject, theta: np.ndarray) -> Subject:
    """A copy of ``reference`` moved by ``theta`` (:func:`parameter_names` order); the
    inverse of :func:`calibration_parameters`."""
    theta = np.asarray(theta, dtype=float)
    out = copy.deepcopy(reference)
    out.calibration_uncertainty = None
    k = 0
    for u in reference.units:
        T = np.array(reference.units[u].segment_T_unit, dtype=float)
        T[:3, :3] = Rotation.from_rotvec(theta[k : k + 3]).as_matrix() @ T[:3, :3]
        T[:3, 3] = T[:3, 3] + theta[k + 3 : k + 6]
        out.units[u].segment_T_unit = T
        k += 6
    S = out.units["sacrum"].segment_T_unit
    for side in SIDES:
        h = _hip_in_sacrum(reference, side) + theta[k : k + 3]
        setattr(out, f"hip_centre_{side}", S[:3, :3] @ h + S[:3, 3])
        k += 3
    for side in SIDES:
        for seg in ("femur", "tibia"):
            setattr(out, f"{seg}_length_{side}", getattr(reference, f"{seg}_length_{side}") + theta[k])
            k += 1
    return out


def calibration_covariance(subject: Subject) -> tuple[np.ndarray | None, str]:
    """The covariance of :func:`parameter_names` the subject's calibration recorded, and where
    it comes from.

    The full matrix when the subject file holds it (``[calibration.uncertainty.covariance]``,
    written by ``gaitsam calibrate subject``), else a diagonal from the standard deviations of
    older files (correlations unknown: between the hip centre and the femur length, for one);
    ``None`` with the reason when nothing was recorded.
    """
    unc = getattr(subject, "calibration_uncertainty", None)
    names = parameter_names(tuple(subject.units))
    if not unc:
        return None, "the subject file records no calibration uncertainty ([calibration.uncertainty])"
    cov = unc.get("covariance")
    if isinstance(cov, dict) and "matrix" in cov:
        recorded = list(cov.get("parameters", []))
        C = np.asarray(cov["matrix"], dtype=float)
        if recorded != names or C.shape != (len(names), len(names)):
            raise ValueError(
                f"[calibration.uncertainty.covariance] of subject {subject.name!r} is over {len(recorded)} parameters "
                f"{recorded[:3]}...; expected {len(names)} ({names[:3]}...): recalibrate with gaitsam calibrate subject"
            )
        return 0.5 * (C + C.T), "covariance of the calibration's Monte Carlo samples"
    if not all(u in unc for u in subject.units):
        note = unc.get("note", "no standard deviations")
        return None, f"the subject's calibration uncertainty holds no usable spread ({note})"
    std = []
    for u in subject.units:
        std += list(np.deg2rad(unc[u]["rotation_std_deg"])) + list(1e-3 * np.asarray(unc[u]["position_std_mm"]))
    for side in SIDES:
        std += list(1e-3 * np.asarray(unc[f"hip_centre_{side}_std_mm"]))
    for side in SIDES:
        for seg in ("femur", "tibia"):
            std.append(1e-3 * unc[f"{seg}_length_{side}_std_mm"])
    return np.diag(np.square(std)), "standard deviations of the calibration (no covariance recorded: diagonal)"


def principal_errors(C: np.ndarray) -> np.ndarray:
    """``√λ_k v_k`` for each principal direction of ``C`` (rows), ``Σ_k m_k m_kᵀ = C``."""
    lam, V = np.linalg.eigh(C)
    keep = lam > EIGENVALUE_FLOOR
    return (V[:, keep] * np.sqrt(lam[keep])).T


def _weights() -> np.ndarray:
    # Pinocchio's [v; ω] order of log6.
    return np.r_[np.full(3, 1.0 / POSITION_SIGMA_M), np.full(3, 1.0 / ROTATION_SIGMA_RAD)]


_KNEES = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])


def resolve(model, unit_poses_inv: list, fids: list[int], q0: np.ndarray, *, iterations: int = GN_ITERATIONS):
    """q meeting the unit poses (their inverses ``unit_poses_inv``, frames ``fids``) with ``model``,
    by Gauss-Newton from ``q0``: the objective of :meth:`LowerLimbModel.inverse_geometry` (its
    weights, its soft knee-extension limit, without the θ_M pull, negligible in its final stage),
    in a few steps from a start that is a degree or a few millimetres away."""
    w = np.tile(_weights(), len(fids))
    q = np.array(q0, dtype=float)
    # The limit as the model has it, or where the estimate already is beyond it: the re-solve
    # measures the calibration's effect, not the estimate's distance to the limit.
    limit = np.maximum(KNEE_FLEXION_LIMIT_RAD, q[_KNEES])
    for _ in range(iterations):
        pin.computeJointJacobians(model.model, model.data, model.to_pin(q))
        pin.updateFramePlacements(model.model, model.data)
        res, jac = [], []
        for z, f in zip(unit_poses_inv, fids):
            err = z * model.data.oMf[f]
            res.append(pin.log6(err).vector)
            jac.append(
                model.jacobian_to_gaitsam(pin.Jlog6(err) @ pin.getFrameJacobian(model.model, model.data, f, pin.LOCAL))
            )
        r, J = w * np.concatenate(res), w[:, None] * np.vstack(jac)
        over = np.maximum(q[_KNEES] - limit, 0.0) / KNEE_LIMIT_SIGMA_RAD
        H, g = J.T @ J, J.T @ r
        H[_KNEES, _KNEES] += np.where(over > 0, 1.0 / KNEE_LIMIT_SIGMA_RAD**2, 0.0)
        g[_KNEES] += over / KNEE_LIMIT_SIGMA_RAD
        step = np.linalg.solve(H + DAMPING * np.diag(np.diag(H)) + 1e-12 * np.eye(N_DOF), -g)
        q += step
        if np.max(np.abs(step)) < STEP_TOLERANCE:
            break
    return q


def coordinate_covariance(subject: Subject, q: np.ndarray, C: np.ndarray, *, model=None) -> np.ndarray:
    """``Σ_cal`` (K, 18, 18) at each configuration of ``q`` (K, 18): the calibration's
    covariance ``C`` propagated through the inverse geometry (module docstring)."""
    from gaitsam.model import LowerLimbModel

    q = np.atleast_2d(np.asarray(q, dtype=float))
    base = model if model is not None else LowerLimbModel(subject)
    modes = principal_errors(C)
    perturbed = [LowerLimbModel(perturbed_subject(subject, s * m)) for m in modes for s in (1.0, -1.0)]
    fids = [base.frame_id(u) for u in subject.units]  # the same in every model (one build)
    out = np.zeros((q.shape[0], N_DOF, N_DOF))
    for i, qi in enumerate(q):
        pin.framesForwardKinematics(base.model, base.data, base.to_pin(qi))
        Z_inv = [base.data.oMf[f].inverse() for f in fids]
        dq = np.array([resolve(m, Z_inv, fids, qi) for m in perturbed]) - qi
        # The spread of the 2K solutions about the estimate: Σ_k m_k m_kᵀ = C for a linear
        # response; where the knee meets its limit the two sides differ and both count.
        out[i] = 0.5 * dq.T @ dq
    return out


RESPONSE_SAMPLES = 4
"""Calibration errors the estimator's response is measured with (each one re-estimate of the trial)."""
RESPONSE_STEP_S = 0.25
"""The frames the estimator's and inverse geometry's responses are compared at."""


def estimator_response_scale(
    subject: Subject,
    t: np.ndarray,
    q: np.ndarray,
    C: np.ndarray,
    reestimate,
    *,
    samples: int = RESPONSE_SAMPLES,
    step_s: float = RESPONSE_STEP_S,
    seed: int = 0,
    model=None,
) -> tuple[np.ndarray, dict]:
    """Per DoF, the RMS of the estimator's response to sampled calibration errors over inverse
    geometry's response to the same errors (18,), and the report.

    ``reestimate(subject)`` estimates the same trial with another subject and returns its
    ``(t, q)``; it is called ``samples`` times, with ``subject`` moved by ``θ_s ~ N(0, C)``.
    The estimate's move ``q_s − q`` is compared, at one frame per ``step_s``, with the
    inverse-geometry re-solve of the estimate's unit poses under the same ``θ_s`` (the
    propagation of :func:`coordinate_covariance`).
    """
    from gaitsam.model import LowerLimbModel

    cpu, wall = time.process_time(), time.perf_counter()
    t, q = np.asarray(t, dtype=float), np.asarray(q, dtype=float)
    base = model if model is not None else LowerLimbModel(subject)
    fids = [base.frame_id(u) for u in subject.units]
    idx = sample_frames(t, step_s)
    Z_inv = []
    for qi in q[idx]:
        pin.framesForwardKinematics(base.model, base.data, base.to_pin(qi))
        Z_inv.append([base.data.oMf[f].inverse() for f in fids])
    L = np.linalg.cholesky(0.5 * (C + C.T) + EIGENVALUE_FLOOR * np.eye(C.shape[0]))
    rng = np.random.default_rng([seed, 16, 2])
    estimator_sq, geometry_sq = np.zeros(N_DOF), np.zeros(N_DOF)
    for _ in range(samples):
        moved = perturbed_subject(subject, L @ rng.standard_normal(C.shape[0]))
        t_s, q_s = reestimate(moved)
        t_s, q_s = np.asarray(t_s, dtype=float), np.asarray(q_s, dtype=float)
        inside = (t[idx] >= t_s[0]) & (t[idx] <= t_s[-1])
        on = np.column_stack([np.interp(t[idx], t_s, q_s[:, j]) for j in range(N_DOF)]) - q[idx]
        m = LowerLimbModel(moved)
        ik = np.array([resolve(m, z, fids, qi) for z, qi in zip(Z_inv, q[idx])]) - q[idx]
        estimator_sq += np.sum(on[inside] ** 2, axis=0)
        geometry_sq += np.sum(ik[inside] ** 2, axis=0)
    scale = np.sqrt(estimator_sq / np.where(geometry_sq > 0, geometry_sq, np.inf))
    report = {
        "samples": int(samples),
        "frames_compared": int(idx.size),
        "scale": {n: float(scale[j]) for j, n in enumerate(COORDINATE_NAMES)},
        "cpu_s": time.process_time() - cpu,
        "wall_s": time.perf_counter() - wall,
    }
    return scale, report


def sample_frames(t: np.ndarray, step_s: float) -> np.ndarray:
    """Indices of the frames the propagation is computed at: one per ``step_s``, first and last included."""
    t = np.asarray(t, dtype=float)
    if t.size <= 2 or step_s <= 0:
        return np.arange(t.size)
    grid = np.arange(t[0], t[-1], step_s)
    idx = np.clip(np.searchsorted(t, grid), 0, t.size - 1)
    return np.unique(np.r_[idx, t.size - 1])


def interpolate_covariance(t: np.ndarray, t_samples: np.ndarray, cov_samples: np.ndarray) -> np.ndarray:
    """Covariances (K, n, n) at ``t_samples`` linearly interpolated onto ``t`` (held beyond the ends)."""
    t, t_samples = np.asarray(t, dtype=float), np.asarray(t_samples, dtype=float)
    if t_samples.size == 1:
        return np.repeat(cov_samples, t.size, axis=0)
    j = np.clip(np.searchsorted(t_samples, t, side="right") - 1, 0, t_samples.size - 2)
    a = np.clip((t - t_samples[j]) / (t_samples[j + 1] - t_samples[j]), 0.0, 1.0)[:, None, None]
    return (1.0 - a) * cov_samples[j] + a * cov_samples[j + 1]


def calibration_coordinate_covariance(
    subject: Subject,
    t: np.ndarray,
    q: np.ndarray,
    *,
    step_s: float = STEP_S,
    reestimate=None,
    response_samples: int = RESPONSE_SAMPLES,
) -> tuple[np.ndarray | None, dict]:
    """``Σ_cal`` (N, 18, 18) along an estimate (``t`` (N,), ``q`` (N, 18)) and the report;
    ``None`` (and why, in the report) when the subject records no calibration uncertainty.

    With ``reestimate`` (:func:`estimator_response_scale`) the response is scaled to the
    estimator's own, measured with ``response_samples`` re-estimates."""
    cpu, wall = time.process_time(), time.perf_counter()
    C, source = calibration_covariance(subject)
    if C is None:
        return None, {"applied": False, "reason": source, "bands": "the estimator's covariance alone"}
    idx = sample_frames(t, step_s)
    cov_k = coordinate_covariance(subject, np.asarray(q)[idx], C)
    response = None
    if reestimate is not None:
        scale, response = estimator_response_scale(subject, t, q, C, reestimate, samples=response_samples)
        cov_k = scale[None, :, None] * cov_k * scale[None, None, :]
    cov = interpolate_covariance(t, np.asarray(t)[idx], cov_k)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    report = {
        "applied": True,
        "source": source,
        "principal_errors": int(principal_errors(C).shape[0]),
        "frames_propagated": int(idx.size),
        "step_s": float(step_s),
        "median_std": {
            n: float(np.median(std[:, j]) * (180.0 / math.pi if is_angular(n) else 100.0))
            for j, n in enumerate(COORDINATE_NAMES)
        },
        "median_std_units": "deg for rotations, cm for translations",
        "response": "the estimator's (inverse geometry's scaled)" if response else "inverse geometry's",
        "cpu_s": time.process_time() - cpu,
        "wall_s": time.perf_counter() - wall,
    }
    if response:
        report["estimator_response"] = response
    return cov, report


def add_calibration_uncertainty(
    trajectory, subject: Subject, *, step_s: float = STEP_S, enabled: bool = True, reestimate=None
):
    """The calibration stage of the pipeline: ``trajectory`` with ``Σ_cal`` added to its
    ``q_cov`` (in place; ``q`` unchanged), and the stage's report.

    ``reestimate(subject) -> (t, q)`` (the same estimator on the same trial) scales the
    response to the estimator's own (:func:`estimator_response_scale`; costs
    :data:`RESPONSE_SAMPLES` estimates); without it the response is inverse geometry's.

    A trajectory without a covariance keeps none (there is no band to widen), and ``enabled``
    False (``gaitsam run --no-calibration-bands``) leaves it as it is: the report says so.
    """
    if not enabled:
        return trajectory, {"applied": False, "reason": "turned off (calibration_bands = False)"}
    if trajectory.q_cov is None:
        return trajectory, {"applied": False, "reason": "the estimator gives no covariance"}
    if len(trajectory) == 0:
        return trajectory, {"applied": False, "reason": "empty trajectory"}
    cov, report = calibration_coordinate_covariance(
        subject, trajectory.t, trajectory.q, step_s=step_s, reestimate=reestimate
    )
    if cov is not None:
        trajectory.q_cov = trajectory.q_cov + cov
    return trajectory, report


__all__ = [
    "add_calibration_uncertainty",
    "calibration_coordinate_covariance",
    "calibration_covariance",
    "calibration_parameters",
    "coordinate_covariance",
    "estimator_response_scale",
    "interpolate_covariance",
    "parameter_names",
    "perturbed_subject",
    "principal_errors",
    "sample_frames",
]
