"""``gaitsam simulate``: a full session on disk, deterministic, with clear errors."""

from __future__ import annotations

import numpy as np

from gaitsam.cli import main
from gaitsam.session import Session
from gaitsam.sim import load_config


def test_simulate_writes_a_session_with_truth(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--preset", "paper2021", "--duration", "2", "--seed", "3", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    session = Session.load(out)
    assert session.truth is not None and session.truth.subject is not None
    assert session.truth.q.shape == (200, 18)
    assert session.belt_speed > 0.5
    assert session.metadata["preset"] == "paper2021" and session.metadata["seed"] == 3
    # Same seed, same files.
    again = tmp_path / "again"
    assert main(["simulate", "--preset", "paper2021", "--duration", "2", "--seed", "3", "--out", str(again)]) == 0
    for name in ("markers.csv", "imu_sacrum.csv", "subject.toml", "truth/coordinates.mot", "truth/subject.toml"):
        assert (out / name).read_bytes() == (again / name).read_bytes(), name
    np.testing.assert_array_equal(Session.load(again).truth.sensors["v"], session.truth.sensors["v"])


def test_printed_preset_is_a_valid_editable_preset(tmp_path, capsys):
    assert main(["simulate", "--print-preset", "hard"]) == 0
    path = tmp_path / "mine.toml"
    path.write_text(capsys.readouterr().out.replace('name = "hard"', 'name = "mine"'))
    config = load_config(path)
    assert config.name == "mine" and config.markers.max_view_angle_deg == 42.0
    out = tmp_path / "mine_session"
    assert main(["simulate", "--preset", str(path), "--duration", "1", "--motion", "fukuchi", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "not mapped to the 18-DoF model" in text and "RKneeAngleX" in text
    assert Session.load(out).metadata["motion_source"] == "WBDS01walkT05ang.txt"


def test_user_errors_are_clear(tmp_path, capsys):
    assert main(["simulate", "--preset", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "presets are ideal, paper2021, hard" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[markers]\ncorner_noise = 0.2\n')
    assert main(["simulate", "--preset", str(bad), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "markers.corner_noise" in err and "corner_noise_px" in err
    bad.write_text('name = "bad"\n[markers]\nmiss_probability = 1.5\n')
    assert main(["simulate", "--preset", str(bad), "--out", str(tmp_path / "x")]) == 2
    assert "markers.miss_probability" in capsys.readouterr().err
    assert main(["simulate", "--motion", str(tmp_path / "none.mot"), "--out", str(tmp_path / "x")]) == 2
    assert "none.mot" in capsys.readouterr().err
    assert main(["simulate", "--duration", "0", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


def test_a_saved_session_carries_the_configuration_that_rebuilds_it(tmp_path):
    from gaitsam.sim import SimConfig, simulate_session

    out = tmp_path / "sim"
    assert main(["simulate", "--preset", "hard", "--duration", "1", "--seed", "7", "--out", str(out)]) == 0
    saved = Session.load(out)
    config = SimConfig.from_dict(saved.metadata["sim_config"], "session.toml [session.sim_config]")
    again = simulate_session(config, duration=1.0, seed=saved.metadata["seed"])
    np.testing.assert_array_equal(again.markers.position, saved.markers.position)
    np.testing.assert_array_equal(again.imu["heel_l"].gyro, saved.imu["heel_l"].gyro)
