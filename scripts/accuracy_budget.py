"""Error budget of the batch smoother's accuracy on ``paper2021`` (issue 5).

Three parts, each written into ``scripts/results/accuracy_budget.json`` as it
completes (atomically, so a partial run loses nothing):

``floor``
    Frame-wise inverse geometry on the *true* unit (central-marker) poses of the
    simulator's truth: each frame solves the square system "pelvis 6 + two legs
    6 DoF against three 6-DoF unit poses" by Gauss–Newton from the true q.  With
    the true subject and the STA-free poses (forward kinematics of the true q)
    the error is zero (a check of the solver); with the *calibrated* subject it is
    what the calibration chain's geometry errors alone put into the angles, a
    floor that no estimator fed the calibrated subject can beat without extra
    information.  The same with the soft-tissue artefact kept (the truth's
    ``w_T_unit``), and with one calibration error source at a time.
``sources``
    The same seeds re-simulated with the calibration errors zeroed, the preset as
    is, and one source at a time (every random stage has its own stream, so the
    motion, noise and the other sources' draws are unchanged: the comparison is
    paired).  Batch, EKF-FS and EKF-CA on each.
``tune``
    ``SmootherConfig`` variants (and a per-unit kinematic link and per-coordinate
    motion densities, prototyped by patching the link and motion families) on seeds
    11–13, then ``check``: the best one on seeds 1–3, paired with the ``sources`` runs
    of the preset as is.  The variants keep the flat field names they were tried
    with; :data:`FLAT_TO_SECTION` maps them onto today's config sections.

Usage::

    python scripts/accuracy_budget.py --parts floor sources tune check --workers 2
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import datetime as dt
import json
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_common import load_sim_config, provenance

RESULTS = Path(__file__).resolve().parent / "results"
OUT = RESULTS / "accuracy_budget.json"
PRESET = "paper2021"
SKIP_S = 1.0
METHODS = ("batch", "ekf-fs", "ekf-ca")

# One calibration error source at a time: the CalibrationErrorConfig fields kept at
# the preset's value, every other field zeroed.  "exact" zeroes all, "paper2021" keeps all.
SOURCES: dict[str, tuple[str, ...] | None] = {
    "exact": (),
    "paper2021": None,
    "hip_centre": ("joint_centre_std",),
    "segment_lengths": ("segment_length_std",),
    "unit_placement": ("unit_position_std", "unit_rotation_std_deg"),
    "unit_position": ("unit_position_std",),
    "unit_rotation": ("unit_rotation_std_deg",),
    "imu_rotation": ("imu_rotation_std_deg",),
    "bracelet": ("bracelet_position_std", "bracelet_rotation_std_deg"),
    "landmarks": ("landmark_std",),
    # Exact calibration and no soft-tissue artefact either: what is left is the
    # estimator with the sensors' own noise.
    "exact_no_sta": (),
}
NO_STA = ("exact_no_sta",)
# The estimators run on these (unit_position/unit_rotation split and the heel/toe
# landmarks are measured by the floor only: cheap there, and landmarks never enter
# the unit-pose chain).
ESTIMATOR_SOURCES = (
    "exact",
    "paper2021",
    "hip_centre",
    "segment_lengths",
    "unit_placement",
    "imu_rotation",
    "bracelet",
)

# SmootherConfig variants tried on the tuning seeds; "per_unit_link" is not a
# SmootherConfig field but a prototype (see _install_per_unit_links).
TUNE_VARIANTS: dict[str, dict] = {
    "default": {},
    "link_rot_2": {"link.rotation_sigma_deg": 2.0},
    "link_rot_10": {"link.rotation_sigma_deg": 10.0},
    "link_pos_4mm": {"link.position_sigma_m": 0.004},
    "link_pos_20mm": {"link.position_sigma_m": 0.02},
    "mean_angle_8": {"mean_angle.sigma_deg": 8.0},
    "mean_angle_30": {"mean_angle.sigma_deg": 30.0},
    "motion_ang_1": {"motion.angular_density": 1.0},
    "motion_ang_25": {"motion.angular_density": 25.0},
    "motion_trans_0.05": {"motion.translation_density": 0.05},
    "motion_trans_1": {"motion.translation_density": 1.0},
    "marker_rot_1.5": {"marker.rotation_sigma_deg": 1.5},
    "marker_rot_6": {"marker.rotation_sigma_deg": 6.0},
    "marker_pos_1.5mm": {"marker.position_sigma_m": 0.0015},
    "marker_pos_6mm": {"marker.position_sigma_m": 0.006},
    "huber": {"marker.kernel": "huber"},
    "knee_limit_0": {"knee_limit.limit_deg": 0.0},
    "sacrum_link_tight": {"per_unit_link": {"sacrum": (1.0, 0.003)}},
    "heel_link_tight": {"per_unit_link": {"heel_r": (2.0, 0.004), "heel_l": (2.0, 0.004)}},
    # Second round, from the first round's trends on seeds 11-13 (tighter link rotation,
    # livelier motion prior and a weaker c1 helped).
    "link_rot_1": {"link.rotation_sigma_deg": 1.0},
    "link_rot_3": {"link.rotation_sigma_deg": 3.0},
    "no_mean_angle_prior": {"mean_angle.enabled": False},
    "mean_angle_60": {"mean_angle.sigma_deg": 60.0},
    "motion_ang_100": {"motion.angular_density": 100.0},
    "link_rot_2+motion_ang_25": {"link.rotation_sigma_deg": 2.0, "motion.angular_density": 25.0},
    "link_rot_2+mean_angle_30": {"link.rotation_sigma_deg": 2.0, "mean_angle.sigma_deg": 30.0},
    "link_rot_2+motion_ang_25+mean_angle_30": {
        "link.rotation_sigma_deg": 2.0,
        "motion.angular_density": 25.0,
        "mean_angle.sigma_deg": 30.0,
    },
    # Third round: tighter link and livelier motion prior together (the second round's best
    # pair was link_rot_2+motion_ang_25).
    "link_rot_1+motion_ang_25": {"link.rotation_sigma_deg": 1.0, "motion.angular_density": 25.0},
    "link_rot_1+motion_ang_100": {"link.rotation_sigma_deg": 1.0, "motion.angular_density": 100.0},
    "link_rot_2+motion_ang_100": {"link.rotation_sigma_deg": 2.0, "motion.angular_density": 100.0},
    "link_rot_2+motion_ang_25+sacrum_link_tight": {
        "link.rotation_sigma_deg": 2.0,
        "motion.angular_density": 25.0,
        "per_unit_link": {"sacrum": (1.0, 0.003)},
    },
    # Fourth round: further along the same direction.
    "link_rot_1+motion_ang_400": {"link.rotation_sigma_deg": 1.0, "motion.angular_density": 400.0},
    "link_rot_0.5+motion_ang_100": {"link.rotation_sigma_deg": 0.5, "motion.angular_density": 100.0},
    "link_rot_1+motion_ang_100+sacrum_link_pos_3mm": {
        "link.rotation_sigma_deg": 1.0,
        "motion.angular_density": 100.0,
        "per_unit_link": {"sacrum": (1.0, 0.003)},
    },
    # Density ∝ each coordinate's RMS angular acceleration² in the truth (seed 11: knee 45,
    # ankle 27, subtalar 17-19, hip flexion 18, hip rotation 15, hip adduction 8, pelvis
    # tilt/list/rotation 9/5/7 rad/s²), scaled to 0.5 · a_rms²: the knee moves ~5x faster
    # than the pelvis, so one angular density fits neither.
    "link_rot_1+per_dof_motion": {
        "link.rotation_sigma_deg": 1.0,
        "per_dof_motion_density": {
            "pelvis_tilt": 40.0,
            "pelvis_list": 12.0,
            "pelvis_rotation": 25.0,
            **{f"hip_flexion_{s}": 160.0 for s in "rl"},
            **{f"hip_adduction_{s}": 32.0 for s in "rl"},
            **{f"hip_rotation_{s}": 110.0 for s in "rl"},
            **{f"knee_angle_{s}": 1000.0 for s in "rl"},
            **{f"ankle_angle_{s}": 365.0 for s in "rl"},
            **{f"subtalar_angle_{s}": 150.0 for s in "rl"},
        },
    },
    "link_rot_1+motion_ang_1600": {"link.rotation_sigma_deg": 1.0, "motion.angular_density": 1600.0},
    "link_rot_1+motion_ang_400+sacrum_link_pos_3mm": {
        "link.rotation_sigma_deg": 1.0,
        "motion.angular_density": 400.0,
        "per_unit_link": {"sacrum": (1.0, 0.003)},
    },
}


FLAT_TO_SECTION = {
    "link.rotation_sigma_deg": "link.rotation_sigma_deg",
    "link.position_sigma_m": "link.position_sigma_m",
    "mean_angle.sigma_deg": "mean_angle.sigma_deg",
    "mean_angle.enabled": "mean_angle.enabled",
    "motion.angular_density": "motion.angular_density",
    "motion.translation_density": "motion.translation_density",
    "marker.rotation_sigma_deg": "marker.rotation_sigma_deg",
    "marker.position_sigma_m": "marker.position_sigma_m",
    "marker.kernel": "marker.kernel",
    "knee_limit.limit_deg": "knee_limit.limit_deg",
}
"""The variants' historical flat config names and their sections today."""


