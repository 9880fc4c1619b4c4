"""`gaitsam gait`, `gaitsam gdi-basis` and `gaitsam gdi` end to end."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from gaitsam.cli import main
from gaitsam.gait.stride_table import read_stride_table, stride_table_csv


@pytest.fixture
def controls_csv(repo_root):
    return repo_root / "data" / "gdi" / "fukuchi2018_controls_gdi9_strides.csv"


def test_gdi_basis_then_gdi(tmp_path, controls_csv, capsys) -> None:
    basis = tmp_path / "basis.json"
    assert main(["gdi-basis", str(controls_csv), "--out", str(basis)]) == 0
    assert json.loads(basis.read_text())["n_features"] == 15
    out = tmp_path / "gdi.csv"
    assert main(["gdi", str(controls_csv), "--basis", str(basis), "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 84 and list(rows[0]) == ["SessionID", "Side", "StrideID", "GDI"]
    gdi = np.array([float(r["GDI"]) for r in rows])
    assert gdi.mean() == pytest.approx(100.0, abs=1e-2) and gdi.std(ddof=1) == pytest.approx(10.0, abs=1e-2)
    loso = tmp_path / "loso.csv"
    assert main(["gdi", str(controls_csv), "--leave-one-subject-out", "--out", str(loso)]) == 0
    assert "mean 100.2" in capsys.readouterr().out


def test_gdi_bad_inputs_exit_2_with_reason(tmp_path, controls_csv, capsys) -> None:
    strides = read_stride_table(controls_csv)[:3]
    del strides[1].variables["knee_flexion"]
    bad = tmp_path / "missing.csv"
    bad.write_text(stride_table_csv(strides))
    out = tmp_path / "out.csv"
    assert main(["gdi", str(bad), "--out", str(out)]) == 2
    assert "missing gait variables ['knee_flexion']" in capsys.readouterr().err
    assert not out.exists()  # nothing half-written
    few = tmp_path / "few.csv"
    few.write_text(stride_table_csv(read_stride_table(controls_csv)[:8]))
    assert main(["gdi-basis", str(few), "--out", str(tmp_path / "b.json")]) == 2
    assert "too few" in capsys.readouterr().err


def test_gait_on_mot(tmp_path, shared_data) -> None:
    out = tmp_path / "gait"
    mot = shared_data / "motion" / "opensim_gait2392_subject01_walk1_ik.mot"
    assert main(["gait", str(mot), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "gdi.csv",
        "gps.json",
        "kinematics.csv",
        "spatiotemporal.json",
        "strides.csv",
    ]
    strides = list(csv.DictReader((out / "strides.csv").open()))
    assert {r["side"] for r in strides} == {"r", "l"} and len(strides) == 4
    # This IK result walks in place (pelvis_tx constant): taken as treadmill walking with the
    # belt speed estimated from the stance heel; adult strides of 1.2–1.35 m.
    summary = json.loads((out / "spatiotemporal.json").read_text())
    assert summary["events"]["overground"] is False
    assert 0.9 < summary["belt_speed_m_per_s"] < 1.2
    assert all(1.2 < float(r["stride_length_m"]) < 1.35 for r in strides)
    gdi = [float(r["GDI"]) for r in csv.DictReader((out / "gdi.csv").open())]
    assert len(gdi) == 4 and all(np.isfinite(gdi))
    kin = read_stride_table(out / "kinematics.csv")
    assert len(kin) == 4 and all(np.ptp(s.variables["knee_flexion"]) > 50 for s in kin)


def test_gait_on_trajectory_npz_matches_mot(tmp_path, shared_data) -> None:
    from gaitsam.io.opensim import read_coordinates
    from gaitsam.trajectory import Trajectory

    t, q, _ = read_coordinates(shared_data / "motion" / "opensim_gait2392_subject01_walk1_ik.mot")
    path = Trajectory(t=t, q=q, method="reference").save(tmp_path / "trajectory.npz")
    assert main(["gait", str(path), "--belt-speed", "1.0", "--out", str(tmp_path / "g")]) == 0
    doc = json.loads((tmp_path / "g" / "spatiotemporal.json").read_text())
    assert doc["belt_speed_m_per_s"] == 1.0


def test_gait_on_c3d_uses_stored_plug_in_gait_angles(tmp_path, shared_data) -> None:
    out = tmp_path / "c3d"
    assert main(["gait", str(shared_data / "c3d" / "c3dorg_gait_pig.c3d"), "--out", str(out)]) == 0
    doc = json.loads((out / "spatiotemporal.json").read_text())
    assert doc["events"]["overground"] is True
    assert doc["sources"]["pelvis"] == "SACR"
    gdi = [float(r["GDI"]) for r in csv.DictReader((out / "gdi.csv").open())]
    assert len(gdi) >= 2 and all(80.0 < g < 110.0 for g in gdi)  # a normal adult from another lab


def test_gait_unknown_input(tmp_path, capsys) -> None:
    bad = tmp_path / "x.txt"
    bad.write_text("nothing")
    assert main(["gait", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "unknown input type" in capsys.readouterr().err


def test_gait_rejects_degrees_in_a_trajectory(tmp_path, capsys) -> None:
    from gaitsam.trajectory import Trajectory

    t = np.arange(0.0, 3.0, 0.01)
    q = np.zeros((t.size, 18))
    q[:, 9] = -60.0 * np.sin(2 * np.pi * t) ** 2  # knee in degrees by mistake
    path = Trajectory(t=t, q=q).save(tmp_path / "deg.npz")
    assert main(["gait", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "looks like degrees" in capsys.readouterr().err
