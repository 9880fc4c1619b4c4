"""Multibody kinematics optimisation (MKO) of gaitsam's 18-DoF model on a trial's markers.

This is the same-model reference of a marker-driven session: the paper judged its
estimates against stereophotogrammetry processed by MKO *on the same model*, so that
the comparison is not blurred by the differences between two models' joint
definitions.  Two steps:

1. **Scaling and marker placement** (:func:`calibrate_marker_model`), from a static
   trial or, lacking one, from frames of the trial itself:

   - the pelvis frame follows ISB from the ASIS and mid-PSIS (origin mid-ASIS); the hip
     centres come from Harrington et al. 2007 (or Bell 1989) in it;
   - the knee centre is the epicondyles' midpoint, or the knee centre the file stores
     (Plug-in-Gait, CGM) with the lateral epicondyle; the knee axis joins the lateral
     epicondyle to the medial one or to that centre; the ankle centre likewise from the
     malleoli or the file's ankle centre.  A set with marker clusters but no knee or
     ankle landmarks gets functional ones: the SARA axis and SCoRE centre between the
     clusters (:func:`functional_joint`), the knee centre moved along the axis to where
     the model's femur, perpendicular to it, meets it;
   - femur and tibia frames: Y from the distal to the proximal joint centre, Z along the
     knee axis (pointing right), as :mod:`gaitsam.calibration.anatomy` builds them;
   - the foot: in a static trial it takes the tibia's orientation (static ankle angles
     are zero, the Conventional Gait Model's "foot flat"); from a walking trial its X
     axis is the heel-to-toe line (ankle centre to toe without a heel marker), turned
     about the knee axis so that it is level while the foot is flat on the floor
     (:func:`foot_flat_pitch`) and made orthogonal to that axis: flexion is zero for a
     level foot under a vertical shank, and inversion is zero in the calibration frames
     on average;
   - segment lengths are the mean distances between joint centres, the heel and toe
     points the mean heel and toe markers in the foot frame; the model's posture in
     each calibration frame is fitted to these frames, and every skin marker of the
     set is placed, as a virtual marker, at its mean position in its segment's frame.

2. **The per-frame fit** (:class:`MultibodyKinematics`): for every frame,
   ``min_q Σ_m ‖x_m − FK_m(q)‖² / σ_m² + Σ_j (q_j − θ_M,j)² / σ_θ²`` over the markers
   present in that frame, by Gauss–Newton with Levenberg–Marquardt damping on
   Pinocchio's analytic Jacobians, each frame warm-started at the previous solution.
   The weak θ_M pull (σ = 180° by default: it biases a well-seen DoF by hundredths of a
   degree, 0.75° at σ = 30°) only keeps a DoF the markers barely see from
   wandering; its residuals and the markers' are reported per frame and per marker.

References
----------
Ehrig, Taylor, Duda & Heller, "A survey of formal methods for determining the centre of
rotation of ball joints", J. Biomech. 39:2798–2809, 2006 (SCoRE); and "... functional axes
of rotation of human joints", J. Biomech. 40:2150–2157, 2007 (SARA).
Lu & O'Connor, "Bone position estimation from skin marker co-ordinates using global
optimisation with joint constraints", J. Biomech. 32:129–134, 1999.
Mallat et al., IEEE TNSRE 29:1300–1311, 2021 (Sec. II.E: the reference).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from gaitsam.calibration.anatomy import AnatomicalCalibration, hip_joint_centres
from gaitsam.conventions import N_DOF, THETA_M
from gaitsam.mocap.marker_sets import MarkerLookup, MarkerSet, landmark_point, segment_markers
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject

WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
SIDES = ("r", "l")


class MarkerModelError(ValueError):
    """Markers that cannot scale the model; the message names the landmark and what to add."""


@dataclass
class MarkerModel:
    """A scaled subject with the set's skin markers placed on its segments.

    Attributes
    ----------
    subject : Subject
        Skeleton (hip centres, segment lengths, heel and toe points); its units are the
        template's until a session places them.
    markers : dict of str to (str, (3,) array)
        Trial label → (segment, position in the segment frame, m).
    calibration_q : (K, 18) array
        The model's posture in each calibration frame.
    report : dict
        Where the landmarks came from, pelvis width and depth, lengths, the posture fit.
    """

    subject: Subject
    markers: dict[str, tuple[str, np.ndarray]]
    calibration_q: np.ndarray
    report: dict = field(default_factory=dict)


def _frame(origin: np.ndarray, y_axis: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
    """(K, 4, 4) frames with Y along ``y_axis`` and Z as close as possible to ``z_hint`` (rows (K, 3))."""
    y = y_axis / np.linalg.norm(y_axis, axis=1, keepdims=True)
    x = np.cross(y, z_hint)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, y)
    T = np.tile(np.eye(4), (origin.shape[0], 1, 1))
    T[:, :3, :3] = np.stack([x, y, z], axis=2)
    T[:, :3, 3] = origin
    return T


def _point(marker_set: MarkerSet, lookup: MarkerLookup, landmark: str) -> tuple[np.ndarray | None, str | None]:
    point = landmark_point(marker_set, lookup, landmark)
    return (None, None) if point is None else (lookup.point(point), point)


def anatomical_frames(
    marker_set: MarkerSet, lookup: MarkerLookup, *, hjc_method: str = "harrington", static: bool = False
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict]:
    """Segment frames (K, 4, 4) built from the landmarks in every frame of ``lookup``.

    Returns the frames, the landmark trajectories used (heel and toe included) and a
    report naming each landmark's source.  See the module docstring for the definitions.
    """
    report: dict = {"hjc_method": hjc_method, "landmarks": {}}

    def need(name: str, why: str) -> np.ndarray:
        p, source = _point(marker_set, lookup, name)
        if p is None:
            options = " or ".join(marker_set.landmarks.get(name, ())) or "none in the set"
            raise MarkerModelError(f"marker set {marker_set.name!r}: no {name} ({options}), needed for {why}")
        report["landmarks"][name] = source
        return p

    asis_r, asis_l = need("asis_r", "the pelvis frame"), need("asis_l", "the pelvis frame")
    mid_psis = need("mid_psis", "the pelvis frame")
    mid_asis = 0.5 * (asis_r + asis_l)
    z_p = asis_r - asis_l
    width = np.linalg.norm(z_p, axis=1)
    z_p /= width[:, None]
    forward = mid_asis - mid_psis
    depth = np.linalg.norm(forward, axis=1)
    x_p = forward - np.sum(forward * z_p, axis=1, keepdims=True) * z_p
    x_p /= np.linalg.norm(x_p, axis=1, keepdims=True)
    pelvis = np.tile(np.eye(4), (mid_asis.shape[0], 1, 1))
    pelvis[:, :3, :3] = np.stack([x_p, np.cross(z_p, x_p), z_p], axis=2)
    pelvis[:, :3, 3] = mid_asis
    pw, pd = float(np.nanmean(width)), float(np.nanmean(depth))
    hjc_local = hip_joint_centres(pw, pd, hjc_method)
    report.update(pelvis_width_m=pw, pelvis_depth_m=pd)
    frames = {"pelvis": pelvis}
    points: dict[str, np.ndarray] = {}
    for side in SIDES:
        outward = 1.0 if side == "r" else -1.0
        hjc = np.einsum("kij,j->ki", pelvis[:, :3, :3], hjc_local[side]) + mid_asis
        centres = {}
        for joint, lateral, medial in (
            ("knee", "lateral_epicondyle", "medial_epicondyle"),
            ("ankle", "lateral_malleolus", "medial_malleolus"),
        ):
            lat, lat_src = _point(marker_set, lookup, f"{lateral}_{side}")
            med, med_src = _point(marker_set, lookup, f"{medial}_{side}")
            centre, centre_src = _point(marker_set, lookup, f"{joint}_centre_{side}")
            if lat is not None and med is not None:
                centres[joint] = (0.5 * (lat + med), outward * (lat - med))
                report["landmarks"][f"{joint}_centre_{side}"] = f"midpoint of {lat_src} and {med_src}"
            elif lat is not None and centre is not None:
                centres[joint] = (centre, outward * (lat - centre))
                report["landmarks"][f"{joint}_centre_{side}"] = f"{centre_src} (axis towards {lat_src})"
            else:
                proximal, distal = ("femur", "tibia") if joint == "knee" else ("tibia", "foot")
                functional = _functional_joint(marker_set, lookup, f"{proximal}_{side}", f"{distal}_{side}")
                if functional is None:
                    raise MarkerModelError(
                        f"marker set {marker_set.name!r}: the {joint} of side {side} needs its {lateral} with the "
                        f"{medial} or with a {joint} centre stored in the file, or three markers on each of its "
                        f"{proximal} and {distal} for a functional centre; the trial has "
                        f"{lat_src or 'no lateral marker'}, {med_src or 'no medial marker'}, "
                        f"{centre_src or 'no stored centre'} (give a static trial with medial markers)"
                    )
                centre, axis = functional
                if joint == "knee":
                    # The model's femur runs from the hip centre perpendicular to the knee axis.
                    centre = centre + np.sum((hjc - centre) * axis, axis=1, keepdims=True) * axis
                    axis = axis * np.sign(np.nanmean(np.sum(axis * z_p, axis=1)))
                centres[joint] = (centre, axis)
                report["landmarks"][f"{joint}_centre_{side}"] = (
                    f"functional: {proximal} and {distal} marker clusters (SARA axis, SCoRE centre)"
                )
        kjc, knee_axis = centres["knee"]
        ajc, _ = centres["ankle"]
        frames[f"femur_{side}"] = _frame(hjc, hjc - kjc, knee_axis)
        frames[f"tibia_{side}"] = _frame(kjc, kjc - ajc, knee_axis)
        heel, heel_src = _point(marker_set, lookup, f"heel_{side}")
        toe, toe_src = _point(marker_set, lookup, f"toe_{side}")
        if heel is not None:
            points[f"heel_{side}"] = heel
        if toe is not None:
            points[f"toe_{side}"] = toe
        foot = frames[f"tibia_{side}"].copy()
        foot[:, :3, 3] = ajc
        if not static:
            if toe is None:
                raise MarkerModelError(f"marker set {marker_set.name!r}: no toe_{side} marker to orient the foot")
            back = heel if heel is not None else ajc
            pitch = foot_flat_pitch(back, toe)
            forward = _rotate_about(toe - back, knee_axis, -pitch)
            foot = _frame(ajc, np.cross(knee_axis, forward), knee_axis)
            report["landmarks"][f"foot_{side}"] = (
                f"X from {heel_src or 'the ankle centre'} to {toe_src}, turned {np.rad2deg(-pitch):+.1f}° "
                "to be level in foot-flat"
            )
        frames[f"foot_{side}"] = foot
        points[f"hip_centre_{side}"], points[f"knee_centre_{side}"], points[f"ankle_centre_{side}"] = hjc, kjc, ajc
    return frames, points, report


def cluster_poses(X: np.ndarray) -> np.ndarray:
    """Poses (N, 4, 4) of a marker cluster (N, M, 3), NaN where fewer than 3 markers are present.

    Each frame is a least-squares rigid fit (Kabsch) of the cluster's shape, the shape
    being the markers' mean positions in the cluster frame (one refinement from the
    first complete frame).
    """
    ok = np.isfinite(X).all(axis=2)
    full = np.flatnonzero(ok.all(axis=1))
    if full.size == 0:
        raise MarkerModelError("a marker cluster is never complete in the trial; it cannot define a frame")
    shape = X[full[0]] - X[full[0]].mean(axis=0)
    T = np.full((X.shape[0], 4, 4), np.nan)
    for _ in range(2):
        for k in np.flatnonzero(ok.sum(axis=1) >= 3):
            m = ok[k]
            local, world = shape[m], X[k, m]
            lc, wc = local.mean(axis=0), world.mean(axis=0)
            U, _, Vt = np.linalg.svd((local - lc).T @ (world - wc))
            R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
            T[k] = np.eye(4)
            T[k, :3, :3], T[k, :3, 3] = R, wc - R @ lc
        valid = np.isfinite(T[:, 0, 0])
        local_all = np.einsum("kji,kmj->kmi", T[valid, :3, :3], X[valid] - T[valid, None, :3, 3])
        shape = np.nanmean(local_all, axis=0)
    return T


def functional_joint(T1: np.ndarray, T2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint centre and axis between two segments' poses (N, 4, 4), in world, per frame.

    SCoRE (Ehrig et al. 2006): the point fixed in both segments minimises
    ``Σ_k ‖R1_k c1 + t1_k − R2_k c2 − t2_k‖²``, a linear least-squares problem in
    ``(c1, c2)``.  Its smallest singular vector is the SARA axis (Ehrig et al. 2007):
    for a hinge the centre slides along it, and the minimum-norm solution is kept.
    Returns the centre (N, 3), the unit axis (N, 3) and the singular values (6,).
    """
    valid = np.isfinite(T1[:, 0, 0]) & np.isfinite(T2[:, 0, 0])
    A = np.concatenate([np.hstack([T1[k, :3, :3], -T2[k, :3, :3]]) for k in np.flatnonzero(valid)])
    b = np.concatenate([T2[k, :3, 3] - T1[k, :3, 3] for k in np.flatnonzero(valid)])
    _, S, Vt = np.linalg.svd(A, full_matrices=False)
    x = np.linalg.lstsq(A, b, rcond=0.05)[0]
    a1 = Vt[-1, :3] / np.linalg.norm(Vt[-1, :3])
    centre = 0.5 * (np.einsum("kij,j->ki", T1[:, :3, :3], x[:3]) + T1[:, :3, 3])
    centre += 0.5 * (np.einsum("kij,j->ki", T2[:, :3, :3], x[3:]) + T2[:, :3, 3])
    return centre, np.einsum("kij,j->ki", T1[:, :3, :3], a1), S