# --------------------------------------------------------------------------- simulation
def sim_config(source: str):
    """The preset's SimConfig with the calibration errors of ``source`` only."""
    cfg = copy.deepcopy(load_sim_config(PRESET))
    keep = SOURCES[source]
    if keep is not None:
        for name in vars(cfg.calibration):
            if name not in keep:
                setattr(cfg.calibration, name, 0.0)
    if source in NO_STA:
        for name in (
            "sacrum_translation_rms",
            "sacrum_rotation_rms_deg",
            "heel_translation_rms",
            "heel_rotation_rms_deg",
        ):
            setattr(cfg.sta, name, 0.0)
    return cfg


_SESSIONS: dict = {}


def session_for(source: str, seed: int, duration: float):
    """Simulated once per worker process and kept (each session is a few seconds to build)."""
    from gaitsam.sim.simulate import Simulator

    key = (source, seed, duration)
    if key not in _SESSIONS:
        if len(_SESSIONS) > 3:
            _SESSIONS.pop(next(iter(_SESSIONS)))
        _SESSIONS[key] = Simulator(sim_config(source), seed=seed).simulate(duration)
    return _SESSIONS[key]


# --------------------------------------------------------------------------- metrics
def errors(t_est: np.ndarray, q_est: np.ndarray, session) -> dict:
    """RMSD as the benchmark computes it (scripts/bench_smoother.py::_errors), plus the
    per-DoF mean error (bias) on the same samples: a calibration error is largely a
    constant offset."""
    from gaitsam.conventions import COORDINATE_NAMES, TRANSLATION_INDICES
    from gaitsam.gait.metrics import joint_errors

    offset = session.imu_to_camera_offset or 0.0
    t_ref, q_ref = session.truth.t + offset, session.truth.q
    e = joint_errors(t_est, q_est, t_ref, q_ref, skip_s=SKIP_S)
    keep = (t_ref >= max(t_est[0], t_ref[0]) + SKIP_S) & (t_ref <= min(t_est[-1], t_ref[-1]))
    q_i = np.stack([np.interp(t_ref[keep], t_est, q_est[:, j]) for j in range(q_est.shape[1])], axis=1)
    d = q_i - q_ref[keep]
    scale = np.full(len(COORDINATE_NAMES), np.rad2deg(1.0))
    scale[list(TRANSLATION_INDICES)] = 100.0
    bias = d.mean(axis=0) * scale
    return {
        "mean_angle_rmsd_deg": e["mean_angle_rmsd_deg"],
        "mean_translation_rmsd_cm": e["mean_translation_rmsd_cm"],
        "per_dof_rmsd": {n: e[n]["rmsd"] for n in COORDINATE_NAMES},
        "per_dof_bias": {n: float(b) for n, b in zip(COORDINATE_NAMES, bias)},
    }


