"""The checks a session's streams must pass, as messages naming the file, the line and the fix.

Shared by :meth:`gaitsam.session.Session.load` (lines of the files read) and
:meth:`gaitsam.session.Session.validate` (lines of the files a save would write).
Each function appends its problems to a list, so that one load reports them all.
"""

from __future__ import annotations

import numpy as np

from gaitsam.checks import (  # noqa: F401  (the unit thresholds, importable from here as before)
    ACC_IN_G_RANGE,
    ACC_NO_GRAVITY_MAX,
    GYRO_DEG_S_THRESHOLD,
    imu_unit_problems,
    marker_unit_problems,
)
from gaitsam.conventions import MARKER_ROLES, UNIT_NAMES
from gaitsam.io.tables import describe_rows
from gaitsam.streams import ImuStream, MarkerObservations
from gaitsam.subject import Subject

QUATERNION_NORM_TOLERANCE = 1e-3


def check_unit_names(units: list[str], subject: Subject | None, where: str, problems: list[str]) -> None:
    for unit in units:
        if unit not in UNIT_NAMES:
            problems.append(f"{where}: [units] names: unknown unit {unit!r}; gaitsam's units are {list(UNIT_NAMES)}")
        elif subject is not None and unit not in subject.units:
            problems.append(f"{where}: unit {unit!r} has no placement in the subject file; add [units.{unit}] to it")
    if not units:
        problems.append(f"{where}: [units] names is empty; list the units, e.g. {list(UNIT_NAMES)}")


def check_times(file: str, t: np.ndarray, lines: np.ndarray, problems: list[str], what: str = "t") -> None:
    finite = np.isfinite(t)
    if finite.all() and t.size > 1:
        dt = np.diff(t)
        duplicated = np.flatnonzero(dt == 0) + 1
        backwards = np.flatnonzero(dt < 0) + 1
        if duplicated.size:
            problems.append(
                f"{file}: {describe_rows(lines[duplicated])}: duplicated {what} (same as the previous row, "
                f"e.g. {float(t[duplicated[0]])!r}); remove the repeated row"
            )
        if backwards.size:
            problems.append(
                f"{file}: {describe_rows(lines[backwards])}: {what} goes back in time (e.g. {float(t[backwards[0]])!r} "
                f"after {float(t[backwards[0] - 1])!r}); sort the rows by time"
            )


def check_imu(file: str, stream: ImuStream, lines: np.ndarray, problems: list[str]) -> None:
    if len(stream) == 0:
        problems.append(f"{file}: line 2: the stream is empty; give at least two samples or drop the unit")
        return
    for name, values in (("t", stream.t[:, None]), ("acc", stream.acc), ("gyro", stream.gyro)):
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            problems.append(
                f"{file}: {describe_rows(lines[bad])}: {name} is empty, NaN or infinite; "
                "every sample needs t and all six channels — delete or fill the rows"
            )
    check_times(file, stream.t, lines, problems)
    # Units any recording must have (m/s², rad/s, seconds): gaitsam.checks.
    if all(np.isfinite(v).all() for v in (stream.t, stream.acc, stream.gyro)):
        problems.extend(imu_unit_problems(file, stream.t, stream.acc, stream.gyro, lines))


