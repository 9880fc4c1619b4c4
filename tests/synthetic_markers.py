"""Skin markers rigidly fixed on gaitsam's own model: marker trials whose kinematics are known exactly.

The markers carry the labels of the shipped OpenSim Gait2392 example set (lateral and
medial epicondyles and malleoli, heel and toe at the same height, thigh, shank and toe
markers), placed so that the anatomical definitions of :mod:`gaitsam.mocap.kinematics`
give back the model's own frames: the reference fitted to them must return the motion
that made them.
"""

from __future__ import annotations

import numpy as np

from gaitsam.calibration.anatomy import hip_joint_centres
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject

PELVIS_WIDTH = 0.25
PELVIS_DEPTH = 0.17


def synthetic_subject() -> Subject:
    """The default subject with its hip centres where Harrington puts them for the pelvis markers."""
    hjc = hip_joint_centres(PELVIS_WIDTH, PELVIS_DEPTH, "harrington")
    return Subject(name="synthetic", hip_centre_r=hjc["r"], hip_centre_l=hjc["l"])


def marker_layout(subject: Subject) -> dict[str, tuple[str, np.ndarray]]:
    """Label → (segment, position in the segment frame)."""
    layout = {
        "R.ASIS": ("pelvis", np.array([0.0, 0.0, PELVIS_WIDTH / 2])),
        "L.ASIS": ("pelvis", np.array([0.0, 0.0, -PELVIS_WIDTH / 2])),
        "V.Sacral": ("pelvis", np.array([-PELVIS_DEPTH, 0.0, 0.0])),
    }
    for side, s in (("r", 1.0), ("l", -1.0)):
        P = side.upper()
        lf, lt = subject.femur_length(side), subject.tibia_length(side)
        layout[f"{P}.Knee.Lat"] = (f"femur_{side}", np.array([0.0, -lf, 0.05 * s]))
        layout[f"{P}.Knee.Med"] = (f"femur_{side}", np.array([0.0, -lf, -0.05 * s]))
        layout[f"{P}.Thigh.Upper"] = (f"femur_{side}", np.array([0.02, -0.5 * lf, 0.07 * s]))
        layout[f"{P}.Thigh.Front"] = (f"femur_{side}", np.array([0.07, -0.3 * lf, 0.01 * s]))
        layout[f"{P}.Ankle.Lat"] = (f"tibia_{side}", np.array([0.0, -lt, 0.035 * s]))
        layout[f"{P}.Ankle.Med"] = (f"tibia_{side}", np.array([0.0, -lt, -0.035 * s]))
        layout[f"{P}.Shank.Upper"] = (f"tibia_{side}", np.array([0.03, -0.5 * lt, 0.06 * s]))
        layout[f"{P}.Shank.Front"] = (f"tibia_{side}", np.array([0.06, -0.3 * lt, 0.0]))
        layout[f"{P}.Heel"] = (f"foot_{side}", np.array([-0.07, -0.04, 0.0]))
        layout[f"{P}.Toe.Tip"] = (f"foot_{side}", np.array([0.14, -0.04, 0.0]))
        layout[f"{P}.Toe.Lat"] = (f"foot_{side}", np.array([0.11, -0.05, 0.04 * s]))
        layout[f"{P}.Toe.Med"] = (f"foot_{side}", np.array([0.12, -0.05, -0.03 * s]))
    return layout


def model_markers(subject: Subject, Q: np.ndarray) -> dict[str, np.ndarray]:
    """World positions (N, 3) of every marker of :func:`marker_layout` along ``Q`` (N, 18)."""
    model = LowerLimbModel(subject)
    layout = marker_layout(subject)
    poses = {seg: model.frame_poses_batch(Q, seg) for seg in {seg for seg, _ in layout.values()}}
    return {
        label: np.einsum("nij,j->ni", poses[seg][:, :3, :3], local) + poses[seg][:, :3, 3]
        for label, (seg, local) in layout.items()
    }


def to_lab(markers: dict[str, np.ndarray], t: np.ndarray, velocity: float = 0.0) -> dict[str, np.ndarray]:
    """R0 positions as a Z-up lab walking along −Y records them, moved along −Y at ``velocity`` (m/s)."""
    # R0 (X forward, Y up, Z right) -> lab (forward = -Y, up = +Z, right = -X).
    R = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    shift = np.array([0.3, 2.0, 0.0])
    return {k: v @ R.T + shift + np.outer(t, [0.0, -velocity, 0.0]) for k, v in markers.items()}