# --------------------------------------------------------------------------- floor
IK_POSITION_SIGMA = 0.01
IK_ROTATION_SIGMA_DEG = 5.0
"""Weights of the frame-wise fit (the batch smoother's default kinematic-link sigmas).
They matter only where a heel pose is out of the calibrated leg's reach; elsewhere the
square system is met exactly."""
FLOOR_STRIDE = 2
"""Every second truth sample (50 Hz) is solved, and compared with the truth at those samples."""


def inverse_geometry_trajectory(model, poses: dict[str, np.ndarray], Q0: np.ndarray) -> tuple[np.ndarray, dict]:
    """q per frame from the three unit poses: Levenberg–Marquardt on ``Log(Z_u⁻¹ T_u(q))``.

    18 residuals, 18 unknowns: the sacrum fixes the pelvis, each heel its leg (hip 3 +
    knee 1 + ankle 2).  No prior and no knee limit: where the poses can be met they are
    met exactly.  Started at the true q, so the flexed-knee branch is the one found.
    Returns the trajectory and how many frames could not be met (a heel beyond the
    calibrated leg's reach, near full knee extension) with their mean residual.
    """
    import pinocchio as pin

    from gaitsam.conventions import UNIT_NAMES

    m, d = model.model, model.data
    fids = [model.frame_id(u) for u in UNIT_NAMES]
    w = np.concatenate([np.full(3, 1.0 / IK_POSITION_SIGMA), np.full(3, 1.0 / np.deg2rad(IK_ROTATION_SIGMA_DEG))])
    W = np.tile(w, len(fids))
    LOCAL = pin.ReferenceFrame.LOCAL

    def residual(q, Z_inv, with_jacobian):
        qp = model.to_pin(q)
        if with_jacobian:
            pin.computeJointJacobians(m, d, qp)
            pin.updateFramePlacements(m, d)
        else:
            pin.framesForwardKinematics(m, d, qp)
        r, J = [], []
        for fid, zi in zip(fids, Z_inv):
            err = zi * d.oMf[fid]
            r.append(pin.log6(err).vector)
            if with_jacobian:
                J.append(pin.Jlog6(err) @ pin.getFrameJacobian(m, d, fid, LOCAL))
        r = W * np.concatenate(r)
        return r, (W[:, None] * model.jacobian_to_gaitsam(np.vstack(J)) if with_jacobian else None)

    Q = np.array(Q0, dtype=float)
    unmet, unmet_cost = 0, []
    eye = np.eye(Q.shape[1])
    for k in range(Q.shape[0]):
        Z_inv = [pin.SE3(poses[u][k]).inverse() for u in UNIT_NAMES]
        q = Q[k]
        r, J = residual(q, Z_inv, True)
        cost, lam = r @ r, 1e-8
        for _ in range(100):
            H, g = J.T @ J, J.T @ r
            dq = -np.linalg.solve(H + lam * (np.diag(np.diag(H)) + 1e-9 * eye), g)
            r_new, _ = residual(q + dq, Z_inv, False)
            c_new = r_new @ r_new
            if c_new < cost:
                q, done = q + dq, cost - c_new < 1e-12 * max(cost, 1e-12) or c_new < 1e-20
                cost, lam = c_new, max(lam / 10.0, 1e-12)
                if done:
                    break
                r, J = residual(q, Z_inv, True)
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        # Whitened: 1 = one link sigma (1 cm or 5°) of misfit in total.
        if cost > 1e-8:
            unmet += 1
            unmet_cost.append(np.sqrt(cost))
        Q[k] = q
    return Q, {
        "frames": int(Q.shape[0]),
        "unmet_frames": unmet,
        "unmet_mean_whitened_residual": float(np.mean(unmet_cost)) if unmet else 0.0,
    }


