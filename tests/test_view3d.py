"""The 3D view and the report's animation: the URDF's shapes, the uncertainty, and what a browser draws.

The browser checks open the pages in headless Chromium (``tests/browser.py``) and look
for the skeleton where the pelvis projects through the view's known starting camera.
"""

from __future__ import annotations

import re

import numpy as np
import pinocchio as pin
import pytest

from browser import chromium_or_skip, differs_from_background, screenshot
from gaitsam import pipeline
from gaitsam.cli import main as cli
from gaitsam.conventions import COORDINATE_INDEX, N_DOF
from gaitsam.model import LowerLimbModel
from gaitsam.report.scene3d import (
    BACKGROUND_RGB,
    build_scene,
    position_covariances,
    project_to_pixels,
    scene_html,
)
from gaitsam.resources import data_path
from gaitsam.results import RunOptions
from gaitsam.session import Session
from gaitsam.trajectory import Trajectory

WINDOW = (900, 640)
TX_SD = 0.01
"""The test trajectory's only uncertainty: pelvis_tx with a 1 cm standard deviation."""


def _sample():
    return data_path("sample/walk")


@pytest.fixture(scope="module")
def results_folder(tmp_path_factory):
    """A results folder holding the sample's truth, 3 s of it, with a known covariance."""
    folder = _sample()
    session = Session.load(folder)
    keep = session.truth.t <= session.truth.t[0] + 3.0
    cov = np.zeros((int(keep.sum()), N_DOF, N_DOF))
    cov[:, COORDINATE_INDEX["pelvis_tx"], COORDINATE_INDEX["pelvis_tx"]] = TX_SD**2
    trajectory = Trajectory(t=session.truth.t[keep], q=session.truth.q[keep], q_cov=cov, method="truth")
    out = tmp_path_factory.mktemp("view") / "truth"
    return pipeline.write(
        out, trajectory, session, method="truth", session_folder=folder, options=RunOptions(gait=False)
    )


def test_urdf_visuals_are_where_the_model_puts_them(tmp_path):
    """Pinocchio's URDF parser reads every shape back, placed as the model says."""
    model = LowerLimbModel()
    path = model.write_urdf(tmp_path / "model.urdf")
    urdf_model, _, visual_model = pin.buildModelsFromUrdf(str(path))
    visuals = model.visuals()
    assert visual_model.ngeoms == len(visuals) == 7 + 6 + 3 * 4  # segments, joint centres, units with 3 markers
    q = np.deg2rad(np.linspace(-20, 25, N_DOF))
    q[3:6] = [0.3, 0.9, -0.1]
    data, geometry_data = urdf_model.createData(), visual_model.createData()
    q_urdf = np.array([q[COORDINATE_INDEX[urdf_model.names[j]]] for j in range(1, urdf_model.njoints)])
    pin.forwardKinematics(urdf_model, data, q_urdf)
    pin.updateGeometryPlacements(urdf_model, data, visual_model, geometry_data)
    placed = [geometry_data.oMg[k].homogeneous for k in range(visual_model.ngeoms)]
    for v in visuals:
        expected = model.frame_pose(q, v.frame) @ v.frame_T_visual
        assert min(np.abs(expected - T).max() for T in placed) < 1e-7, v.name
    femur = next(v for v in visuals if v.name == "femur_r")
    assert femur.size[1] == pytest.approx(model.subject.femur_length_r)  # sized from the subject


def test_uncertainty_is_the_covariance_propagated_to_positions(results_folder):
    session = Session.load(_sample())
    model = LowerLimbModel(session.subject)
    q = session.truth.q[:5]
    cov = np.zeros((5, N_DOF, N_DOF))
    cov[:, COORDINATE_INDEX["pelvis_tx"], COORDINATE_INDEX["pelvis_tx"]] = TX_SD**2
    # A pure forward translation of the pelvis moves every point forward by the same amount.
    P = position_covariances(model, q, cov, "knee_centre_r")
    np.testing.assert_allclose(P[:, 0, 0], TX_SD**2, rtol=1e-12)
    np.testing.assert_allclose(P[:, 1:, 1:], 0.0, atol=1e-15)


