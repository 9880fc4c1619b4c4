"""The session CSV reader reads a table block by block: the same table, the same problems,
whatever the block boundaries (issue 19: a long session's markers.csv costs the memory of
its numbers, not of its text)."""

from __future__ import annotations

import numpy as np
import pytest

from gaitsam.io import tables
from gaitsam.io.files import InputFileError
from gaitsam.io.tables import read_csv


def _read_both(path, number_columns):
    """The table read as text and with ``number_columns`` read as numbers."""
    return read_csv(path), read_csv(path, number_columns=number_columns)


@pytest.fixture(params=[(1 << 20, 4096), (7, 3), (64, 1)], ids=["default", "tiny-blocks", "one-row-blocks"])
def blocks(request, monkeypatch):
    block_bytes, rows = request.param
    monkeypatch.setattr(tables, "READ_BLOCK_BYTES", block_bytes)
    monkeypatch.setattr(tables, "ROWS_PER_BLOCK", rows)


def test_numbers_and_problems_identical_to_text_reading(tmp_path, blocks):
    rng = np.random.default_rng(3)
    x = rng.normal(size=40) * 10.0 ** rng.integers(-8, 8, size=40)
    rows = [f"{float(v)!r},{'cam' + str(i % 2)},{i}" for i, v in enumerate(x)]
    rows[17] = "oops,cam1,17"  # not a number: line 19 of the file
    rows[30] = ",cam0,30"  # empty: NaN, a problem only where required
    path = tmp_path / "t.csv"
    path.write_bytes(("\ufeffv,camera,frame\r\n" + "\r\n".join(rows) + "\r\n\r\n\n").encode())
    as_text, as_numbers = _read_both(path, ("v", "frame"))
    assert as_numbers.header == as_text.header == ["v", "camera", "frame"]
    np.testing.assert_array_equal(as_numbers.lines, np.arange(2, 42))
    np.testing.assert_array_equal(as_text.lines, as_numbers.lines)
    assert as_text.problems == as_numbers.problems == []  # blank lines at the end are no problem
    for required in (False, True):
        p_text, p_numbers = [], []
        a = as_text.float_column("v", required=required, problems=p_text)
        b = as_numbers.float_column("v", required=required, problems=p_numbers)
        np.testing.assert_array_equal(a, b)
        assert p_text == p_numbers
        assert "line 19: column v is not a number (e.g. 'oops')" in p_numbers[0]
    expected = x.copy()
    expected[[17, 30]] = np.nan
    np.testing.assert_array_equal(b, expected)
    np.testing.assert_array_equal(as_numbers.int_column("frame", []), np.arange(40))
    assert list(as_numbers.text_column("camera")) == [f"cam{i % 2}" for i in range(40)]
    assert as_text.rows[0] == [repr(float(x[0])), "cam0", "0"]
    with pytest.raises(ValueError, match="read as numbers"):
        as_numbers.rows  # noqa: B018


def test_layout_problems_name_their_lines(tmp_path, blocks):
    path = tmp_path / "t.csv"
    path.write_text("a,b\n1,2\n\n3\n4,5\n6,7,8\n")
    table = read_csv(path, number_columns=("a", "b"))
    assert table.problems == [
        f"{path}: line 3: blank line inside the table; delete it",
        f"{path}: lines 4, 6: wrong number of fields (the header has 2); every row needs one field per column, "
        "empty fields allowed",
    ]
    np.testing.assert_array_equal(table.float_column("a", required=True, problems=[]), [1.0, 4.0])
    np.testing.assert_array_equal(table.lines, [2, 5])


def test_empty_and_not_utf8_files(tmp_path, blocks):
    path = tmp_path / "t.csv"
    path.write_text("\n  \n")
    assert read_csv(path, number_columns=("a",)).problems == [f"{path}: line 1: the file is empty"]
    path.write_bytes(b"a,b\n1,2\n3,\xff\n")
    with pytest.raises(InputFileError, match=r"line 3: not a UTF-8 text file \(byte 10\)"):
        read_csv(path, number_columns=("a",))