def floor_seed(seed: int, duration: float) -> dict:
    """Inverse-geometry floor of one seed: true vs calibrated subject, with/without STA."""
    from gaitsam.conventions import UNIT_NAMES
    from gaitsam.model import LowerLimbModel
    from gaitsam.sim.anthropometry import calibrated_subject
    from gaitsam.sim.simulate import _rng

    session = session_for("paper2021", seed, duration)
    truth = session.truth
    t, Q = truth.t[::FLOOR_STRIDE], truth.q[::FLOOR_STRIDE]
    true_model = LowerLimbModel(truth.subject)
    poses = {
        "no_sta": {u: true_model.unit_poses_batch(Q, u) for u in UNIT_NAMES},
        "sta": {u: np.asarray(truth.sensors[f"{u}__w_T_unit"])[::FLOOR_STRIDE] for u in UNIT_NAMES},
    }
    # The truth is at IMU times; the metric's reference is shifted by the reported
    # offset, so compare on the truth grid itself (no clock in a frame-wise solve).
    ref = copy.copy(session)
    ref.imu_to_camera_offset = 0.0
    ref.truth = copy.copy(truth)
    ref.truth.t, ref.truth.q = t, Q
    out: dict = {"seed": seed}
    subjects = {"true_subject": truth.subject}
    for source, keep in SOURCES.items():
        if keep == ():
            continue
        # The same draws as the simulator's (its own stream), with one source kept.
        subjects[f"calibrated_{source}"] = calibrated_subject(
            truth.subject, sim_config(source).calibration, _rng(seed, "calibration")
        )
    assert np.allclose(subjects["calibrated_paper2021"].hip_centre_r, session.subject.hip_centre_r)
    for name, subject in subjects.items():
        model = LowerLimbModel(subject)
        for sta, Z in poses.items():
            if sta == "sta" and name not in ("true_subject", "calibrated_paper2021"):
                continue
            cpu = time.process_time()
            Q_ik, fit = inverse_geometry_trajectory(model, Z, Q)
            res = errors(t, Q_ik, ref)
            res["fit"] = fit
            res["cpu_s"] = time.process_time() - cpu
            out[f"{name}/{sta}"] = res
    return out