def test_scene_has_every_layer(results_folder):
    from gaitsam.results import RunResults

    session = Session.load(_sample())
    res = RunResults.load(results_folder)
    scene = build_scene(res.trajectory, session.subject, session, rate_hz=30.0)
    # The 100 Hz truth is subsampled (every 3rd sample for 30 Hz), never interpolated.
    assert scene.n_frames == len(res.trajectory.t[::3])
    assert scene.duration == pytest.approx(3.0, abs=0.05)
    page = scene_html(scene)
    assert page.count("<script") == 2 and "src=" not in page.split("<script")[1][:20]
    text = "\n".join(c.decode("latin-1") for c in scene.commands)
    for layer in ("gaitsam/segments/pelvis", "gaitsam/uncertainty/knee_centre_r", "gaitsam/observed/", "gaitsam/floor"):
        assert layer in text, layer
    assert "gaitsam/cameras/" in text or any("cameras without a pose" in n for n in scene.notes)


def _pelvis_box(scene, window, half=12):
    x, y = project_to_pixels(scene.first_pose["pelvis"][:3, 3], scene, *window)
    return int(x) - half, int(y) - half, int(x) + half, int(y) + half


def test_gaitsam_view_draws_the_skeleton_in_a_browser(results_folder, tmp_path):
    browser = chromium_or_skip()
    page = tmp_path / "view.html"
    assert cli(["view", str(results_folder), "--out", str(page), "--no-browser"]) == 0
    rgb = screenshot(browser, page, tmp_path / "view.png", window=WINDOW)
    assert tuple(rgb[5, 5]) == BACKGROUND_RGB
    from gaitsam.results import RunResults

    session = Session.load(_sample())
    scene = build_scene(RunResults.load(results_folder).trajectory, session.subject, session)
    assert differs_from_background(rgb, _pelvis_box(scene, WINDOW)) > 0.5  # the pelvis is drawn there
    assert differs_from_background(rgb, (5, 5, 120, 120)) == 0.0  # and the sky is empty


def test_report_embeds_an_offline_3d_animation_that_draws(results_folder, tmp_path):
    browser = chromium_or_skip()
    from gaitsam.report.html import run_report
    from gaitsam.results import RunResults

    session = Session.load(_sample())
    res = RunResults.load(results_folder)
    report = run_report({"truth": res}, session, tmp_path / "report.html", svg=False)
    html = report.read_text(encoding="utf-8")
    assert '<iframe id="animation3d"' in html
    assert not re.search(r"""(src|href)\s*=\s*["']?https?://""", html)  # nothing fetched from the network
    window = (1100, 1400)
    rgb = screenshot(browser, report, tmp_path / "report.png", window=window)
    # The iframe is where the page shows the view's background colour.
    inside = np.all(rgb == np.array(BACKGROUND_RGB), axis=-1)
    ys, xs = np.nonzero(inside)
    assert inside.sum() > 100_000, "the 3D animation's frame is not on the screenshot"
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    scene = build_scene(res.trajectory, session.subject, session, rate_hz=25.0)
    bx0, by0, bx1, by1 = _pelvis_box(scene, (x1 - x0, y1 - y0))
    crop = rgb[y0:y1, x0:x1]
    assert differs_from_background(crop, (bx0, by0, bx1, by1)) > 0.5


def test_a_reversed_time_range_and_a_mistyped_report_input_are_the_users_mistake(results_folder, tmp_path, capsys):
    capsys.readouterr()
    page = tmp_path / "view.html"
    assert cli(["view", str(results_folder), "--start", "8", "--end", "2", "--out", str(page)]) == 2
    err = capsys.readouterr().err
    assert "--end (2 s) must be later than --start (8 s)" in err and "unexpected" not in err, err
    assert not page.exists()
    # An earlier report at the default path must not hide a mistyped input folder.
    report = tmp_path / "report.html"
    report.write_text("an earlier report\n")
    typo = tmp_path / "ekf-fz"
    assert cli(["report", str(results_folder), str(typo), "--out", str(report)]) == 2
    err = capsys.readouterr().err
    assert "ekf-fz: not a results folder" in err, err
    assert report.read_text() == "an earlier report\n"