def _functional_joint(
    marker_set: MarkerSet, lookup: MarkerLookup, proximal: str, distal: str
) -> tuple[np.ndarray, np.ndarray] | None:
    """Functional centre and axis between two segments with at least three markers each, or None."""
    by_segment: dict[str, list[str]] = {}
    for label, segment in segment_markers(marker_set, lookup).items():
        by_segment.setdefault(segment, []).append(label)
    clusters = [by_segment.get(proximal, []), by_segment.get(distal, [])]
    if any(len(c) < 3 for c in clusters):
        return None
    T1, T2 = (cluster_poses(np.stack([lookup.markers[m] for m in c], axis=1)) for c in clusters)
    centre, axis, _ = functional_joint(T1, T2)
    return centre, axis


FOOT_FLAT_HEIGHT = 0.015
"""m: a foot is flat where both its rear point and its toe are within this of their lowest."""


def foot_flat_pitch(back: np.ndarray, toe: np.ndarray) -> float:
    """Mean elevation (rad) of the ``back`` → ``toe`` line in the frames where the foot is flat.

    A heel and a toe marker stuck at the same height above the sole make it about zero;
    from the ankle centre (no heel marker) it is the ankle's height over the foot length,
    about −20°.  Removing it makes ankle flexion zero for a level foot under a vertical
    shank, the clinical "foot flat" convention.  Zero when no frame has a flat foot.
    """
    y_back, y_toe = back[:, 1], toe[:, 1]
    flat = (y_back < np.nanmin(y_back) + FOOT_FLAT_HEIGHT) & (y_toe < np.nanmin(y_toe) + FOOT_FLAT_HEIGHT)
    if flat.sum() < 3:
        return 0.0
    d = toe[flat] - back[flat]
    return float(np.mean(np.arctan2(d[:, 1], np.linalg.norm(d[:, [0, 2]], axis=1))))