def check_markers(file: str, obs: MarkerObservations, lines: np.ndarray, session, problems: list[str]) -> None:
    """Marker rows against the session's units and subject (``session`` None: any gaitsam unit)."""
    if len(obs) == 0:
        problems.append(
            f"{file}: line 2: no marker observations; a session needs at least one camera frame with a marker"
        )
        return
    units = list(session.imu) if session is not None else list(UNIT_NAMES)
    unknown_unit = np.flatnonzero(~np.isin(obs.unit, units))
    if unknown_unit.size:
        problems.append(
            f"{file}: {describe_rows(lines[unknown_unit])}: unknown unit {str(obs.unit[unknown_unit[0]])!r}; "
            f"the session's units are {units} (session.toml [units] names)"
        )
    unknown_role = np.flatnonzero(~np.isin(obs.role, MARKER_ROLES))
    if unknown_role.size:
        problems.append(
            f"{file}: {describe_rows(lines[unknown_role])}: unknown marker role {str(obs.role[unknown_role[0]])!r}; "
            f"roles are {list(MARKER_ROLES)}"
        )
    no_camera = np.flatnonzero(obs.camera == "")
    if no_camera.size:
        problems.append(f"{file}: {describe_rows(lines[no_camera])}: camera is empty; name the camera")
    if session is not None and session.cameras:
        unknown_camera = np.flatnonzero(~np.isin(obs.camera, list(session.cameras)) & (obs.camera != ""))
        if unknown_camera.size:
            problems.append(
                f"{file}: {describe_rows(lines[unknown_camera])}: camera {str(obs.camera[unknown_camera[0]])!r} is not "
                f"declared in session.toml [cameras] ({list(session.cameras)})"
            )
    if session is not None:
        wrong = np.zeros(len(obs), dtype=bool)
        for unit_name, placement in session.subject.units.items():
            for role, expected in placement.marker_ids.items():
                wrong |= (obs.unit == unit_name) & (obs.role == role) & (obs.marker_id != expected)
        wrong_id = np.flatnonzero(wrong)
        if wrong_id.size:
            i = wrong_id[0]
            problems.append(
                f"{file}: {describe_rows(lines[wrong_id])}: marker_id {obs.marker_id[i]} does not match the "
                f"subject's id for {obs.unit[i]}/{obs.role[i]}; fix the id or the subject's marker_ids"
            )
    for name, values in (("t", obs.t[:, None]), ("position", obs.position), ("quaternion", obs.quaternion)):
        bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
        if bad.size:
            problems.append(
                f"{file}: {describe_rows(lines[bad])}: {name} is empty, NaN or infinite; a row is one seen marker — "
                "delete rows of unseen markers"
            )
    problems.extend(marker_unit_problems(file, obs.t, obs.camera, obs.position))
    norm = np.linalg.norm(obs.quaternion, axis=1)
    bad = np.flatnonzero(np.isfinite(norm) & (np.abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE))
    if bad.size:
        problems.append(
            f"{file}: {describe_rows(lines[bad])}: quaternion (qw, qx, qy, qz) has norm {norm[bad[0]]:.4f}; "
            "give unit quaternions, scalar first"
        )
    if np.isfinite(obs.t).all():
        backwards = np.flatnonzero(np.diff(obs.t) < 0) + 1
        if backwards.size:
            problems.append(
                f"{file}: {describe_rows(lines[backwards])}: t goes back in time (e.g. {float(obs.t[backwards[0]])!r} "
                f"after {float(obs.t[backwards[0] - 1])!r}); sort the rows by t"
            )
        # Per camera: one time per frame, frames and times increasing together, no marker twice.
        for camera in (str(c) for c in np.unique(obs.camera)):
            rows = np.flatnonzero(obs.camera == camera)
            order = rows[np.lexsort((obs.t[rows], obs.frame[rows]))]
            f, t = obs.frame[order], obs.t[order]
            same_frame = f[1:] == f[:-1]
            mixed = order[1:][same_frame & (t[1:] != t[:-1])]
            if mixed.size:
                problems.append(
                    f"{file}: {describe_rows(lines[np.sort(mixed)])}: camera {camera!r}: these rows have another t than "
                    f"the other rows of their frame (e.g. frame {obs.frame[mixed[0]]}); all rows of one frame share "
                    "its time"
                )
            frame_t = t[np.r_[True, ~same_frame]]
            frame_rows = order[np.r_[True, ~same_frame]]
            not_after = frame_rows[1:][np.diff(frame_t) <= 0]
            if not_after.size:
                problems.append(
                    f"{file}: {describe_rows(lines[np.sort(not_after)])}: camera {camera!r} frame "
                    f"{obs.frame[not_after[0]]} is not later than the previous frame; a later frame needs a "
                    "later t (duplicated or swapped frame)"
                )
            key = np.stack([obs.frame[rows], obs.marker_id[rows]], axis=1)
            _, first = np.unique(key, axis=0, return_index=True)
            repeated = np.setdiff1d(np.arange(rows.size), first)
            if repeated.size:
                problems.append(
                    f"{file}: {describe_rows(lines[np.sort(rows[repeated])])}: camera {camera!r} sees marker "
                    f"{obs.marker_id[rows[repeated[0]]]} twice in frame {obs.frame[rows[repeated[0]]]}; keep one row"
                )
