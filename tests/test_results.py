"""Results folders: contents, known-answer metrics, atomicity, manifest and input keys.

The sessions here are small analytic gait-like trials built with the model (true
IMU signals and marker poses from FK of a known q(t)), and the estimator is an
explicit test double, ``truth-offset``, that returns the truth plus a known
per-session offset, so every metric in the results has an exact expected value.
Real estimators run in the demo and study tests.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from gaitsam.conventions import COORDINATE_INDEX, N_DOF, ROTATION_INDICES, UNIT_NAMES
from gaitsam.estimators import registry
from gaitsam.estimators.base import Estimator
from gaitsam.model import LowerLimbModel
from gaitsam.pipeline import run_session
from gaitsam.results import (
    MANIFEST_FILE,
    ResultsError,
    RunOptions,
    RunResults,
    pair_input_key,
    verify_results,
)
from gaitsam.session import ImuStream, MarkerObservations, Session, SessionTruth
from gaitsam.subject import Subject
from gaitsam.trajectory import Trajectory

STRIDE_HZ = 0.9


def gait_coordinates(t: np.ndarray, phase: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An analytic treadmill gait q(t), q̇(t), q̈(t): sinusoidal hips, knees and ankles."""
    w = 2 * np.pi * STRIDE_HZ
    q = np.zeros((t.size, N_DOF))
    v = np.zeros_like(q)
    a = np.zeros_like(q)

    def put(name, mean, amp, ph):
        j = COORDINATE_INDEX[name]
        arg = w * t + ph + phase
        q[:, j] = mean + amp * np.sin(arg)
        v[:, j] = amp * w * np.cos(arg)
        a[:, j] = -amp * w**2 * np.sin(arg)

    put("pelvis_ty", 0.93, 0.01, 0.0)
    put("pelvis_tilt", 0.0, np.deg2rad(2), 0.0)
    for side, ph in (("r", 0.0), ("l", np.pi)):
        put(f"hip_flexion_{side}", np.deg2rad(10), np.deg2rad(25), ph)
        put(f"knee_angle_{side}", np.deg2rad(-30), np.deg2rad(25), ph - 1.2)
        put(f"ankle_angle_{side}", np.deg2rad(2), np.deg2rad(10), ph + 0.5)
    return q, v, a


def make_session(name: str, *, duration: float = 4.0, phase: float = 0.0) -> Session:
    """A session of ``duration`` s with IMU at 100 Hz and central markers at 60 Hz from FK."""
    subject = Subject()
    model = LowerLimbModel(subject)
    t_imu = np.arange(0.0, duration, 0.01)
    q, v, a = gait_coordinates(t_imu, phase)
    imu = {}
    for unit in UNIT_NAMES:
        meas = [model.imu_measurements(q[k], v[k], a[k], unit) for k in range(t_imu.size)]
        imu[unit] = ImuStream(t_imu, np.array([m[1] for m in meas]), np.array([m[0] for m in meas]))
    t_cam = np.arange(0.0, duration, 1.0 / 60.0)
    q_cam, _, _ = gait_coordinates(t_cam, phase)
    rows = {k: [] for k in ("t", "frame", "unit", "id", "T")}
    for k, tk in enumerate(t_cam):
        for unit in UNIT_NAMES:
            rows["t"].append(tk)
            rows["frame"].append(k)
            rows["unit"].append(unit)
            rows["id"].append(subject.units[unit].marker_ids.get("central", 0))
            rows["T"].append(model.marker_pose(q_cam[k], unit, "central"))
    from gaitsam.conventions import pose_to_position_quat

    p, quat = pose_to_position_quat(np.array(rows["T"]))
    n = len(rows["t"])
    markers = MarkerObservations(
        t=rows["t"],
        frame=rows["frame"],
        camera=["cam0"] * n,
        unit=rows["unit"],
        role=["central"] * n,
        marker_id=rows["id"],
        position=p,
        quaternion=quat,
    )
    return Session(
        imu=imu,
        markers=markers,
        subject=subject,
        truth=SessionTruth(t=t_cam, q=q_cam),
        metadata={"name": name, "phase": phase},
        belt_speed=1.1,
    )


