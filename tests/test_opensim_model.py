"""OpenSim as model, reader and peer: round trips checked by OpenSim 4.6 itself.

Skipped with the reason where the ``opensim`` extra is not installed.
"""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_NAMES, MARKER_ROLES, N_DOF, SEGMENT_NAMES, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.resources import data_path
from gaitsam.session import Session
from gaitsam.subject import Subject

osim = pytest.importorskip("opensim", reason="OpenSim is not installed: `pip install gaitsam[opensim]`")

from gaitsam.io.opensim import (  # noqa: E402
    check_mot_loads,
    marker_name,
    osim_body_name,
    osim_forward_kinematics,
    write_osim,
)


def _rotation_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


@pytest.fixture(scope="module")
def subject():
    return Session.load(data_path("sample/walk")).subject


@pytest.fixture(scope="module")
def osim_file(subject, tmp_path_factory):
    return write_osim(subject, tmp_path_factory.mktemp("osim") / "subject.osim")


def test_osim_has_gait2392_names_and_rotation_sequences(osim_file):
    model = osim.Model(str(osim_file))
    model.initSystem()
    assert [model.getCoordinateSet().get(k).getName() for k in range(N_DOF)] == [
        *COORDINATE_NAMES[:6][:3],
        *COORDINATE_NAMES[3:6],
        *COORDINATE_NAMES[6:],
    ]
    joints = [model.getJointSet().get(k).getName() for k in range(model.getJointSet().getSize())]
    assert joints == ["ground_pelvis"] + [f"{j}_{s}" for s in ("r", "l") for j in ("hip", "knee", "ankle", "subtalar")]
    pelvis = osim.CustomJoint.safeDownCast(model.getJointSet().get("ground_pelvis")).getSpatialTransform()
    axes = [
        (pelvis.getTransformAxis(k).getCoordinateNamesInArray().get(0), pelvis.getTransformAxis(k).getAxis())
        for k in range(6)
    ]
    assert [(n, tuple(a.get(i) for i in range(3))) for n, a in axes] == [
        ("pelvis_tilt", (0, 0, 1)),
        ("pelvis_list", (1, 0, 0)),
        ("pelvis_rotation", (0, 1, 0)),
        ("pelvis_tx", (1, 0, 0)),
        ("pelvis_ty", (0, 1, 0)),
        ("pelvis_tz", (0, 0, 1)),
    ]
    hip_l = osim.CustomJoint.safeDownCast(model.getJointSet().get("hip_l")).getSpatialTransform()
    assert tuple(hip_l.getTransformAxis(1).getAxis().get(i) for i in range(3)) == (-1, 0, 0)  # mirrored adduction
    bodies = {model.getBodySet().get(k).getName() for k in range(model.getBodySet().getSize())}
    assert {"pelvis", "femur_r", "tibia_r", "talus_r", "calcn_r", "calcn_l"} <= bodies


def test_opensim_forward_kinematics_agrees_with_gaitsam(subject, osim_file):
    """Bodies within 1 mm and 0.1° (measured: 1e-15 m, 1e-6° — the same kinematics), markers too."""
    model = osim.Model(str(osim_file))
    state = model.initSystem()
    lm = LowerLimbModel(subject)
    rng = np.random.default_rng(7)
    for _ in range(10):
        q = rng.uniform(-0.7, 0.7, N_DOF)
        q[3:6] = rng.uniform(-1.0, 1.0, 3)
        poses = osim_forward_kinematics(model, q, [osim_body_name(s) for s in SEGMENT_NAMES], state)
        for segment in SEGMENT_NAMES:
            ours, theirs = lm.segment_pose(q, segment), poses[osim_body_name(segment)]
            assert np.abs(ours[:3, 3] - theirs[:3, 3]).max() < 1e-3
            assert _rotation_angle_deg(ours, theirs) < 0.1
        for unit in UNIT_NAMES:
            for role in MARKER_ROLES:
                p = model.getMarkerSet().get(marker_name(unit, role)).getLocationInGround(state)
                ours = lm.marker_pose(q, unit, role)[:3, 3]
                assert np.abs(ours - np.array([p.get(i) for i in range(3)])).max() < 1e-3


