"""``opensim-ik``: OpenSim's own inverse kinematics on the units' markers, the field's reference tool.

Every capture is solved on its own, as OpenSim's Inverse Kinematics tool does: the
subject's model exported to OpenSim (:func:`gaitsam.io.opensim.build_osim_model`),
with one OpenSim marker per bracelet marker, tracks the marker *positions* the cameras
saw.  No IMU, no motion model, no smoothing: it answers "how much better is the
smoother than per-frame IK in OpenSim on the same units?".

- The cameras' observations of one marker in one capture are fused by their inverse
  covariances, with the smoother's own noise model
  (:func:`gaitsam.factors.marker.marker_covariances`: base position noise, growing
  with the reprojection error, ``depth_factor`` times weaker along the camera ray).
- Each marker's IK weight in that capture is the inverse of its fused variance (mean
  over the three axes), set with ``InverseKinematicsSolver.updateMarkerWeight``.
- Knee angles are bounded as in Gait2392 (−120° to 10°), the only joint limit the
  field's model clamps routinely; OpenSim's solver starts each capture from the
  previous one (``track``), the first from the pelvis at the sacrum markers and the
  legs at the paper's mean angles θ_M (``assemble``).

The output has q at every capture with at least one observed marker, q̇ and q̈ by
central differences, no covariance.  Needs the ``opensim`` extra.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gaitsam.conventions import COORDINATE_INDEX, COORDINATE_NAMES, MARKER_ROLES, N_DOF, ROTATION_INDICES, THETA_M
from gaitsam.estimators.base import ConfigError, Estimator, check_positive
from gaitsam.trajectory import Trajectory


@dataclass
class OpenSimIkConfig:
    """Configuration of :class:`OpenSimIk`.

    Attributes
    ----------
    marker_position_sigma_m : float
        Base standard deviation of one camera's marker position (m), as the smoother's.
    marker_reference_reproj_px : float
        Reprojection error at which the noise starts growing (px).
    marker_depth_factor : float
        Noise along the camera ray over the lateral noise.
    marker_rotation_sigma_deg : float
        Base standard deviation of one camera's marker orientation (deg), as the smoother's.
    use_orientations : bool
        Also track each unit's orientation (from its markers' ArUco orientations) as an
        OpenSim orientation target.  Positions alone cannot fix the foot's pitch: the
        bracelet's three markers lie almost on one line.
    accuracy : float
        OpenSim's IK accuracy (its assembler's tolerance).
    clamp_knees : bool
        Bound knee_angle to Gait2392's range (−120°, 10°).
    """

    marker_position_sigma_m: float = 0.003
    marker_reference_reproj_px: float = 0.15
    marker_depth_factor: float = 4.0
    marker_rotation_sigma_deg: float = 3.0
    use_orientations: bool = True
    accuracy: float = 1e-5
    clamp_knees: bool = True

    def __post_init__(self) -> None:
        check_positive("marker_position_sigma_m", self.marker_position_sigma_m)
        check_positive("marker_reference_reproj_px", self.marker_reference_reproj_px)
        check_positive("accuracy", self.accuracy)
        check_positive("marker_rotation_sigma_deg", self.marker_rotation_sigma_deg)
        if self.marker_depth_factor < 1.0:
            raise ConfigError(f"marker_depth_factor must be ≥ 1, got {self.marker_depth_factor!r}")


@dataclass
class FusedMarkers:
    """Per-capture targets: marker positions (N, M, 3) and unit orientations (N, U, 4; w, x, y, z),
    NaN where unseen, with their IK weights (inverse variances; 0 where unseen)."""

    t: np.ndarray
    frames: np.ndarray
    names: list[str]
    positions: np.ndarray
    weights: np.ndarray
    units: list[str] = field(default_factory=list)
    orientations: np.ndarray | None = None
    orientation_weights: np.ndarray | None = None


def fuse_marker_positions(session, config: OpenSimIkConfig) -> FusedMarkers:
    """One target per (capture, marker): the cameras' positions fused by inverse covariance."""
    from gaitsam.factors.marker import MarkerNoise
    from gaitsam.io.opensim import marker_name

    obs = session.markers
    if not len(obs):
        raise ValueError(f"session {session.name!r} has no marker observations: OpenSim IK has nothing to track")
    poses = obs.poses()
    camera_position = np.full((len(obs), 3), np.nan)
    for name, T in session.cameras.items():
        if T is not None:
            camera_position[obs.camera == name] = np.asarray(T)[:3, 3]
    noise = MarkerNoise(
        1.0, config.marker_position_sigma_m, config.marker_reference_reproj_px, config.marker_depth_factor
    )
    cov = noise.covariances(obs.reproj_error, poses, camera_position)
    R = poses[:, :3, :3]
    world_cov = np.einsum("nij,njk,nlk->nil", R, cov[:, 3:, 3:], R)  # marker frame -> R0
    information = np.linalg.inv(world_cov)

    names = [marker_name(u, r) for u in session.unit_names for r in MARKER_ROLES]
    column = {(u, r): k for k, (u, r) in enumerate((u, r) for u in session.unit_names for r in MARKER_ROLES)}
    frames, row_frame = np.unique(obs.frame, return_inverse=True)
    n, m = frames.size, len(names)
    t = np.bincount(row_frame, weights=obs.t, minlength=n) / np.bincount(row_frame, minlength=n)
    info_sum = np.zeros((n, m, 3, 3))
    weighted = np.zeros((n, m, 3))
    cols = np.array([column.get((u, r), -1) for u, r in zip(obs.unit, obs.role)])
    known = cols >= 0
    np.add.at(info_sum, (row_frame[known], cols[known]), information[known])
    np.add.at(
        weighted, (row_frame[known], cols[known]), np.einsum("nij,nj->ni", information[known], obs.position[known])
    )
    seen = np.abs(info_sum).sum(axis=(2, 3)) > 0
    positions = np.full((n, m, 3), np.nan)
    weights = np.zeros((n, m))
    fused_cov = np.linalg.inv(info_sum[seen])
    positions[seen] = np.einsum("nij,nj->ni", fused_cov, weighted[seen])
    weights[seen] = 1.0 / (np.trace(fused_cov, axis1=1, axis2=2) / 3.0)
    fused = FusedMarkers(t=t, frames=frames, names=names, positions=positions, weights=weights)
    if config.use_orientations:
        rotation_variance = cov[:, 0, 0] * np.deg2rad(config.marker_rotation_sigma_deg) ** 2
        fused.units = list(session.unit_names)
        fused.orientations, fused.orientation_weights = _unit_orientations(session, row_frame, n, rotation_variance)
    return fused