# ---------------------------------------------------------------------- the test double
@dataclass
class OffsetConfig:
    """``offset_deg`` is added to every angle; ``per_session`` adds ``index`` × that much more."""

    offset_deg: float = 1.0
    per_session_deg: float = 0.0
    fail_on: str = ""


class TruthOffset(Estimator):
    """Test double: the analytic motion of :func:`make_session` plus a known angular offset.

    Like every estimator it is given the truth-free input; it knows the answer because
    it knows how the session was made (its ``phase`` is in the metadata).
    """

    runs: list[tuple[str, str]] = []  # noqa: RUF012  (shared on purpose: counts every estimate call)

    def __init__(self, config: OffsetConfig) -> None:
        self.config = config

    def estimate(self, session) -> Trajectory:
        assert not hasattr(session, "truth"), "estimators are given the truth-free input"
        if self.config.fail_on and session.name == self.config.fail_on:
            raise RuntimeError(f"deliberate failure on {session.name}")
        TruthOffset.runs.append((session.name, self.name))
        index = int(session.metadata.get("index", 0))
        t = np.unique(session.markers.t)
        q, _, _ = gait_coordinates(t, float(session.metadata.get("phase", 0.0)))
        q[:, ROTATION_INDICES] += np.deg2rad(self.config.offset_deg + index * self.config.per_session_deg)
        cov = np.tile(np.eye(N_DOF) * np.deg2rad(1.0) ** 2, (q.shape[0], 1, 1))
        return Trajectory(t=t, q=q, q_cov=cov, method=self.name, diagnostics={"iterations": 1})


@pytest.fixture
def offset_method(monkeypatch):
    """Register ``truth-offset`` (this module's double) in the estimator registry for one test."""
    monkeypatch.setitem(
        registry.ESTIMATORS,
        "truth-offset",
        registry.EstimatorEntry(__name__, "TruthOffset", "OffsetConfig", None, "test double"),
    )
    monkeypatch.setattr(TruthOffset, "runs", [])
    sys.modules.setdefault(__name__, sys.modules[__name__])
    return "truth-offset"


@pytest.fixture(scope="module")
def session_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("sessions") / "walk01"
    make_session("walk01", duration=4.0).save(folder)
    return folder


# ---------------------------------------------------------------------- tests
def test_results_folder_has_every_file_and_exact_metrics(session_folder, offset_method, tmp_path):
    out = run_session(session_folder, offset_method, tmp_path / "res", overrides={"offset_deg": 2.0})
    names = {p.name for p in out.iterdir()}
    for required in ("coordinates.mot", "trajectory.npz", "diagnostics.json", "metrics.json", "provenance.json"):
        assert required in names
    assert MANIFEST_FILE in names
    assert verify_results(out) is None

    res = RunResults.load(out)
    errors = res.metrics["joint_errors"]
    # A constant 2° offset on every angle: RMSD exactly 2°, CC 1; translations untouched.
    assert errors["hip_flexion_r"]["rmsd"] == pytest.approx(2.0, abs=1e-9)
    assert errors["hip_flexion_r"]["cc"] == pytest.approx(1.0, abs=1e-9)
    assert errors["pelvis_ty"]["rmsd"] == pytest.approx(0.0, abs=1e-9)
    assert errors["mean_angle_rmsd_deg"] == pytest.approx(2.0, abs=1e-9)
    assert res.trajectory.q_cov is not None and res.trajectory.q_cov.shape[1:] == (N_DOF, N_DOF)

    prov = res.provenance
    assert prov["method"] == offset_method
    assert prov["overrides"] == {"offset_deg": 2.0}
    assert prov["config"]["offset_deg"] == 2.0
    assert prov["packages"]["numpy"] == np.__version__
    assert "imu_sacrum.csv" in prov["inputs"]["files_sha256"]
    assert prov["input_key"] == pair_input_key(session_folder, offset_method, overrides={"offset_deg": 2.0})