def measurement_seed(seed: int, duration: float) -> dict:
    """What the marker observations themselves carry, with exact calibration.

    - Error of each observed marker pose against its truth (rotation deg, position mm),
      per unit: the input noise.
    - Frame-wise inverse geometry (true subject) on the unit poses implied by the
      observations of one camera frame where all three units are seen (central marker if
      seen, else a side marker through the true bracelet): the angle error marker noise
      alone makes without any smoothing.
    - The batch smoother on the same session: its RMSD per leg DoF split by whether the
      heel unit of that side was seen within one camera period (the heel is lost after
      toe-off).
    """
    from scipy.spatial.transform import Rotation
    from threadpoolctl import threadpool_limits

    from gaitsam.conventions import COORDINATE_INDEX, UNIT_NAMES, pose_from_position_quat
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.model import LowerLimbModel
    from gaitsam.sim.simulate import true_marker_poses

    session = session_for("exact", seed, duration)
    truth, m = session.truth, session.markers
    subject = truth.subject
    W_obs = pose_from_position_quat(m.position, m.quaternion)
    W_true = true_marker_poses(session)
    rel = np.einsum("nji,njk->nik", W_true[:, :3, :3], W_obs[:, :3, :3])
    rot_err = np.rad2deg(np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1))
    pos_err = 1000.0 * np.linalg.norm(W_obs[:, :3, 3] - W_true[:, :3, 3], axis=1)
    out: dict = {"seed": seed, "marker_error": {}}
    for u in UNIT_NAMES:
        for role in ("central", "side"):
            sel = (m.unit == u) & ((m.role == "central") if role == "central" else (m.role != "central"))
            out["marker_error"][f"{u}/{role}"] = {
                "n": int(sel.sum()),
                "rotation_rms_deg": float(np.sqrt(np.mean(rot_err[sel] ** 2))),
                "rotation_median_deg": float(np.median(rot_err[sel])),
                "position_rms_mm": float(np.sqrt(np.mean(pos_err[sel] ** 2))),
                "position_median_mm": float(np.median(pos_err[sel])),
            }
    # Frame-wise inverse geometry on cam0's frames with every unit seen.
    t_true = np.asarray(truth.sensors["markers__t_true"])
    cam = m.camera == session.markers.camera[0]
    frames, t_frames, poses = [], [], {u: [] for u in UNIT_NAMES}
    for f in np.unique(m.frame[cam]):
        rows = np.flatnonzero(cam & (m.frame == f))
        got = {}
        for u in UNIT_NAMES:
            ru = [r for r in rows if m.unit[r] == u]
            if not ru:
                break
            central = [r for r in ru if m.role[r] == "central"]
            r = central[0] if central else ru[0]
            got[u] = W_obs[r] @ np.linalg.inv(subject.units[u].unit_T_marker(str(m.role[r])))
        if len(got) == len(UNIT_NAMES):
            frames.append(f)
            t_frames.append(t_true[rows[0]])
            for u in UNIT_NAMES:
                poses[u].append(got[u])
    t_frames = np.asarray(t_frames)
    Q_ref = np.stack([np.interp(t_frames, truth.t, truth.q[:, j]) for j in range(truth.q.shape[1])], axis=1)
    Q_ik, fit = inverse_geometry_trajectory(
        LowerLimbModel(subject), {u: np.asarray(p) for u, p in poses.items()}, Q_ref
    )
    ref = copy.copy(session)
    ref.imu_to_camera_offset = 0.0
    ref.truth = copy.copy(truth)
    ref.truth.t, ref.truth.q = t_frames, Q_ref
    out["framewise_ik_cam0"] = {**errors(t_frames, Q_ik, ref), "fit": fit, "frames_all_units_seen": len(frames)}
    # The batch, split by heel visibility.
    from gaitsam import pipeline

    with threadpool_limits(1):
        traj = pipeline.estimate(session, make_estimator("batch"))
    offset = session.imu_to_camera_offset or 0.0
    t_ref = truth.t + offset
    keep = (t_ref >= traj.t[0] + SKIP_S) & (t_ref <= traj.t[-1])
    t_ref, q_ref = t_ref[keep], truth.q[keep]
    q_est = np.stack([np.interp(t_ref, traj.t, traj.q[:, j]) for j in range(traj.q.shape[1])], axis=1)
    period = 1.0 / 60.0
    split: dict = {}
    for side in ("r", "l"):
        t_seen = np.sort(m.t[m.unit == f"heel_{side}"])
        i = np.clip(np.searchsorted(t_seen, t_ref), 1, len(t_seen) - 1)
        gap = np.minimum(np.abs(t_seen[i] - t_ref), np.abs(t_seen[i - 1] - t_ref))
        seen = gap <= period
        for dof in ("hip_flexion", "hip_adduction", "hip_rotation", "knee_angle", "ankle_angle", "subtalar_angle"):
            j = COORDINATE_INDEX[f"{dof}_{side}"]
            e = np.rad2deg(q_est[:, j] - q_ref[:, j])
            split[f"{dof}_{side}"] = {
                "seen_fraction": float(seen.mean()),
                "rmsd_seen": float(np.sqrt(np.mean(e[seen] ** 2))),
                "rmsd_unseen": float(np.sqrt(np.mean(e[~seen] ** 2))),
                "rmsd_all": float(np.sqrt(np.mean(e**2))),
            }
    out["batch_by_heel_visibility"] = split
    # Near full extension the hip-to-ankle distance is flat in the knee angle
    # (d = √(l_f² + l_t² + 2 l_f l_t cos θ)), so a few mm along the leg become degrees.
    by_knee: dict = {}
    for side in ("r", "l"):
        j = COORDINATE_INDEX[f"knee_angle_{side}"]
        e = np.rad2deg(q_est[:, j] - q_ref[:, j])
        knee = -np.rad2deg(q_ref[:, j])  # flexion positive
        for lo, hi in ((-90.0, 10.0), (10.0, 30.0), (30.0, 90.0)):
            sel = (knee >= lo) & (knee < hi)
            by_knee[f"knee_{side}_flexion_{lo:g}_{hi:g}"] = {
                "fraction": float(sel.mean()),
                "rmsd": float(np.sqrt(np.mean(e[sel] ** 2))) if sel.any() else None,
                "bias": float(np.mean(e[sel])) if sel.any() else None,
            }
    out["batch_knee_by_flexion"] = by_knee
    out["batch"] = errors(traj.t, traj.q, session)
    return out


# --------------------------------------------------------------------------- estimators
def _install_per_unit_links(spec: dict[str, tuple[float, float]]) -> None:
    """Prototype: per-unit kinematic-link sigmas (rotation deg, position m) for the named
    units, the config's for the others."""
    import gtsam
    from gaitsam.factors import kinematic

    original = kinematic.LinkFamily.node

    def node(self, k, values):
        bundle = original(self, k, values)
        for r in bundle.residuals:
            unit = self.kinematics.units[r.unit]
            if unit in spec:
                rot_deg, pos = spec[unit]
                sigmas = r.noise.sigmas().copy()
                sigmas[:3], sigmas[3:6] = np.deg2rad(rot_deg), pos
                r.noise = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
        return bundle

    kinematic.LinkFamily.node = node


_CODE: dict[str, str] = {}


