"""Typed configuration (issue 19, deliverable 2): ``--set`` and TOML values by the field's declared type."""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from gaitsam.cli import main
from gaitsam.config import (
    CommandLineText,
    ConfigError,
    coerce,
    config_to_dict,
    load_config,
    parse_assignments,
    typed_overrides,
)
from gaitsam.estimators import base
from gaitsam.results import RunResults


class Form(enum.Enum):
    JOSEPH = "joseph"
    STANDARD = "standard"


@dataclass
class Solver:
    iterations: int = 10
    tolerance: float = 1e-3
    verbose: bool = False


@dataclass
class Example:
    use_imu: bool = True
    n: int = 3
    sigma: float = 0.5
    name: str = "x"
    path: Path | None = None
    limit_deg: float | None = None
    kernel: Literal["huber", "cauchy"] = "cauchy"
    form: Form = Form.JOSEPH
    weights: list[float] = field(default_factory=lambda: [1.0, 2.0])
    size: tuple[int, int] = (640, 480)
    variances: np.ndarray = field(default_factory=lambda: np.ones(3))
    solver: Solver = field(default_factory=Solver)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.sigma <= 0:
            raise ConfigError(f"sigma must be positive, got {self.sigma!r}")


def text(value: str) -> CommandLineText:
    return CommandLineText(value)


@pytest.mark.parametrize(
    ("word", "expected"),
    [("true", True), ("FALSE", False), ("Yes", True), ("no", False), ("1", True), ("0", False)],
)
def test_bool_text_accepts_the_six_words_in_any_case(word, expected):
    value = coerce(text(word), bool, "use_imu")
    assert value is expected


@pytest.mark.parametrize("word", ["", "y", "on", "off", "2", "truthy", "'false'x"])
def test_bool_text_refuses_anything_else(word):
    with pytest.raises(ConfigError, match=r"--set use_imu=.*expected true or false"):
        coerce(text(word), bool, "use_imu")


@pytest.mark.parametrize("bad", ["1_0", "1.0", "1e3", "ten", "", "0x10"])
def test_int_text_is_decimal_digits_only(bad):
    with pytest.raises(ConfigError, match="expected a whole number"):
        coerce(text(bad), int, "n")
    assert coerce(text("-12"), int, "n") == -12


def test_float_text_and_toml_values():
    assert coerce(text("2.5e-3"), float, "sigma") == 0.0025
    assert coerce(text("inf"), float, "sigma") == float("inf")
    assert coerce(3, float, "sigma") == 3.0 and type(coerce(3, float, "sigma")) is float
    for bad in (text("1_0.5"), text("abc"), True, "0.5"):
        with pytest.raises(ConfigError, match="expected a number"):
            coerce(bad, float, "sigma")


def test_toml_values_are_checked_by_type_with_the_fields_name():
    with pytest.raises(ConfigError, match=r"cfg\.toml: use_imu = 'no' \(a string\): expected true or false; write"):
        coerce("no", bool, "use_imu", source="cfg.toml")
    with pytest.raises(ConfigError, match=r"belt_speed = True \(true/false\): expected a number"):
        coerce(True, float, "belt_speed", source="s.toml")
    with pytest.raises(ConfigError, match="expected a whole number"):
        coerce(2.0, int, "n")


def test_load_config_types_every_field_from_text(tmp_path):
    overrides = parse_assignments(
        [
            "use_imu=no",
            "n=7",
            "sigma=0.25",
            "name='walk'",
            "path=trials/a.csv",
            "limit_deg=none",
            "kernel=huber",
            "form=standard",
            "weights=[3, 4.5]",
            "size=1280,720",
            "variances=[1,2,3]",
            "solver.iterations=5",
            "solver.verbose=yes",
            "extra.lag=2",
        ]
    )
    cfg = load_config(Example, None, overrides)
    assert cfg.use_imu is False and cfg.n == 7 and cfg.sigma == 0.25 and cfg.name == "walk"
    assert cfg.path == Path("trials/a.csv").absolute() and cfg.limit_deg is None
    assert cfg.kernel == "huber" and cfg.form is Form.STANDARD
    assert cfg.weights == [3.0, 4.5] and cfg.size == (1280, 720)
    np.testing.assert_array_equal(cfg.variances, [1.0, 2.0, 3.0])
    assert cfg.solver == Solver(iterations=5, tolerance=1e-3, verbose=True)
    assert cfg.extra == {"lag": 2}


