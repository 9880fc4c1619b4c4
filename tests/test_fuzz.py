"""The fuzz suite (issue 19, deliverable 7): every reader gives a clear error or a valid result.

A quick run by default (a few cases per reader); 10 000 cases per reader with
``-m slow``; ``scripts/fuzz_readers.py`` runs the same cases out of process and counts
them.  The malformed files of the issue are kept under ``tests/corpus`` and read here
as regression cases (the C3D ones in ``test_io_c3d.py``, the sessions, made from the
sample by ``malformed.py``, in ``test_checks.py``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings

from fuzzing import CORPUS, READERS

QUICK_CASES = {"session_csv": 8, "session_toml": 8}
"""Cases per reader in the default run (the session readers load a session per case: 0.1–0.2 s)."""
QUICK_DEFAULT = 25
SLOW_CASES = 10_000


def fuzz(name: str, cases: int) -> None:
    reader = READERS[name]

    @settings(
        max_examples=cases,
        deadline=None,
        database=None,
        phases=[Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(reader.strategy)
    def one(case):
        outcome = reader.run(case)
        assert outcome.kind in ("ok", "error"), f"{outcome.kind}: {outcome.detail}\ncase: {case!r}"

    one()


@pytest.mark.parametrize("name", sorted(READERS))
def test_fuzz_quick(name):
    fuzz(name, QUICK_CASES.get(name, QUICK_DEFAULT))


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(READERS))
def test_fuzz_ten_thousand_cases(name):
    fuzz(name, SLOW_CASES)


# ---------------------------------------------------------------------------- the corpus
def _read_mot(path: Path):
    from gaitsam.io.opensim import read_coordinates

    return read_coordinates(path)


def _read_trc(path: Path):
    from gaitsam.io.trc import read_trc

    return read_trc(path)


def _read_gdi(path: Path):
    from gaitsam.gait.stride_table import read_stride_table

    return read_stride_table(path)


def _read_config(path: Path):
    from gaitsam.config import load_config
    from gaitsam.estimators.smoother import SmootherConfig

    return load_config(SmootherConfig, path)


def _read_study(path: Path):
    from gaitsam.study import load_study

    return load_study(path)


CORPUS_CASES = {
    "mot/no_endheader.mot": (_read_mot, "no 'endheader' line"),
    "mot/nan_coordinate.mot": (_read_mot, "is nan at time"),
    "mot/short_row.mot": (_read_mot, "7 values for 19 columns"),
    "mot/nrows_mismatch.mot": (_read_mot, "nRows"),
    "trc/numframes_mismatch.trc": (_read_trc, "NumFrames = 50 but the file has 5 rows"),
    "gdi/short_row.csv": (_read_gdi, "row 3: 7 fields but the header has"),
    "gdi/nan_point.csv": (_read_gdi, "GCpc_100 is nan"),
    "config/use_imu_no.toml": (_read_config, "imu.enabled = 'no' (a string): expected true or false"),
    "config/refine_false_string.toml": (_read_config, "camera.refine = 'false' (a string)"),
    "config/online_scalar.toml": (_read_config, "online = 5 (int): expected a [OnlineConfig] table"),
    "config/unknown_field.toml": (_read_config, "did you mean mean_angle.sigma_deg?"),
    "config/renamed_flat_field.toml": (_read_config, "renamed mean_angle.enabled: write [mean_angle] enabled"),
    "config/float_for_int.toml": (_read_config, "batch.max_iterations = 30.0 (float): expected a whole number"),
    "study/output_root.toml": (_read_study, "output = '/' is the root folder"),
    "study/methods_scalar.toml": (_read_study, "no methods"),
    "study/override_bool_string.toml": (_read_study, "imu.enabled = 'no' (a string)"),
    "study/sweep_scalar.toml": (_read_study, "[sweep] must be a table"),
    "study/nul_in_path.toml": (_read_study, "sessions[0] holds a NUL character"),
}


@pytest.mark.parametrize("name", sorted(CORPUS_CASES))
def test_the_corpus_of_malformed_files_gives_clear_errors(name):
    read, phrase = CORPUS_CASES[name]
    path = CORPUS / name
    with pytest.raises(ValueError) as info:
        read(path)
    message = str(info.value)
    assert type(info.value).__module__.startswith("gaitsam"), type(info.value)
    assert str(path) in message and phrase in message, message


def test_every_corpus_file_is_a_regression_case():
    listed = set(CORPUS_CASES) | {f"c3d/{p.name}" for p in (CORPUS / "c3d").glob("*.c3d")}
    on_disk = {p.relative_to(CORPUS).as_posix() for p in CORPUS.rglob("*") if p.is_file() and p.name != "README.md"}
    assert on_disk == listed