def _init_worker() -> None:
    """Serial windows inside each pool worker (the pool already keeps the cores busy, and
    a 60 s trial in one 70 s window is the layout the benchmark reports), and the SHA-1 of
    the estimator code this worker imported: another session edits it while we run."""
    import hashlib
    import importlib

    os.environ["GAITSAM_SMOOTHER_WORKERS"] = "1"
    for name in ("gaitsam.estimators.smoother", "gaitsam.estimators.problem", "gaitsam.factors.kinematic"):
        module = importlib.import_module(name)
        _CODE[name] = hashlib.sha1(Path(module.__file__).read_bytes()).hexdigest()[:12]


def _install_per_dof_motion_density(densities: dict[str, float]) -> None:
    """Prototype: white-noise-acceleration density per coordinate (rad²/s³ or m²/s³) for
    the named coordinates, the config's for the others."""
    from gaitsam.factors import priors

    from gaitsam.conventions import COORDINATE_INDEX

    original = priors.MotionFamily.__init__

    def __init__(self, config, times):
        original(self, config, times)
        for name, value in densities.items():
            self.density[COORDINATE_INDEX[name]] = value

    priors.MotionFamily.__init__ = __init__


def run_estimator(task: dict) -> dict:
    """One (session, method, config) in a worker process."""
    from gaitsam.factors import kinematic, priors
    from threadpoolctl import threadpool_limits

    from gaitsam import pipeline
    from gaitsam.estimators.registry import make_estimator

    session = session_for(task["source"], task["seed"], task["duration"])
    # Robustness perturbations of scripts/bench_smoother.py: heel_r hidden for 2 s at
    # mid-trial, or 10 % of the observations swapped with their IPPE alternative.
    interval = None
    if task.get("perturbation") in ("occlusion", "nominal"):
        from bench_smoother import OCCLUDED_UNIT, occlude

        # "nominal": the same interval's RMSD without the occlusion, the reference.
        interval = (0.5 * task["duration"] - 1.0, 0.5 * task["duration"] + 1.0)
        if task["perturbation"] == "occlusion":
            session = occlude(session, OCCLUDED_UNIT, *interval)
    elif task.get("perturbation") == "flips":
        from bench_smoother import flip

        session, _ = flip(session, 0.10, task["seed"])
    overrides = {FLAT_TO_SECTION.get(k, k): v for k, v in (task.get("overrides") or {}).items()}
    per_unit = overrides.pop("per_unit_link", None)
    per_dof = overrides.pop("per_dof_motion_density", None)
    originals = (kinematic.LinkFamily.node, priors.MotionFamily.__init__)
    try:
        if per_unit:
            _install_per_unit_links(per_unit)
        if per_dof:
            _install_per_dof_motion_density(per_dof)
        with threadpool_limits(1):
            est = make_estimator(task["method"], overrides=overrides or None)
            cpu = time.process_time()
            traj = pipeline.estimate(session, est)
            cpu = time.process_time() - cpu
    finally:
        kinematic.LinkFamily.node, priors.MotionFamily.__init__ = originals
    out = {k: v for k, v in task.items() if k != "duration"}
    out["cpu_s"] = cpu
    out["code_sha1"] = dict(_CODE)
    out["accuracy"] = errors(traj.t, traj.q, session)
    if interval is not None:
        from bench_smoother import _errors

        out["accuracy_interval"] = _errors(traj, session, *interval)
    return out


# --------------------------------------------------------------------------- summaries
def mean_over(rows: list[dict], key: str = "accuracy") -> dict:
    acc = [r[key] if key else r for r in rows]
    names = list(acc[0]["per_dof_rmsd"])
    return {
        "n": len(acc),
        "mean_angle_rmsd_deg": float(np.mean([a["mean_angle_rmsd_deg"] for a in acc])),
        "mean_translation_rmsd_cm": float(np.mean([a["mean_translation_rmsd_cm"] for a in acc])),
        "per_dof_rmsd": {n: float(np.mean([a["per_dof_rmsd"][n] for a in acc])) for n in names},
        "per_dof_abs_bias": {n: float(np.mean([abs(a["per_dof_bias"][n]) for a in acc])) for n in names},
    }


def summarise(doc: dict) -> None:
    summary: dict = {}
    floors = doc.get("floor", {}).get("runs", [])
    if floors:
        keys = [k for k in floors[0] if k != "seed"]
        summary["floor"] = {k: mean_over([f[k] for f in floors if k in f], key="") for k in keys}
        summary["floor"]["seeds"] = [f["seed"] for f in floors]
        paired = [f for f in floors if f["seed"] in doc.get("sources", {}).get("seeds", [])]
        if paired:
            summary["floor_paired_seeds"] = {k: mean_over([f[k] for f in paired], key="") for k in keys}
            summary["floor_paired_seeds"]["seeds"] = [f["seed"] for f in paired]
    runs = [r for name, part in doc.items() if name.startswith("sources") for r in part.get("runs", [])]
    runs = [r for r in runs if "accuracy" in r]
    if runs:
        table: dict = {}
        for r in runs:
            table.setdefault(r["source"], {}).setdefault(r["method"], []).append(r)
        summary["sources"] = {
            s: {m: {**mean_over(rows), "seeds": sorted(r["seed"] for r in rows)} for m, rows in by_m.items()}
            for s, by_m in table.items()
        }
    for part in ("tune", "check", "robustness"):
        runs = [r for name, sec in doc.items() if name.startswith(part) for r in sec.get("runs", [])]
        runs = [r for r in runs if "accuracy" in r]
        if runs:
            table = {}
            for r in runs:
                table.setdefault(r["variant"], []).append(r)
            summary[part] = {
                v: {**mean_over(rows), "seeds": sorted(r["seed"] for r in rows)} for v, rows in table.items()
            }
    doc["summary"] = summary