def test_gait_outputs_from_fk_of_the_estimate(session_folder, offset_method, tmp_path):
    out = run_session(session_folder, offset_method, tmp_path / "res", overrides={"offset_deg": 0.0})
    res = RunResults.load(out)
    # The analytic gait has a 0.9 Hz stride: heel strikes of one side 1/0.9 s apart.
    hs = np.asarray(res.events["heel_strikes"]["r"])
    assert hs.size >= 2
    assert np.diff(hs) == pytest.approx(np.full(hs.size - 1, 1 / STRIDE_HZ), abs=0.03)
    assert res.strides is not None and len(res.strides) >= 2
    times = [s["stride_time_s"] for s in res.strides]
    assert times == pytest.approx([1 / STRIDE_HZ] * len(times), abs=0.03)
    # The estimate equals the truth, so its strides match the truth's exactly.
    errs = res.metrics["stride_lengths"]
    assert errs["r"]["rmsd_cm"] == pytest.approx(0.0, abs=1e-6)


def test_tampered_or_partial_folder_is_not_complete(session_folder, offset_method, tmp_path):
    out = run_session(session_folder, offset_method, tmp_path / "res")
    (out / "coordinates.mot").write_text("truncated", encoding="utf-8")
    assert "checksum" in verify_results(out)
    with pytest.raises(ResultsError, match=r"coordinates\.mot"):
        RunResults.load(out)
    (out / MANIFEST_FILE).unlink()
    assert "never finished" in verify_results(out)


def test_interrupted_run_leaves_the_previous_folder(session_folder, offset_method, tmp_path, monkeypatch):
    out = run_session(session_folder, offset_method, tmp_path / "res", overrides={"offset_deg": 1.0})
    before = json.loads((out / MANIFEST_FILE).read_text())

    def crash(*args, **kwargs):
        # Ctrl-C after coordinates.mot was written into the new folder, before trajectory.npz.
        raise KeyboardInterrupt

    monkeypatch.setattr(Trajectory, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        run_session(session_folder, offset_method, out, overrides={"offset_deg": 5.0})
    assert json.loads((out / MANIFEST_FILE).read_text()) == before
    assert verify_results(out) is None
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_input_key_changes_with_inputs(session_folder, offset_method, tmp_path):
    k0 = pair_input_key(session_folder, offset_method)
    assert pair_input_key(session_folder, offset_method, overrides={"offset_deg": 3.0}) != k0
    assert pair_input_key(session_folder, offset_method, options=RunOptions(skip_s=0.0)) != k0
    cfg = tmp_path / "c.toml"
    cfg.write_text("offset_deg = 1.0\n")
    k1 = pair_input_key(session_folder, offset_method, config=cfg)
    cfg.write_text("offset_deg = 2.0\n")
    assert pair_input_key(session_folder, offset_method, config=cfg) != k1
    out = run_session(session_folder, offset_method, tmp_path / "res")
    assert verify_results(out, expected_key=k0) is None
    assert "other inputs" in verify_results(out, expected_key=k1)


def test_stride_errors_match_both_heel_strikes():
    from gaitsam.gait.trial import stride_errors

    def stride(a, b, length, side="r"):
        return {"side": side, "heel_strike_s": a, "next_heel_strike_s": b, "stride_length_m": length}

    truth = [stride(1.0, 2.2, 1.30), stride(2.2, 3.4, 1.32), stride(3.4, 4.6, 1.28)]
    estimate = [
        stride(1.05, 2.25, 1.33),  # the first stride, 3 cm long
        stride(2.25, 2.85, 0.65),  # spurious heel strike: half a stride, matches nothing
        stride(3.38, 4.58, 1.27),  # the third stride, 1 cm short
    ]
    errs = stride_errors(estimate, truth)["r"]
    assert (errs["n_estimated"], errs["n_reference"], errs["n_matched"]) == (3, 3, 2)
    assert errs["rmsd_cm"] == pytest.approx(np.sqrt((3.0**2 + 1.0**2) / 2))
    assert errs["nrmsd_percent"] == pytest.approx(errs["rmsd_cm"] / 129.0 * 100.0)