def _rotate_about(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rows of ``v`` turned by ``angle`` about the unit rows of ``axis`` (Rodrigues)."""
    a = axis / np.linalg.norm(axis, axis=1, keepdims=True)
    c, s = np.cos(angle), np.sin(angle)
    return v * c + np.cross(a, v) * s + a * np.sum(a * v, axis=1, keepdims=True) * (1.0 - c)


def _local(frames: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Positions (K, 3) in frames (K, 4, 4)."""
    return np.einsum("kji,kj->ki", frames[:, :3, :3], world - frames[:, :3, 3])


def calibrate_marker_model(
    markers: dict[str, np.ndarray],
    marker_set: MarkerSet,
    *,
    static: bool = False,
    hjc_method: str = "harrington",
    template: Subject | None = None,
    max_frames: int = 60,
) -> MarkerModel:
    """Scale the model and place the set's skin markers (see the module docstring).

    Parameters
    ----------
    markers : dict of str to (N, 3) array
        Calibration frames in R0: a static trial, or the walking trial itself.
    static : bool
        The frames are a static standing trial (the foot takes the tibia's orientation).
    template : Subject, optional
        Supplies the units and anthropometrics the markers do not give.
    max_frames : int
        At most this many frames, evenly spread, are used.
    """
    n = next(iter(markers.values())).shape[0]
    lookup_all = MarkerLookup(markers)
    on_segments = segment_markers(marker_set, lookup_all)
    frames_all, points_all, report = anatomical_frames(marker_set, lookup_all, hjc_method=hjc_method, static=static)
    valid = np.all([np.isfinite(T[:, :3, 3]).all(axis=1) for T in frames_all.values()], axis=0)
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        raise MarkerModelError(f"marker set {marker_set.name!r}: no frame has every landmark the scaling needs")
    idx = idx[np.unique(np.linspace(0, idx.size - 1, min(max_frames, idx.size)).round().astype(int))]
    frames = {k: v[idx] for k, v in frames_all.items()}
    points = {k: v[idx] for k, v in points_all.items()}

    subject = copy.deepcopy(template) if template is not None else Subject()
    lengths = {}
    for side in SIDES:
        hjc, kjc, ajc = (points[f"{j}_centre_{side}"] for j in ("hip", "knee", "ankle"))
        lengths[f"femur_length_{side}"] = float(np.mean(np.linalg.norm(hjc - kjc, axis=1)))
        lengths[f"tibia_length_{side}"] = float(np.mean(np.linalg.norm(kjc - ajc, axis=1)))
        setattr(subject, f"hip_centre_{side}", np.mean(_local(frames["pelvis"], hjc), axis=0))
        for point in ("heel", "toe"):
            if f"{point}_{side}" in points:
                local = _local(frames[f"foot_{side}"], points[f"{point}_{side}"])
                setattr(subject, f"{point}_point_{side}", np.mean(local, axis=0))
    for name, value in lengths.items():
        setattr(subject, name, value)
    subject.name = f"{subject.name}_scaled" if template is not None else "scaled"
    subject.validate("marker-model scaling")
    model = LowerLimbModel(subject)

    q_cal = np.empty((idx.size, N_DOF))
    fit_rms = np.empty(idx.size)
    for k in range(idx.size):
        q_cal[k], fit_rms[k] = AnatomicalCalibration._fit_posture(model, {s: T[k] for s, T in frames.items()})
    placed: dict[str, tuple[str, np.ndarray]] = {}
    for label, segment in on_segments.items():
        w_T_seg = model.frame_poses_batch(q_cal, segment)
        local = _local(w_T_seg, markers[label][idx])
        ok = np.isfinite(local).all(axis=1)
        if ok.sum() >= 1:
            placed[label] = (segment, local[ok].mean(axis=0))
    report.update(
        {
            "marker_set": marker_set.name,
            "calibration": "static trial" if static else "walking trial",
            "calibration_frames": int(idx.size),
            "frames_available": int(n),
            **lengths,
            "posture_fit_rms": float(np.mean(fit_rms)),
            "markers_placed": sorted(placed),
        }
    )
    return MarkerModel(subject=subject, markers=placed, calibration_q=q_cal, report=report)


@dataclass
class KinematicsFit:
    """The per-frame fit of the model to the markers.

    Attributes
    ----------
    t : (N,) array
    q : (N, 18) array
        Gaitsam order, SI, OpenSim signs.
    labels : list of str
        The markers fitted (columns of ``residual``).
    residual : (N, M) array
        Distance (m) from each marker to its virtual marker; NaN where the marker is missing.
    iterations : (N,) int array
    cost : (N,) array
        Final weighted cost of each frame.
    """

    t: np.ndarray
    q: np.ndarray
    labels: list[str]
    residual: np.ndarray
    iterations: np.ndarray
    cost: np.ndarray

    def summary(self) -> dict:
        """RMS and maximum marker residual (mm), overall, per frame and per marker."""
        r = self.residual * 1000.0
        per_marker = {label: float(np.sqrt(np.nanmean(r[:, j] ** 2))) for j, label in enumerate(self.labels)}
        per_frame = np.sqrt(np.nanmean(r**2, axis=1))
        return {
            "rms_mm": float(np.sqrt(np.nanmean(r**2))),
            "max_mm": float(np.nanmax(r)),
            "frame_rms_mm_median": float(np.median(per_frame)),
            "frame_rms_mm_max": float(np.max(per_frame)),
            "per_marker_rms_mm": per_marker,
            "frames": int(self.t.size),
            "markers": len(self.labels),
            "iterations_median": float(np.median(self.iterations)),
        }


class MultibodyKinematics:
    """Frame-by-frame weighted least-squares fit of the 18-DoF model to skin markers.

    Parameters
    ----------
    marker_model : MarkerModel
    marker_sigma : float
        Marker weight as a standard deviation (m); one value for every marker.
    prior_sigma_deg : float
        Pull of the leg joints towards θ_M (deg): weak, for DoFs the markers barely see.
    max_iterations : int
    tolerance : float
        Stop when the step's largest change is below this (rad or m).

    Attributes (after :meth:`fit`)
    ------------------------------
    fit_ : KinematicsFit
    """

    def __init__(
        self,
        marker_model: MarkerModel,
        *,
        marker_sigma: float = 0.01,
        prior_sigma_deg: float = 180.0,
        max_iterations: int = 50,
        tolerance: float = 1e-8,
    ) -> None:
        self.marker_model = marker_model
        self.marker_sigma = float(marker_sigma)
        self.prior_sigma = np.deg2rad(prior_sigma_deg)
        self.max_iterations = int(max_iterations)
        self.tolerance = float(tolerance)
        self.model_ = LowerLimbModel(marker_model.subject)
        self._pin = pin.Model(self.model_.model)
        self.labels = list(marker_model.markers)
        self._fids = []
        for label in self.labels:
            segment, local = marker_model.markers[label]
            body = self._pin.frames[self._pin.getFrameId(segment)]
            placement = body.placement * pin.SE3(np.eye(3), np.asarray(local, dtype=float))
            self._fids.append(
                self._pin.addFrame(
                    pin.Frame(
                        f"marker_{label}",
                        body.parentJoint,
                        self._pin.getFrameId(segment),
                        placement,
                        pin.FrameType.OP_FRAME,
                    )
                )
            )
        self._data = self._pin.createData()

    def predict(self, q: np.ndarray) -> np.ndarray:
        """Virtual marker positions (M, 3) at ``q``."""
        pin.framesForwardKinematics(self._pin, self._data, self.model_.to_pin(q))
        return np.array([self._data.oMf[f].translation for f in self._fids])

    def _solve(self, x: np.ndarray, ok: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, int, float]:
        m, d, lm = self._pin, self._data, self.model_
        fids = [f for f, o in zip(self._fids, ok) if o]
        target = x[ok]
        w = 1.0 / self.marker_sigma
        leg = np.arange(6, N_DOF)

        def residual(q: np.ndarray, jacobian: bool):
            qp = lm.to_pin(q)
            if jacobian:
                pin.computeJointJacobians(m, d, qp)
                pin.updateFramePlacements(m, d)
            else:
                pin.framesForwardKinematics(m, d, qp)
            pos = np.array([d.oMf[f].translation for f in fids])
            r = np.concatenate([w * (pos - target).ravel(), (q[leg] - THETA_M[leg]) / self.prior_sigma])
            if not jacobian:
                return r, None
            J = np.vstack([pin.getFrameJacobian(m, d, f, WORLD_ALIGNED)[:3] for f in fids])
            J = np.vstack([w * lm.jacobian_to_gaitsam(J), np.eye(N_DOF)[leg] / self.prior_sigma])
            return r, J

        r, J = residual(q, True)
        cost, lam = float(r @ r), 1e-6
        iterations = 0
        while iterations < self.max_iterations:
            iterations += 1
            H, g = J.T @ J, J.T @ r
            dq = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
            r_new, _ = residual(q + dq, False)
            c_new = float(r_new @ r_new)
            if c_new <= cost:
                q, cost, lam = q + dq, c_new, max(lam * 0.3, 1e-9)
                if np.max(np.abs(dq)) < self.tolerance:
                    break
                r, J = residual(q, True)
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        return q, iterations, cost

    def initial_q(self, x: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """A starting posture: θ_M legs, the pelvis placed on its markers (Kabsch fit)."""
        q = THETA_M.copy()
        pelvis = [j for j, label in enumerate(self.labels) if self.marker_model.markers[label][0] == "pelvis" and ok[j]]
        if len(pelvis) >= 3:
            local = np.array([self.marker_model.markers[self.labels[j]][1] for j in pelvis])
            world = x[pelvis]
            lc, wc = local.mean(axis=0), world.mean(axis=0)
            U, _, Vt = np.linalg.svd((local - lc).T @ (world - wc))
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
            R = Vt.T @ D @ U.T
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, wc - R @ lc
            sacrum_T = T @ self.model_.subject.units["sacrum"].segment_T_unit
            q[:6] = self.model_.pelvis_from_sacrum(sacrum_T)
        return q

    def fit(self, t: np.ndarray, markers: dict[str, np.ndarray], q0: np.ndarray | None = None) -> MultibodyKinematics:
        """Fit every frame of ``markers`` (label → (N, 3), R0), warm-starting each at the last."""
        t = np.asarray(t, dtype=float)
        # Markers placed (e.g. from a static trial) but absent from this trial are left out.
        columns = [j for j, label in enumerate(self.labels) if label in markers]
        missing = np.full((t.size, 3), np.nan)
        X = np.stack([np.asarray(markers.get(label, missing), dtype=float) for label in self.labels], axis=1)
        present = np.isfinite(X).all(axis=2)
        n = t.size
        Q = np.empty((n, N_DOF))
        iterations = np.zeros(n, dtype=int)
        cost = np.empty(n)
        residual = np.full((n, len(self.labels)), np.nan)
        q = None if q0 is None else np.asarray(q0, dtype=float)
        for k in range(n):
            if present[k].sum() < 3:
                raise MarkerModelError(f"frame {k} (t = {t[k]:.3f} s) has fewer than 3 of the model's markers")
            if q is None:
                q = self.initial_q(X[k], present[k])
            q, iterations[k], cost[k] = self._solve(X[k], present[k], q)
            Q[k] = q
            pred = self.predict(q)
            residual[k, present[k]] = np.linalg.norm(pred[present[k]] - X[k, present[k]], axis=1)
        self.fit_ = KinematicsFit(
            t=t,
            q=Q,
            labels=[self.labels[j] for j in columns],
            residual=residual[:, columns],
            iterations=iterations,
            cost=cost,
        )
        return self