class Writer:
    """The JSON document, shared by invocations that run different parts at once: each
    write re-reads the file under a lock and replaces only the parts this one owns."""

    def __init__(self, args) -> None:
        self.owned: dict[str, dict] = {}
        self.meta = {
            "script": "scripts/accuracy_budget.py",
            "preset": PRESET,
            "duration_s": args.duration,
            "skip_s": SKIP_S,
            "provenance": {
                **provenance(PRESET),
                "uncommitted_estimator_files": _git_status("src/gaitsam/estimators", "factors"),
            },
            "calibration_preset": vars(load_sim_config(PRESET).calibration),
            "sources_definition": {k: (list(v) if v is not None else "all") for k, v in SOURCES.items()},
            "tune_variants": TUNE_VARIANTS,
        }
        self.doc = self._read()

    @staticmethod
    def _read() -> dict:
        try:
            return json.loads(OUT.read_text())
        except (OSError, ValueError):
            return {}

    def part(self, name: str, meta: dict) -> list:
        self.owned[name] = {**meta, "runs": []}
        return self.owned[name]["runs"]

    def write(self) -> None:
        import fcntl

        from gaitsam.io.atomic import atomic_write_text

        OUT.parent.mkdir(parents=True, exist_ok=True)
        with open(Path(tempfile.gettempdir()) / "accuracy_budget.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            doc = self._read()
            doc.update(self.meta)
            doc.update(self.owned)
            doc["updated"] = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
            summarise(doc)
            atomic_write_text(OUT, json.dumps(doc, indent=1, default=_jsonable))
            self.doc = doc


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(type(x))


def _git_status(*paths: str) -> list[str]:
    import subprocess

    try:
        return subprocess.run(
            ["git", "status", "--short", *paths], cwd=RESULTS.parents[1], capture_output=True, text=True
        ).stdout.splitlines()
    except OSError:
        return []


def run_pool(tasks: list[dict], workers: int, runs: list, writer: Writer, label: str) -> None:
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker) as pool:
        futures = {pool.submit(run_estimator, t): t for t in tasks}
        for fut in cf.as_completed(futures):
            t = futures[fut]
            try:
                r = fut.result()
            except Exception as e:
                r = {**{k: v for k, v in t.items() if k != "duration"}, "error": repr(e)}
            runs.append(r)
            writer.write()
            acc = r.get("accuracy", {})
            print(
                f"[{label}] {t.get('variant', t['source'])} {t['method']} seed {t['seed']}: "
                f"{acc.get('mean_angle_rmsd_deg', float('nan')):.2f} deg "
                f"{acc.get('mean_translation_rmsd_cm', float('nan')):.2f} cm  cpu {r.get('cpu_s', 0):.0f} s",
                flush=True,
            )


def best_variant(doc: dict) -> str:
    tune = doc["summary"]["tune"]
    return min(tune, key=lambda v: tune[v]["mean_angle_rmsd_deg"])