def test_load_config_from_toml_with_sections_and_overrides_on_top(tmp_path):
    path = tmp_path / "cfg.toml"
    path.write_text('sigma = 1\npath = "data/x.csv"\n[solver]\niterations = 20\ntolerance = 1e-6\n')
    cfg = load_config(Example, path, parse_assignments(["solver.iterations=3"]))
    assert cfg.sigma == 1.0 and type(cfg.sigma) is float
    assert cfg.path == tmp_path / "data" / "x.csv"  # relative to the TOML file
    assert cfg.solver.iterations == 3 and cfg.solver.tolerance == 1e-6


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ('use_imu = "no"', r"use_imu = 'no' \(a string\): expected true or false"),
        ("n = 2.5", r"n = 2.5 \(float\): expected a whole number"),
        ("kernel = 'gauss'", r"kernel = 'gauss'.*expected one of 'huber', 'cauchy'"),
        ("solver = 5", r"solver = 5 .*expected a \[Solver\] table"),
        ("[solver]\niteration = 3", r"unknown field\(s\) solver.iteration \(did you mean solver.iterations\?\)"),
        ("sigma = -1.0", r"cfg\.toml: sigma must be positive"),
        ("size = [1, 2, 3]", r"size = \[1, 2, 3\].*give exactly 2 values"),
        ("weights = 'a'", r"weights = 'a'.*expected a list of numbers"),
    ],
)
def test_bad_toml_values_are_refused_naming_the_file_and_field(tmp_path, toml, message):
    path = tmp_path / "cfg.toml"
    path.write_text(toml + "\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_config(Example, path)
    assert str(path) in str(info.value)


def test_unknown_and_repeated_assignments_are_refused():
    with pytest.raises(ConfigError, match=r"unknown field sigm \(did you mean sigma\?\)"):
        load_config(Example, None, parse_assignments(["sigm=1"]))
    with pytest.raises(ConfigError, match="given twice"):
        parse_assignments(["n=1", "n=2"])
    with pytest.raises(ConfigError, match="expected FIELD=VALUE"):
        parse_assignments(["n"])
    with pytest.raises(ConfigError, match=r"--set solver=3: .*set its fields as solver.FIELD=VALUE"):
        load_config(Example, None, parse_assignments(["solver=3"]))


def test_typed_overrides_are_plain_typed_values_that_load_back():
    typed = typed_overrides(Example, parse_assignments(["use_imu=0", "variances=[1, 2]", "solver.verbose=true"]))
    assert typed == {"use_imu": False, "variances": [1.0, 2.0], "solver": {"verbose": True}}
    assert load_config(Example, None, typed).solver.verbose is True
    assert config_to_dict(load_config(Example, None, typed))["form"] == "joseph"


def test_estimator_base_reexports_the_loader():
    assert base.load_config is load_config and base.ConfigError is ConfigError


@pytest.mark.parametrize(
    ("method", "item", "field_name", "value"),
    [
        ("batch", "camera.refine=false", "camera.refine", False),
        ("batch", "imu.enabled=no", "imu.enabled", False),
        ("ekf-ca", "apply_clock_offset=0", "apply_clock_offset", False),
        ("ekf-fs", "n_harmonics=6", "n_harmonics", 6),
    ],
)
def test_registry_configs_take_typed_overrides(method, item, field_name, value):
    from gaitsam.estimators.registry import make_estimator, method_overrides

    typed = method_overrides(method, parse_assignments([item]))
    section, _, name = field_name.rpartition(".")
    leaf = typed[section][name] if section else typed[field_name]
    assert leaf == value and type(leaf) is type(value)
    config = make_estimator(method, None, typed).config
    assert getattr(getattr(config, section) if section else config, name) == value


@pytest.fixture(scope="module")
def two_camera_session(tmp_path_factory) -> Path:
    from gaitsam.sim.simulate import simulate_session

    folder = tmp_path_factory.mktemp("config") / "sim"
    simulate_session("paper2021", duration=2.0, seed=5, name="sim").save(folder)
    return folder


def test_set_camera_refine_false_changes_the_run(two_camera_session, tmp_path):
    """The README's own spelling: before, it was the truthy string 'false' and the run was the default's."""
    runs = {}
    for label, extra in (("on", []), ("off", ["--set", "camera.refine=false"])):
        out = tmp_path / label
        argv = ["run", str(two_camera_session), "--method", "batch", "--out", str(out), "-q", "--no-gait"]
        assert main([*argv, "--set", "batch.compute_covariance=no", *extra]) == 0
        runs[label] = RunResults.load(out)
    on, off = runs["on"], runs["off"]
    assert on.diagnostics["camera_extrinsics"]["applied"] is True
    assert off.diagnostics["camera_extrinsics"] == {"applied": False, "reason": "[camera] refine = false"}
    assert np.abs(on.trajectory.q - off.trajectory.q).max() > 1e-4
    assert off.provenance["overrides"] == {"batch": {"compute_covariance": False}, "camera": {"refine": False}}
    assert off.provenance["config"]["camera"]["refine"] is False
    assert on.manifest["input_key"] != off.manifest["input_key"]


def test_study_overrides_are_typed_when_the_study_is_read(tmp_path, two_camera_session):
    from gaitsam.study import StudyError, load_study

    study = tmp_path / "study.toml"
    body = f'sessions = ["{two_camera_session}"]\n[study]\noutput = "out"\n[[methods]]\nname = "batch"\n'
    study.write_text(body + 'overrides = { imu.enabled = "no" }\n')
    with pytest.raises(StudyError, match=r"study\.toml.*imu\.enabled = 'no' \(a string\): expected true or false"):
        load_study(study)
    study.write_text(body + "overrides = { batch.workers = 1.0 }\n")
    with pytest.raises(StudyError, match=r"batch\.workers = 1\.0 .*expected a whole number"):
        load_study(study)
    study.write_text(body + "overrides = { mean_angle.sigma_deg = 12 }\n")
    spec = load_study(study)
    assert spec.methods[0].overrides == {"mean_angle": {"sigma_deg": 12.0}}


def test_a_value_check_names_the_override_that_broke_it_not_the_file(tmp_path):
    from gaitsam.estimators.config import SmootherConfig

    path = tmp_path / "mine.toml"
    path.write_text("[marker]\nrotation_sigma_deg = 3.0\n")
    with pytest.raises(ConfigError) as e:
        load_config(SmootherConfig, path, {"marker.kernel": "hubber"})
    assert str(e.value).startswith("overrides: marker.kernel must be one of"), e.value
    assert str(e.value).endswith(f"(over {path})")
    with pytest.raises(ConfigError, match=r"^--set: marker\.rotation_sigma_deg must be positive"):
        load_config(SmootherConfig, path, {"marker.rotation_sigma_deg": CommandLineText("-3")})
    # The file's own mistake stays the file's, whatever the overrides.
    path.write_text("[marker]\nrotation_sigma_deg = -3.0\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: marker\.rotation_sigma_deg must be positive"):
        load_config(SmootherConfig, path, {"marker.kernel": "huber"})
