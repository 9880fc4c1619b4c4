"""The camera worker's cheap paths give what the plain ones give: luma decoding, batched fusion, fast recording."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gaitsam.conventions import MARKER_SIZE_M, matrix_to_quat, pose_matrix
from gaitsam.live.capture import _VideoFile
from gaitsam.live.recorder import format_marker_rows
from gaitsam.session import MarkerObservations
from gaitsam.vision import BraceletMap, Camera, MarkerStreamFusion, render_markers
from gaitsam.vision.camera import to_gray
from gaitsam.vision.render import look_at, project_marker_corners

DICT = "DICT_4X4_50"
BRACELETS = BraceletMap(
    {0: ("sacrum", "central"), 1: ("sacrum", "left"), 2: ("sacrum", "right"), 3: ("heel_r", "central")}, DICT
)


@pytest.fixture(scope="module")
def scene():
    """A 720p camera 2 m from four markers turned 10–35° away from it, and their poses in R0."""
    w_T_camera = look_at(np.array([0.0, 1.0, 2.0]), [0.0, 1.0, 0.0])
    camera = Camera.from_fov((1280, 720), 60.0, name="cam0", w_T_camera=w_T_camera)
    rng = np.random.default_rng(4)
    poses = {}
    for marker_id, x in zip(range(4), (-0.45, -0.15, 0.15, 0.45), strict=True):
        # Face (+Z) towards the camera (+Z of R0 here), tilted about X and Y.
        R = Rotation.from_euler("xyz", [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(-90, 90)], degrees=True)
        poses[marker_id] = pose_matrix(R.as_matrix(), [x, 1.0 + rng.uniform(-0.2, 0.2), 0.0])
    return camera, poses


def test_luma_decoding_finds_what_colour_decoding_finds(tmp_path, scene):
    """MJPG frames handed over as their luma plane: the same markers, corners within 0.05 px of the
    BGR-decoded ones (the luma differs from BGR→gray by rounding only), and near the truth."""
    camera, poses = scene
    path = tmp_path / "cam0.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 60.0, camera.image_size)
    rng = np.random.default_rng(5)
    for _ in range(3):
        writer.write(render_markers(camera, poses, MARKER_SIZE_M, DICT, noise_std=1.5, rng=rng))
    writer.release()
    luma = _VideoFile(path)
    assert luma._pending is not None, "MJPG should decode to its luma plane"
    colour = cv2.VideoCapture(str(path))
    truth = {i: project_marker_corners(camera, T, MARKER_SIZE_M) for i, T in poses.items()}
    for _ in range(3):
        gray = luma.read()
        ok, bgr = colour.read()
        assert ok and gray.ndim == 2 and gray.shape == bgr.shape[:2]
        found = {}
        for image in (gray, to_gray(bgr)):
            detections = BRACELETS.detector(camera).detect(image).detections_
            found[image is gray] = {d.marker_id: d.corners for d in detections}
        assert sorted(found[True]) == sorted(found[False]) == [0, 1, 2, 3]
        for i in range(4):
            assert np.abs(found[True][i] - found[False][i]).max() < 0.05
            assert np.abs(found[True][i] - truth[i]).max() < 0.5
    luma.close()
    colour.release()


def test_fusion_rows_are_each_markers_pose_in_r0(scene):
    """Converted in one batch, each row is still w_T_camera · c_T_marker of its own marker (both IPPE poses)."""
    camera, poses = scene
    image = render_markers(camera, poses, MARKER_SIZE_M, DICT, noise_std=1.0, rng=np.random.default_rng(6))
    detections = BRACELETS.detector(camera).detect(image).detections_
    assert len(detections) == 4
    rows = MarkerStreamFusion(BRACELETS).add(camera, 7, 1.25, detections).rows_
    assert [r["marker_id"] for r in rows] == [d.marker_id for d in detections]
    for d, row in zip(detections, rows, strict=True):
        for prefix, c_T in (("", d.c_T_marker), ("alt_", d.c_T_marker_alt)):
            w_T = camera.w_T_camera @ c_T
            q = np.array([row[f"{prefix}q{a}"] for a in "wxyz"])
            np.testing.assert_allclose(q, matrix_to_quat(w_T[:3, :3]), atol=1e-12)
            np.testing.assert_allclose([row[f"{prefix}p{a}"] for a in "xyz"], w_T[:3, 3], atol=1e-12)
        assert (row["unit"], row["role"]) == BRACELETS.markers[d.marker_id]
        # ... and near the truth: within 1 cm of where the marker was rendered.
        assert np.linalg.norm([row[f"p{a}"] - poses[d.marker_id][j, 3] for j, a in enumerate("xyz")]) < 0.01


def test_marker_rows_are_written_as_numbers_that_read_back_exactly():
    """Every field at its shortest round-trip repr; a missing optional field (NaN) an empty one."""
    rng = np.random.default_rng(7)
    n = 3
    obs = MarkerObservations(
        t=np.array([0.1, 0.1, 1 / 3]),
        frame=np.array([4, 4, 5]),
        camera=np.array(["cam0", "cam1", "cam0"]),
        unit=np.array(["sacrum", "heel_r", "heel_l"]),
        role=np.array(["central", "left", "right"]),
        marker_id=np.array([0, 4, 8]),
        position=rng.normal(size=(n, 3)),
        quaternion=rng.normal(size=(n, 4)),
        reproj_error=np.array([0.2, np.nan, 0.3]),
        alt_position=rng.normal(size=(n, 3)),
        alt_quaternion=rng.normal(size=(n, 4)),
        alt_reproj_error=np.array([0.4, 0.5, np.nan]),
        corners=rng.normal(size=(n, 4, 2)).astype(np.float32),
    )
    rows = [r.split(",") for r in format_marker_rows(obs)]
    assert all(len(r) == 30 for r in rows)
    for i, r in enumerate(rows):
        assert r[:6] == [
            repr(float(obs.t[i])),
            str(obs.frame[i]),
            obs.camera[i],
            obs.unit[i],
            obs.role[i],
            str(obs.marker_id[i]),
        ]
        np.testing.assert_array_equal([float(v) for v in r[6:13]], np.r_[obs.position[i], obs.quaternion[i]])
        optional = np.r_[
            obs.reproj_error[i],
            obs.alt_position[i],
            obs.alt_quaternion[i],
            obs.alt_reproj_error[i],
            obs.corners[i].ravel(),
        ]
        np.testing.assert_array_equal([float(v) if v else np.nan for v in r[13:]], optional)
    assert rows[1][13] == "" and rows[2][21] == ""