def report(doc: dict) -> str:
    """Markdown tables of the summary (RMSD per DoF, deg / cm)."""
    from gaitsam.conventions import COORDINATE_NAMES

    summary = doc.get("summary", {})
    short = {n: n.replace("pelvis_", "p_").replace("_angle", "").replace("subtalar", "subt") for n in COORDINATE_NAMES}
    head = "| | mean ° | trans cm | " + " | ".join(short[n] for n in COORDINATE_NAMES) + " |"
    rule = "|" + "---|" * (len(COORDINATE_NAMES) + 3)

    def row(label: str, s: dict) -> str:
        cells = " | ".join(f"{s['per_dof_rmsd'][n]:.2f}" for n in COORDINATE_NAMES)
        return f"| {label} | {s['mean_angle_rmsd_deg']:.2f} | {s['mean_translation_rmsd_cm']:.2f} | {cells} |"

    out = []
    for part in ("floor_paired_seeds", "floor"):
        if part in summary:
            out += [f"### {part} (seeds {summary[part].get('seeds')})", head, rule]
            out += [row(k, v) for k, v in summary[part].items() if k != "seeds"]
            out.append("")
    if "sources" in summary:
        out += ["### sources", head, rule]
        for source, by_method in summary["sources"].items():
            out += [row(f"{source} {m} {v['seeds']}", v) for m, v in by_method.items()]
        out.append("")
    for part in ("tune", "check", "robustness"):
        if part in summary:
            out += [f"### {part}", head, rule]
            out += [row(f"{v} {s['seeds']}", s) for v, s in summary[part].items()]
            out.append("")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["floor", "sources", "tune", "check"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--floor-seeds", nargs="+", type=int, default=list(range(1, 11)))
    ap.add_argument("--tune-seeds", nargs="+", type=int, default=[11, 12, 13])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sources", nargs="+", default=list(ESTIMATOR_SOURCES))
    ap.add_argument("--sources-section", default="sources", help="JSON section (another one to add sources)")
    ap.add_argument("--tune-section", default="tune")
    ap.add_argument("--tune-pairs", nargs="+", default=None, help="variant@seed pairs instead of the full grid")
    ap.add_argument("--check-section", default="check")
    ap.add_argument("--check-source", default="paper2021", help="calibration errors of the check sessions")
    ap.add_argument("--methods", nargs="+", default=list(METHODS))
    ap.add_argument("--variants", nargs="+", default=list(TUNE_VARIANTS))
    ap.add_argument(
        "--check-variants", nargs="+", default=None, help="variants to check on --seeds (default: the best tuned)"
    )
    args = ap.parse_args()
    # The main-process parts (measurement) solve their windows serially too, as the pool
    # workers do (_init_worker).  The committed measurement section predates this line:
    # its batch used two parallel windows (0.01 deg from the serial solve on seed 1).
    os.environ.setdefault("GAITSAM_SMOOTHER_WORKERS", "1")
    writer = Writer(args)
    if "floor" in args.parts:
        runs = writer.part(
            "floor",
            {
                "seeds": args.floor_seeds,
                "stride": FLOOR_STRIDE,
                "fit_sigmas": {"position_m": IK_POSITION_SIGMA, "rotation_deg": IK_ROTATION_SIGMA_DEG},
            },
        )
        for seed in args.floor_seeds:
            runs.append(floor_seed(seed, args.duration))
            writer.write()
            f = runs[-1]
            print(
                f"[floor] seed {seed}: calibrated/no_sta {f['calibrated_paper2021/no_sta']['mean_angle_rmsd_deg']:.2f}"
                f" deg, true/sta {f['true_subject/sta']['mean_angle_rmsd_deg']:.2f} deg",
                flush=True,
            )
    if "measurement" in args.parts:
        runs = writer.part("measurement", {"seeds": args.seeds, "source": "exact"})
        for seed in args.seeds:
            runs.append(measurement_seed(seed, args.duration))
            writer.write()
            f = runs[-1]
            print(
                f"[measurement] seed {seed}: frame-wise IK {f['framewise_ik_cam0']['mean_angle_rmsd_deg']:.2f} deg,"
                f" batch {f['batch']['mean_angle_rmsd_deg']:.2f} deg",
                flush=True,
            )
    if "sources" in args.parts:
        runs = writer.part(args.sources_section, {"seeds": args.seeds, "methods": args.methods})
        tasks = [
            {"source": s, "seed": seed, "method": m, "duration": args.duration}
            for seed in args.seeds
            for s in args.sources
            for m in args.methods
        ]
        run_pool(tasks, args.workers, runs, writer, "sources")
    if "tune" in args.parts:
        # Either every variant on every tuning seed, or explicit "variant@seed" pairs
        # (a screening of some variants on one seed, the promising ones on the others).
        if args.tune_pairs:
            pairs = [(p.rsplit("@", 1)[0], int(p.rsplit("@", 1)[1])) for p in args.tune_pairs]
        else:
            pairs = [(v, seed) for seed in args.tune_seeds for v in args.variants]
        runs = writer.part(args.tune_section, {"pairs": pairs, "method": "batch"})
        tasks = [
            {
                "source": "paper2021",
                "seed": seed,
                "method": "batch",
                "variant": v,
                "overrides": TUNE_VARIANTS[v],
                "duration": args.duration,
            }
            for v, seed in pairs
        ]
        run_pool(tasks, args.workers, runs, writer, "tune")
    if "check" in args.parts:
        variants = args.check_variants or [best_variant(writer.doc)]
        runs = writer.part(
            args.check_section,
            {"seeds": args.seeds, "method": "batch", "variants": variants, "source": args.check_source},
        )
        tasks = [
            {
                "source": args.check_source,
                "seed": seed,
                "method": "batch",
                # Runs on another calibration are labelled with it, so they never pool with these.
                "variant": v if args.check_source == "paper2021" else f"{v} [{args.check_source}]",
                "overrides": TUNE_VARIANTS[v],
                "duration": args.duration,
            }
            for seed in args.seeds
            for v in variants
        ]
        run_pool(tasks, args.workers, runs, writer, "check")
    if "robustness" in args.parts:
        variants = args.check_variants or ["default"]
        runs = writer.part("robustness", {"seeds": args.seeds, "method": "batch", "variants": variants})
        tasks = [
            {
                "source": "paper2021",
                "seed": seed,
                "method": "batch",
                "variant": f"{v} ({p})",
                "perturbation": p,
                "overrides": TUNE_VARIANTS[v],
                "duration": args.duration,
            }
            for seed in args.seeds
            for v in variants
            for p in ("nominal", "occlusion", "flips")
        ]
        run_pool(tasks, args.workers, runs, writer, "robustness")
    writer.write()
    if "report" in args.parts:
        print(report(writer.doc))


if __name__ == "__main__":
    main()
