"""Vision on real photos: OpenCV contrib's ArUco tutorial images (Apache-2.0, copied in data/aruco)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from gaitsam.cli import main
from gaitsam.vision import Camera, CameraCalibrator, CharucoBoardSpec, MarkerDetector, VisionError, get_dictionary
from gaitsam.vision.camera import read_images


@pytest.fixture(scope="module")
def aruco(repo_root: Path) -> Path:
    return repo_root / "data" / "aruco"


@pytest.fixture(scope="module")
def calibration_images(aruco: Path) -> list[Path]:
    return sorted((aruco / "images").glob("aruco_calibration__img_0[0-3].jpg"))


TUTORIAL_BOARD = CharucoBoardSpec(5, 7, 0.04, 0.02, "DICT_6X6_250")


def test_charuco_calibration_matches_opencv_tutorial(aruco, calibration_images):
    assert len(calibration_images) == 4
    calibrator = CameraCalibrator(TUTORIAL_BOARD).calibrate(read_images(calibration_images))
    reference = Camera.load(aruco / "params" / "tutorial_camera_charuco.yml")
    camera = calibrator.camera_
    for name in ("fx", "fy", "cx", "cy"):
        ours, theirs = getattr(camera, name), getattr(reference, name)
        assert abs(ours - theirs) / theirs < 0.02, f"{name}: {ours:.2f} vs reference {theirs:.2f}"
    assert calibrator.rms_ < 0.5
    assert camera.image_size == (640, 480)
    assert set(calibrator.per_view_errors_) == {p.name for p in calibration_images}
    assert all(0 < e < 0.5 for e in calibrator.per_view_errors_.values())
    assert not calibrator.rejected_


def test_calibration_rejects_blurred_views(calibration_images):
    views = list(read_images(calibration_images))
    blurred_name, blurred = views[0]
    views.append(("blurred.jpg", cv2.GaussianBlur(blurred, (0, 0), 2.5)))
    calibrator = CameraCalibrator(TUTORIAL_BOARD, min_sharpness=200.0).calibrate(views)
    assert "blurred.jpg" in calibrator.rejected_
    assert "blurred" in calibrator.rejected_["blurred.jpg"] or "corners" in calibrator.rejected_["blurred.jpg"]
    assert blurred_name in calibrator.per_view_errors_


def test_calibration_with_too_few_views_says_why(calibration_images):
    with pytest.raises(VisionError, match="usable board views"):
        CameraCalibrator(TUTORIAL_BOARD).calibrate(read_images(calibration_images[:2]))


def test_camera_yaml_round_trip_and_opencv_compatibility(tmp_path, aruco, calibration_images):
    camera = CameraCalibrator(TUTORIAL_BOARD).calibrate(read_images(calibration_images), name="cam1").camera_
    camera.w_T_camera = np.eye(4)
    camera.w_T_camera[:3, 3] = [1.0, 2.0, 3.0]
    camera.w_T_camera_cov = np.diag(np.arange(1.0, 7.0)) * 1e-6
    path = camera.save(tmp_path / "cam1.yaml")
    back = Camera.load(path)
    np.testing.assert_allclose(back.camera_matrix, camera.camera_matrix)
    np.testing.assert_allclose(back.dist_coeffs, camera.dist_coeffs)
    np.testing.assert_allclose(back.w_T_camera, camera.w_T_camera)
    np.testing.assert_allclose(back.w_T_camera_cov, camera.w_T_camera_cov)
    assert back.name == "cam1" and back.image_size == (640, 480)
    # A plain OpenCV program reads it too.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), camera.camera_matrix)
    fs.release()


def test_cli_camera_calibrate(tmp_path, calibration_images, capsys):
    out = tmp_path / "tutorial.yaml"
    code = main(
        ["camera-calibrate", *map(str, calibration_images), "--board", "5x7,0.04,0.02,DICT_6X6_250", "--out", str(out)]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "RMS reprojection error" in text and "img_00" in text
    assert Camera.load(out).fx == pytest.approx(452.5, rel=0.02)


def test_single_markers_photo_yields_exactly_the_printed_ids(aruco):
    image = cv2.imread(str(aruco / "images" / "aruco_detection__singlemarkersoriginal.jpg"))
    camera = Camera.load(aruco / "params" / "tutorial_camera_charuco.yml")
    camera = Camera(camera.camera_matrix, camera.dist_coeffs, (image.shape[1], image.shape[0]))
    detector = MarkerDetector(camera, "DICT_6X6_250", 0.05).detect(image)
    ids = sorted(d.marker_id for d in detector.detections_)
    assert ids == [23, 40, 62, 98, 124, 203]
    for d in detector.detections_:
        # Corners form a convex quadrilateral of a plausible size, and both IPPE solutions are reported.
        sides = np.linalg.norm(d.corners - np.roll(d.corners, 1, axis=0), axis=1)
        assert 20 < sides.min() and sides.max() < 300
        assert d.reproj_error <= d.alt_reproj_error
        assert np.isfinite(d.c_T_marker_alt).all()


def test_custom_dictionary_grid_board_and_diamonds(aruco):
    dictionary = get_dictionary(aruco / "params" / "tutorial_dict.yml")
    assert dictionary.bytesList.shape[0] == 35 and dictionary.markerSize == 6
    camera = Camera.from_fov((640, 480), 60.0)
    board = cv2.imread(str(aruco / "images" / "aruco_board_detection__gboriginal.png"))
    found = MarkerDetector(camera, dictionary, 0.04).detect(board).detections_
    assert sorted(d.marker_id for d in found) == list(range(35))
    diamonds = cv2.imread(str(aruco / "images" / "charuco_diamond_detection__diamondmarkers.png"))
    detector = MarkerDetector(camera, dictionary, 0.02)
    _, ids = detector.detect_corners(diamonds)
    # Four diamonds of 4 markers each are printed; the photo shows 8 markers (each diamond's ids repeat).
    assert len(ids) == 8
    assert set(ids.tolist()) <= set(range(35))
    # The predefined 6×6 dictionary reads the custom markers as nothing (or something else): not the board.
    other = MarkerDetector(camera, "DICT_6X6_250", 0.04).detect(board).detections_
    assert sorted(d.marker_id for d in other) != list(range(35))


def test_unknown_dictionary_is_a_clear_error(tmp_path):
    with pytest.raises(VisionError, match=r"unknown ArUco dictionary 'DICT_9X9_1'.*DICT_4X4_50"):
        get_dictionary("DICT_9X9_1")
    bad = tmp_path / "dict.yml"
    bad.write_text("%YAML:1.0\nfoo: 1\n")
    with pytest.raises(VisionError, match="not an ArUco dictionary"):
        get_dictionary(bad)


def test_missing_calibration_is_a_clear_error(tmp_path):
    with pytest.raises(VisionError, match="not found; calibrate the camera"):
        Camera.load(tmp_path / "nope.yaml")
    partial = tmp_path / "partial.yaml"
    partial.write_text("%YAML:1.0\nimage_width: 640\n")
    with pytest.raises(VisionError, match="missing field 'camera_matrix'"):
        Camera.load(partial)


def test_too_oblique_views_are_rejected_with_the_reason(calibration_images):
    # The four photos show the board 29–33° off the optical axis.
    with pytest.raises(VisionError, match="too oblique"):
        CameraCalibrator(TUTORIAL_BOARD, max_obliquity_deg=30.0).calibrate(read_images(calibration_images))
    calibrator = CameraCalibrator(TUTORIAL_BOARD, max_obliquity_deg=45.0).calibrate(read_images(calibration_images))
    assert all(29.0 < a < 34.0 for a in calibrator.obliquity_deg_.values())


def test_cli_camera_calibrate_from_a_video_of_the_board(tmp_path, calibration_images, capsys):
    from gaitsam.vision import VideoWriter

    video = tmp_path / "board.avi"
    with VideoWriter(video, 30.0, (640, 480), fourcc="FFV1") as writer:  # lossless: the photos unchanged
        for path in calibration_images:
            writer.write(cv2.imread(str(path)))
    out = tmp_path / "cam.yaml"
    args = ["camera-calibrate", str(video), "--board", "5x7,0.04,0.02,DICT_6X6_250", "--out", str(out)]
    assert main([*args, "--every", "1"]) == 0
    assert "board.avi#3" in capsys.readouterr().out
    camera = Camera.load(out)
    assert camera.fx == pytest.approx(452.5, rel=0.02) and camera.cy == pytest.approx(277.8, rel=0.02)


def test_marker_corners_on_real_photos_agree_with_the_charuco_board_model(calibration_images):
    """Real-photo check of the corner refinement: the ChArUco board's ArUco markers have known
    positions on the board, whose pose in each photo the chessboard corners give (calibration).
    gaitsam's edge-line corners sit closer to the model than OpenCV's refinements."""
    board = TUTORIAL_BOARD.board()
    views = list(read_images(calibration_images))
    detector = cv2.aruco.CharucoDetector(board)
    object_points, image_points = [], []
    for _, image in views:
        corners, ids, _, _ = detector.detectBoard(image)
        obj, img = board.matchImagePoints(corners, ids)
        object_points.append(obj)
        image_points.append(img)
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(object_points, image_points, (640, 480), None, None)
    camera = Camera(K, dist.ravel(), (640, 480))
    board_corners = {int(i): np.asarray(c, dtype=float) for i, c in zip(board.getIds().ravel(), board.getObjPoints())}

    def rms_error(refinement: str) -> float:
        errors = []
        for (_, image), rvec, tvec in zip(views, rvecs, tvecs, strict=True):
            found = MarkerDetector(camera, "DICT_6X6_250", 0.02, corner_refinement=refinement).detect(image)
            for d in found.detections_:
                model, _ = cv2.projectPoints(board_corners[d.marker_id], rvec, tvec, K, dist)
                errors.append(np.linalg.norm(d.corners - model.reshape(4, 2), axis=1))
        e = np.concatenate(errors)
        assert e.size >= 250  # 17 markers × 4 corners in each of the 4 photos, nearly all found
        return float(np.sqrt(np.mean(e**2)))

    ours = rms_error("edges")
    assert ours < 0.65
    for refinement in ("subpix", "contour", "none"):
        assert ours < 0.8 * rms_error(refinement), refinement