def _unit_orientations(session, row_frame: np.ndarray, n: int, variance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each capture's unit orientations from its markers' orientations, flips resolved by consensus.

    Every observed marker gives the unit's orientation through the bracelet calibration
    (``R_marker · R_unit_markerᵀ``), from its chosen pose or from the IPPE alternative.  In
    one camera's frame, the markers of a unit must agree: the choice (main or alternative
    per marker) with the smallest sum of pairwise angles wins; a marker seen alone keeps
    its chosen pose.  The cameras' and markers' unit orientations are then averaged
    (``scipy Rotation.mean``) weighted by the inverse of their variances.
    """
    import itertools

    from scipy.spatial.transform import Rotation

    from gaitsam.conventions import quat_to_matrix

    obs = session.markers
    units = list(session.unit_names)
    R_main = quat_to_matrix(obs.quaternion)
    alt_q = np.where(np.isfinite(obs.alt_quaternion), obs.alt_quaternion, obs.quaternion)
    R_alt = quat_to_matrix(alt_q)
    unit_R_marker = np.array([session.subject.units[u].unit_T_marker(r)[:3, :3] for u, r in zip(obs.unit, obs.role)])
    candidates = np.stack([R_main @ unit_R_marker.transpose(0, 2, 1), R_alt @ unit_R_marker.transpose(0, 2, 1)], 1)
    chosen = candidates[:, 0].copy()
    unit_index = np.array([units.index(u) if u in units else -1 for u in obs.unit])
    group = np.stack([row_frame, unit_index, np.unique(obs.camera, return_inverse=True)[1]], axis=1)
    order = np.lexsort(group.T[::-1])
    keys = group[order]
    starts = np.flatnonzero(np.r_[True, np.any(keys[1:] != keys[:-1], axis=1)])
    ends = np.r_[starts[1:], len(order)]

    def angle(A: np.ndarray, B: np.ndarray) -> float:
        return float(np.arccos(np.clip((np.trace(A.T @ B) - 1.0) / 2.0, -1.0, 1.0)))

    for a, b in zip(starts, ends):
        rows = order[a:b]
        if rows.size < 2 or unit_index[rows[0]] < 0:
            continue
        best, best_cost = None, np.inf
        for combo in itertools.product((0, 1), repeat=rows.size):
            picks = [candidates[r, c] for r, c in zip(rows, combo)]
            cost = sum(angle(x, y) for x, y in itertools.combinations(picks, 2))
            if cost < best_cost - 1e-12:
                best, best_cost = picks, cost
        chosen[rows] = best

    quaternions = np.full((n, len(units), 4), np.nan)
    weights = np.zeros((n, len(units)))
    key = row_frame * len(units) + unit_index
    valid = unit_index >= 0
    for k in np.unique(key[valid]):
        rows = np.flatnonzero(valid & (key == k))
        information = 1.0 / variance[rows]
        mean = Rotation.from_matrix(chosen[rows]).mean(weights=information).as_quat()  # x, y, z, w
        frame, u = divmod(int(k), len(units))
        quaternions[frame, u] = [mean[3], mean[0], mean[1], mean[2]]
        weights[frame, u] = information.sum()
    return quaternions, weights


def _trial_weights(weights: np.ndarray) -> list[float]:
    """One IK weight per target: the median over the captures that saw it of its inverse variance.

    OpenSim's tracking keeps one weight per marker for a trial (changing a weight
    re-initialises its assembler, and re-assembling every capture from scratch followed
    the swing worse on the sample); an unseen target is NaN in that capture and skipped.
    The per-capture noise still enters through the fusion of the cameras.
    """
    out = []
    for column in weights.T:
        seen = column[column > 0]
        out.append(float(np.median(seen)) if seen.size else 0.0)
    return out


def _quaternion_table(osim, t: np.ndarray, quaternions: np.ndarray, names: list[str]):
    """An OpenSim quaternion table (OpenSim's Python bindings cannot fill a quaternion row, so
    it goes through OpenSim's own ``.sto`` reader).  An unseen unit is NaN in that capture."""
    import tempfile
    from pathlib import Path

    lines = ["DataRate=60", "DataType=Quaternion", "version=3", "OpenSimVersion=4.6", "endheader"]
    lines.append("\t".join(["time", *names]))
    for time, row in zip(t, quaternions):
        lines.append("\t".join([repr(float(time)), *(",".join(repr(float(v)) for v in q) for q in row)]))
    with tempfile.TemporaryDirectory(prefix="gaitsam-opensim-ik-") as tmp:
        path = Path(tmp) / "orientations.sto"
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
        return osim.TimeSeriesTableQuaternion(str(path))


class OpenSimIk(Estimator):
    """OpenSim's inverse kinematics, capture by capture, on the bracelet markers (see the module)."""

    def __init__(self, config: OpenSimIkConfig | None = None) -> None:
        self.config = config or OpenSimIkConfig()

    def estimate(self, session) -> Trajectory:
        from gaitsam.io.opensim import build_osim_model, import_opensim, unit_frame_name

        osim = import_opensim()
        cfg = self.config
        targets = fuse_marker_positions(session, cfg)
        # The bracelet markers only: the landmarks are the model's, not observations.
        model = build_osim_model(
            session.subject, markers=True, landmarks=False, unit_frames=cfg.use_orientations, geometry=False
        )
        if cfg.clamp_knees:
            for side in ("r", "l"):
                model.getCoordinateSet().get(f"knee_angle_{side}").setDefaultClamped(True)
        model.finalizeConnections()
        state = model.initSystem()

        any_seen = np.isfinite(targets.positions[:, :, 0]).any(axis=1)
        t = targets.t[any_seen]
        positions, weights = targets.positions[any_seen], targets.weights[any_seen]
        table = osim.TimeSeriesTableVec3()
        table.setColumnLabels(targets.names)
        for time, row in zip(t, positions):
            table.appendRow(float(time), osim.RowVectorVec3([osim.Vec3(*(float(v) for v in p)) for p in row]))
        table.addTableMetaDataString("Units", "m")
        marker_weights = osim.SetMarkerWeights()
        for name, w in zip(targets.names, _trial_weights(weights)):
            marker_weights.cloneAndAppend(osim.MarkerWeight(name, w))
        reference = osim.MarkersReference(table, marker_weights)
        frame_names = [unit_frame_name(u) for u in targets.units]
        if cfg.use_orientations:
            quats = targets.orientations[any_seen]
            o_weights = targets.orientation_weights[any_seen]
            o_table = _quaternion_table(osim, t, quats, frame_names)
            o_weight_set = osim.OrientationWeightSet()
            for name, w in zip(frame_names, _trial_weights(o_weights)):
                o_weight_set.cloneAndAppend(osim.OrientationWeight(name, w))
            rotations = osim.OpenSenseUtilities.convertQuaternionsToRotations(o_table)
            orientations = osim.OrientationsReference(rotations, o_weight_set)
            solver = osim.InverseKinematicsSolver(model, reference, orientations, osim.SimTKArrayCoordinateReference())
        else:
            solver = osim.InverseKinematicsSolver(model, reference, osim.SimTKArrayCoordinateReference())
        solver.setAccuracy(cfg.accuracy)

        coordinates = model.getCoordinateSet()
        start = THETA_M.copy()
        sacrum = [k for k, name in enumerate(targets.names) if name.startswith("sacrum_")]
        first = positions[0, sacrum]
        if np.isfinite(first).any():
            start[COORDINATE_INDEX["pelvis_tx"] : COORDINATE_INDEX["pelvis_tz"] + 1] = np.nanmean(first, axis=0)
        for name, value in zip(COORDINATE_NAMES, start):
            coordinates.get(name).setValue(state, float(value), False)

        q = np.empty((t.size, N_DOF))
        errors = np.full((t.size, len(targets.names)), np.nan)
        marker_errors = osim.SimTKArrayDouble()
        for k, time in enumerate(t):
            state.setTime(float(time))
            if k == 0:
                solver.assemble(state)
            else:
                solver.track(state)
            q[k] = [coordinates.get(name).getValue(state) for name in COORDINATE_NAMES]
            solver.computeCurrentMarkerErrors(marker_errors)
            for j in range(solver.getNumMarkersInUse()):
                errors[k, targets.names.index(solver.getMarkerNameForIndex(j))] = marker_errors.getElt(j)
        seen = np.isfinite(positions[:, :, 0])
        errors[~seen] = np.nan
        # OpenSim's unclamped angles may leave (−180°, 180°] by whole turns: the same pose, so wrap them.
        q[:, ROTATION_INDICES] = np.angle(np.exp(1j * q[:, ROTATION_INDICES]))
        v = np.gradient(q, t, axis=0) if t.size > 1 else np.zeros_like(q)
        a = np.gradient(v, t, axis=0) if t.size > 1 else np.zeros_like(q)
        rms = np.sqrt(np.nanmean(errors**2, axis=1))
        return Trajectory(
            t=t,
            q=q,
            v=v,
            a=a,
            method=self.name or "opensim-ik",
            diagnostics={
                "marker_error_rms_m": rms,
                "mean_marker_error_rms_m": float(np.nanmean(rms)),
                "captures_solved": int(t.size),
                "captures_without_markers": int((~any_seen).sum()),
                "opensim_version": getattr(osim, "__version__", ""),
            },
        )
