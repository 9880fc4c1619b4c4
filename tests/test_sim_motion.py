"""True motion from real gait: templates, treadmill walking, variability, user files."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX, GAIT2392_PELVIS_TO_ISB_TILT_DEG, RAD2DEG
from gaitsam.gait.events import detect_gait_events, forward_axis_vector
from gaitsam.io.opensim import write_coordinates
from gaitsam.model import LowerLimbModel
from gaitsam.sim import Simulator, load_preset, simulate_session
from gaitsam.sim.anthropometry import hip_joint_centre
from gaitsam.sim.motion import (
    MotionError,
    TreadmillGait,
    VariabilityConfig,
    find_motion_file,
    load_template,
    read_cycle_table,
    retilt_pelvis,
)
from gaitsam.sim.simulate import place_on_treadmill

KNEE_R = COORDINATE_INDEX["knee_angle_r"]
HIP_R = COORDINATE_INDEX["hip_flexion_r"]
HIP_L = COORDINATE_INDEX["hip_flexion_l"]


def test_gait2392_template_reproduces_the_recorded_ranges():
    from gaitsam.io.opensim import read_coordinates

    template = load_template("gait2392")
    assert 1.0 < template.stride_time < 1.4
    _, q, _ = read_coordinates(find_motion_file("opensim_gait2392_subject01_walk1_ik.mot"))
    phi = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    cycle = template.evaluate(phi)
    for i in (HIP_R, KNEE_R, HIP_L, COORDINATE_INDEX["knee_angle_l"]):
        assert np.ptp(cycle[:, i]) * RAD2DEG == pytest.approx(np.ptp(q[:, i]) * RAD2DEG, abs=6.0)


def test_fukuchi_columns_map_to_our_coordinates_with_the_clinical_signs():
    template = load_template("fukuchi")
    _, cols = read_cycle_table(find_motion_file("WBDS01walkT05ang.txt"))
    phi = 2 * np.pi * np.arange(100) / 100
    cycle = template.evaluate(phi) * RAD2DEG
    # Right side against the right cycle; knee flexion is negative in OpenSim.
    np.testing.assert_allclose(cycle[:, HIP_R], cols["RHipAngleZ"][:100], atol=1.0)
    np.testing.assert_allclose(-cycle[:, KNEE_R], cols["RKneeAngleZ"][:100], atol=1.5)
    np.testing.assert_allclose(-cycle[:, COORDINATE_INDEX["pelvis_tilt"]], cols["RPelvisAngleZ"][:100], atol=1.0)
    # Left side: its own columns, half a cycle later.
    shifted = np.roll(cycle[:, HIP_L], -50)
    np.testing.assert_allclose(shifted, cols["LHipAngleZ"][:100], atol=1.0)
    assert "RKneeAngleX" in template.unmapped and "LFootAngleZ" in template.unmapped
    assert {"pelvis_tx", "pelvis_ty", "pelvis_tz"} <= set(template.filled)


@pytest.mark.parametrize("source", ["gait2392", "fukuchi"])
def test_left_leg_is_its_own_data_not_a_mirrored_copy(source):
    template = load_template(source)
    phi = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    right = template.evaluate(phi)[:, 6:12]
    left_half_cycle_later = template.evaluate(phi + np.pi)[:, 12:18]
    rms = np.sqrt(np.mean((right - left_half_cycle_later) ** 2, axis=0)) * RAD2DEG
    assert rms.max() > 1.0


@pytest.mark.parametrize("left_phase", [0.45, 0.5, 0.55])
def test_left_heel_strike_sits_at_the_configured_left_phase(left_phase):
    template = place_on_treadmill(load_template("fukuchi", left_phase=left_phase), LowerLimbModel()).template
    model = LowerLimbModel()
    n = 400
    q = template.evaluate(2 * np.pi * np.arange(n) / n)
    sacrum = model.point_positions_batch(q, "sacrum")[:, 0]
    # Zeni et al. 2008: heel strike where the heel is most forward relative to the sacrum.
    k = {s: int(np.argmax(model.point_positions_batch(q, f"heel_{s}")[:, 0] - sacrum)) for s in ("r", "l")}
    assert ((k["l"] - k["r"]) % n) / n == pytest.approx(left_phase, abs=0.01)


def test_pelvis_retilt_keeps_the_hips_and_knees_in_place():
    from gaitsam.io.opensim import read_coordinates

    _, q, _ = read_coordinates(find_motion_file("opensim_gait2392_subject01_walk1_ik.mot"))
    q = q[::10]
    q2 = retilt_pelvis(q, GAIT2392_PELVIS_TO_ISB_TILT_DEG)
    model = LowerLimbModel()
    for point in ("hip_centre_r", "hip_centre_l", "knee_centre_r", "knee_centre_l", "heel_l"):
        moved = model.point_positions_batch(q2, point) - model.point_positions_batch(q, point)
        assert np.abs(moved).max() < 1e-9, point
    # The pelvis itself turned: its X axis tilts 2.45° further forward-down.
    x_old = np.array([model.segment_pose(qk, "pelvis")[:3, 0] for qk in q])
    x_new = np.array([model.segment_pose(qk, "pelvis")[:3, 0] for qk in q2])
    angle = np.arccos(np.clip(np.sum(x_old * x_new, axis=1), -1, 1)) * RAD2DEG
    np.testing.assert_allclose(angle, GAIT2392_PELVIS_TO_ISB_TILT_DEG, atol=1e-6)
    assert np.all(x_new[:, 1] < x_old[:, 1])  # anterior: the front of the pelvis goes down


def test_gait2392_source_is_retilted_by_the_convention_offset_by_default():
    assert load_preset("paper2021").motion.pelvis_tilt_offset_deg == GAIT2392_PELVIS_TO_ISB_TILT_DEG
    plain = load_template("gait2392")
    retilted = load_template("gait2392", pelvis_tilt_offset_deg=GAIT2392_PELVIS_TO_ISB_TILT_DEG)
    tilt, hip = COORDINATE_INDEX["pelvis_tilt"], COORDINATE_INDEX["hip_flexion_r"]
    assert (plain.mean[tilt] - retilted.mean[tilt]) * RAD2DEG == pytest.approx(2.45, abs=0.1)
    assert (retilted.mean[hip] - plain.mean[hip]) * RAD2DEG == pytest.approx(2.45, abs=1e-6)


def test_fukuchi_pelvis_translations_are_pasted_at_right_heel_strike():
    """The Gait2392 translations moved to the table's phase origin: the stance heel then
    moves at nearly constant speed (0.107 m/s spread when pasted 8.5 % of a cycle late)."""
    setup = place_on_treadmill(load_template("fukuchi"), LowerLimbModel())
    assert setup.stance_heel_velocity_std < 0.06
    assert 1.0 < setup.belt_speed < 1.3


@pytest.fixture(scope="module")
def walking():
    # The motion only matters here: one camera, no motion blur, keeps the fixture quick.
    config = load_preset("paper2021")
    config = dataclasses.replace(
        config, cameras=config.cameras[:1], markers=dataclasses.replace(config.markers, exposure_time=0.0)
    )
    sim = Simulator(config, seed=2)
    session = sim.simulate(30.0)
    model = LowerLimbModel(session.truth.subject)
    t, Q = session.truth.t, session.truth.q
    heels = {s: model.point_positions_batch(Q, f"heel_{s}") for s in ("r", "l")}
    toes = {s: model.point_positions_batch(Q, f"toe_{s}") for s in ("r", "l")}
    sacrum = model.point_positions_batch(Q, "sacrum")
    events = detect_gait_events(t, heels, sacrum, toes, progression=forward_axis_vector())
    return sim, session, model, heels, toes, events


def test_stance_heel_moves_backwards_at_belt_speed(walking):
    _, session, _, heels, _, events = walking
    t = session.truth.t
    for side in ("r", "l"):
        v = np.gradient(heels[side][:, 0], t)
        speeds = []
        for hs in events.heel_strikes[side]:
            later = events.toe_offs[side][events.toe_offs[side] > hs]
            if later.size:
                sel = (t > hs + 0.2 * (later[0] - hs)) & (t < hs + 0.8 * (later[0] - hs))
                speeds.append(np.mean(v[sel]))
        assert np.mean(speeds) == pytest.approx(-session.belt_speed, rel=0.06)
    assert 0.8 < session.belt_speed < 1.6


def test_feet_touch_the_floor_and_the_pelvis_stays_on_the_belt(walking):
    _, session, _, heels, toes, _ = walking
    lowest = np.min([np.minimum(h[:, 1], t[:, 1]) for h, t in zip(heels.values(), toes.values())], axis=0)
    per_second = lowest[: lowest.size // 100 * 100].reshape(-1, 100).min(axis=1)
    assert abs(np.median(per_second)) < 0.015
    # Stride-to-stride variability (and, for a cycle table, the pelvis height of the
    # Gait2392 trial under another subject's legs) moves the feet a little off the floor.
    assert abs(lowest.min()) < 0.03
    tx = session.truth.q[:, COORDINATE_INDEX["pelvis_tx"]]
    windows = tx[: tx.size // 3000 * 3000].reshape(-1, 1000).mean(axis=1)
    assert np.abs(windows).max() < 0.06  # no progression: the belt carries the subject
    assert np.std(tx) > 0.005  # the real forward oscillations remain


def test_stride_times_vary_like_a_real_person(walking):
    _, _, _, _, _, events = walking
    for side in ("r", "l"):
        T = np.diff(events.heel_strikes[side])
        assert 0.01 < np.std(T) / np.mean(T) < 0.03


def test_stride_time_cv_matches_the_configuration_over_long_walks():
    template = load_template("gait2392")
    for cv in (0.01, 0.025):
        gait = TreadmillGait(
            template, VariabilityConfig(stride_time_cv=cv, cadence_drift=0.0), np.random.default_rng(1)
        )
        T = np.diff(gait.heel_strike_times(300.0))
        assert np.std(T) / np.mean(T) == pytest.approx(cv, rel=0.3)


def test_amplitude_and_offset_vary_stride_to_stride():
    template = load_template("gait2392")
    gait = TreadmillGait(
        template, VariabilityConfig(stride_time_cv=0.0, cadence_drift=0.0, amplitude_cv=0.05), np.random.default_rng(1)
    )
    strikes = gait.heel_strike_times(40.0)
    q, _, _ = gait.evaluate(np.arange(0, 40.0, 0.01))
    t = np.arange(0, 40.0, 0.01)
    ranges = [np.ptp(q[(t >= a) & (t < b), KNEE_R]) for a, b in itertools.pairwise(strikes)]
    assert 0.02 < np.std(ranges) / np.mean(ranges) < 0.08


def test_a_users_mot_drives_the_simulation(tmp_path):
    base = simulate_session("ideal", duration=4.0, seed=1)
    path = tmp_path / "my_walk_ik.mot"
    write_coordinates(path, base.truth.t, base.truth.q)
    config = load_preset("ideal")
    config = dataclasses.replace(config, motion=dataclasses.replace(config.motion, source=str(path)))
    session = simulate_session(config, duration=3.0, seed=1)
    assert "my_walk_ik.mot" in session.metadata["motion_source"]
    assert session.metadata["stride_time"] == pytest.approx(base.metadata["stride_time"], rel=0.02)


def test_a_users_cycle_table_reports_what_it_could_not_map(tmp_path, caplog):
    _, cols = read_cycle_table(find_motion_file("WBDS01walkT05ang.txt"))
    keep = ["RHipAngleZ", "RKneeAngleZ", "LHipAngleZ", "LKneeAngleZ"]
    lines = ["Time\t" + "\t".join([*keep, "RElbowAngleZ"])]
    for k in range(101):
        lines.append("\t".join([str(k), *(f"{cols[c][k]:.4f}" for c in keep), "0.0"]))
    path = tmp_path / "my_cycle.txt"
    path.write_text("\n".join(lines) + "\n")
    template = load_template(str(path))
    assert template.unmapped == ["RElbowAngleZ"]
    assert "ankle_angle_r" in template.filled and "hip_flexion_r" not in template.filled
    assert "RElbowAngleZ" in caplog.text and "ankle_angle_r" in caplog.text


def test_bad_motion_files_name_the_file_and_line(tmp_path):
    bad = tmp_path / "bad_cycle.txt"
    bad.write_text("Time\tRHipAngleZ\n" + "\n".join(f"{k}\t1.0" for k in range(20)) + "\n21\tx\n")
    with pytest.raises(MotionError, match=r"bad_cycle.txt: line 22"):
        load_template(str(bad))
    with pytest.raises(MotionError, match="not found"):
        load_template(str(tmp_path / "missing.mot"))


@pytest.mark.parametrize(
    ("method", "expected_mm"),
    [("harrington", (-0.24 * 160 - 9.9, -0.30 * 250 - 10.9, 0.33 * 250 + 7.3)), ("bell", (-47.5, -75.0, 90.0))],
)
def test_hip_joint_centre_regressions(method, expected_mm):
    np.testing.assert_allclose(hip_joint_centre(0.25, 0.16, method) * 1000, expected_mm, atol=1e-9)


def test_true_subject_hip_centres_follow_the_configured_regression():
    for method in ("harrington", "bell"):
        config = load_preset("ideal")
        config = dataclasses.replace(config, anthropometry=dataclasses.replace(config.anthropometry, hjc_method=method))
        session = simulate_session(config, duration=0.5, seed=1)
        s = session.truth.sensors
        expected = hip_joint_centre(
            float(s["anthropometry__pelvis_width"]), float(s["anthropometry__pelvis_depth"]), method
        )
        np.testing.assert_allclose(session.truth.subject.hip_centre_r, expected)
        np.testing.assert_allclose(session.truth.subject.hip_centre_l, expected * [1, 1, -1])
        assert session.metadata["hjc_method"] == method
        assert 0.2 < float(s["anthropometry__pelvis_width"]) < 0.3


def test_a_cycle_tables_unmapped_columns_are_logged_once_however_often_it_is_read(caplog):
    import logging

    from gaitsam.sim import motion

    name = "WBDS03walkT02ang.txt"
    motion._WARNED.clear()
    with caplog.at_level(logging.WARNING, logger=motion.logger.name):
        first = motion.load_template(name)
        second = motion.load_template(name)
    notes = [r.getMessage() for r in caplog.records if "columns not mapped" in r.getMessage()]
    assert len(notes) == 1 and name in notes[0]
    np.testing.assert_array_equal(first.coefficients, second.coefficients)