def test_every_mot_gaitsam_writes_loads_on_its_osim_and_on_scaled_gait2392(osim_file, tmp_path, shared_data):
    from gaitsam import pipeline
    from gaitsam.io.opensim import write_coordinates
    from gaitsam.results import RunOptions
    from gaitsam.trajectory import Trajectory

    folder = data_path("sample/walk")
    session = Session.load(folder)
    trajectory = Trajectory(t=session.truth.t[:200], q=session.truth.q[:200], method="truth")
    results = pipeline.write(tmp_path / "res", trajectory, session, method="truth", options=RunOptions(gait=False))
    mine = write_coordinates(tmp_path / "coordinates.mot", trajectory.t, trajectory.q)
    gait2392 = shared_data / "opensim" / "gait2392_subject01_simbody.osim"
    for mot in (results / "coordinates.mot", folder / "truth" / "coordinates.mot", mine):
        for model in (osim_file, gait2392):
            report = check_mot_loads(model, mot)
            assert set(COORDINATE_NAMES) <= set(report["coordinates_matched"]), (mot, model)
            assert report["unmatched_columns"] == []
            assert report["rows"] > 0 and report["max_abs_deg"] < 180.0  # read in degrees, posed row by row


def test_osim_carries_the_visual_shapes(osim_file):
    text = osim_file.read_text()
    assert text.count("<Brick") >= 3 + 2 and text.count("<Cylinder") == 4 and text.count("<Sphere") == 6


def test_opensim_ik_recovers_noise_free_poses(tmp_path):
    """On noise-free observations (FK of the model) OpenSim IK returns the coordinates: the pelvis
    exactly, the legs to a fraction of a degree (its tracking lags near the straight knee, a
    singular configuration of the leg, by up to 5° at single frames; measured 0.37° RMSD, pelvis 0.3 mm)."""
    from gaitsam.estimators.opensim_ik import OpenSimIk
    from gaitsam.gait.metrics import joint_errors
    from gaitsam.session import MarkerObservations
    from test_results import gait_coordinates

    session = Session.load(data_path("sample/walk"))
    subject = Subject()
    lm = LowerLimbModel(subject)
    t = np.arange(0.0, 1.5, 1.0 / 60.0)
    q, _, _ = gait_coordinates(t)
    rows = {k: [] for k in ("t", "frame", "camera", "unit", "role", "id", "T")}
    for k, (tk, qk) in enumerate(zip(t, q)):
        for unit in UNIT_NAMES:
            for role in MARKER_ROLES:
                rows["t"].append(tk)
                rows["frame"].append(k)
                rows["camera"].append("cam0")
                rows["unit"].append(unit)
                rows["role"].append(role)
                rows["id"].append(0)
                rows["T"].append(lm.marker_pose(qk, unit, role))
    T = np.array(rows["T"])
    from gaitsam.conventions import matrix_to_quat

    session.markers = MarkerObservations(
        rows["t"],
        rows["frame"],
        rows["camera"],
        rows["unit"],
        rows["role"],
        rows["id"],
        T[:, :3, 3],
        matrix_to_quat(T[:, :3, :3]),
    )
    session.subject = subject
    session.cameras = {"cam0": None}
    full = OpenSimIk().estimate(session)
    err = joint_errors(full.t, full.q, t, q, skip_s=0.0)
    assert err["mean_angle_rmsd_deg"] < 0.5 and err["mean_translation_rmsd_cm"] < 0.05
    for dof in ("pelvis_tilt", "pelvis_list", "pelvis_rotation", "hip_adduction_r", "subtalar_angle_l"):
        assert err[dof]["rmsd"] < 0.05, dof
    assert full.diagnostics["mean_marker_error_rms_m"] < 1e-3


def test_cameras_are_fused_by_inverse_covariance():
    """Two cameras, same noise: the target is their mean; a camera with twice the reprojection
    error (twice the sigma, four times the variance) weighs a quarter."""
    from gaitsam.estimators.opensim_ik import OpenSimIkConfig, fuse_marker_positions
    from gaitsam.session import MarkerObservations

    session = Session.load(data_path("sample/walk"))
    cfg = OpenSimIkConfig(marker_reference_reproj_px=1.0, use_orientations=False)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for reproj, expected in (((1.0, 1.0), 0.5), ((1.0, 2.0), 0.2)):
        session.markers = MarkerObservations(
            [0.0, 0.0],
            [0, 0],
            ["a", "b"],
            ["sacrum", "sacrum"],
            ["central", "central"],
            [0, 0],
            [[0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
            [q, q],
            reproj_error=list(reproj),
        )
        session.cameras = {"a": None, "b": None}
        fused = fuse_marker_positions(session, cfg)
        column = fused.names.index("sacrum_central")
        np.testing.assert_allclose(fused.positions[0, column], [expected, 1.0, 0.0], atol=1e-12)
        sigma2 = (cfg.marker_position_sigma_m * np.array(reproj)) ** 2
        assert fused.weights[0, column] == pytest.approx(np.sum(1.0 / sigma2))
