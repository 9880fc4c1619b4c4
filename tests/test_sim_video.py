"""Rendered videos of a simulated session: the vision pipeline finds the session's markers."""

from __future__ import annotations

import numpy as np

from gaitsam.sim import Simulator, load_preset
from gaitsam.sim.video import render_videos
from gaitsam.vision.camera import Camera
from gaitsam.vision.detect import MarkerDetector
from gaitsam.vision.video import VideoReader


def test_rendered_frames_show_the_session_markers_at_their_corners(tmp_path):
    simulator = Simulator(load_preset("ideal"), seed=1)
    session = simulator.simulate(1.0)
    frames = 6
    paths = render_videos(simulator, session, tmp_path, max_frames=frames, noise_std=1.0)
    assert set(paths) == {"cam0", "cam1"}
    for name, path in paths.items():
        camera = Camera.load(tmp_path / f"{name}.yml")
        np.testing.assert_allclose(camera.w_T_camera, session.cameras[name])
        detector = MarkerDetector(camera, "DICT_4X4_50", 0.036)
        obs = session.markers.for_camera(name)
        recorded = session.truth.sensors[f"camera__{name}__t_recorded"][:frames]
        errors, expected, found = [], 0, 0
        for k, frame in enumerate(VideoReader(path)):
            assert frame.t == np.float64(recorded[k]) or abs(frame.t - recorded[k]) < 1e-9
            detector.detect(frame.image)
            corners = {d.marker_id: d.corners for d in detector.detections_}
            for r in np.flatnonzero(obs.frame == k):
                expected += 1
                if obs.marker_id[r] in corners:
                    found += 1
                    errors.append(np.abs(corners[obs.marker_id[r]] - obs.corners[r]).max())
        assert k == frames - 1
        assert found >= 0.8 * expected
        assert np.median(errors) < 0.4 and np.max(errors) < 1.5
