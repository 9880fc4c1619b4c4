"""Marker sets: how a lab's marker labels map onto gaitsam's 18-DoF model.

One small table per marker set (Plug-in-Gait, the Conventional Gait Model, the OpenSim
Gait2392 example set) ships in ``gaitsam/mocap/marker_sets.toml``, whose header documents
the format; a lab adds or replaces sets with a TOML file of the same layout
(:func:`load_marker_sets`).  A set names

- the **landmarks** that scale the model (:data:`LANDMARKS`), each with alternatives;
- the **segment** of every skin marker the same-model reference fits;
- the **unit frames**: where each VIMU sits, as a frame built from the trial's own
  markers, so that the units carry the trial's real soft-tissue artefact.

Labels match without case, separators or a ``Subject:`` prefix (:func:`normalise_label`);
a point is one label or the mean of several written ``"RPSI+LPSI"``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.conventions import SEGMENT_NAMES, UNIT_NAMES

MARKER_SET_FILE = Path(__file__).resolve().with_name("marker_sets.toml")
"""The shipped marker sets (package data)."""

LANDMARKS: tuple[str, ...] = (
    "asis_r",
    "asis_l",
    "mid_psis",
    *(
        f"{name}_{side}"
        for side in ("r", "l")
        for name in (
            "lateral_epicondyle",
            "medial_epicondyle",
            "knee_centre",
            "lateral_malleolus",
            "medial_malleolus",
            "ankle_centre",
            "heel",
            "toe",
        )
    ),
)
"""The landmarks a set may name (canonical names; ``_r`` / ``_l`` per side)."""

PELVIS_LANDMARKS: tuple[str, ...] = ("asis_r", "asis_l", "mid_psis")
"""Landmarks every set must provide: they define the pelvis frame and the hip centres."""


class MarkerSetError(ValueError):
    """A marker-set table or a trial that does not fit one; the message names the file, the set and the fix."""


def normalise_label(label: str) -> str:
    """A marker label without ``Subject:`` prefix, case or separators: ``R.ASIS`` → ``RASIS``."""
    return "".join(c for c in str(label).split(":")[-1].upper() if c.isalnum())


@dataclass(frozen=True)
class UnitFrame:
    """Where a unit sits, as a frame of the trial's markers (one alternative).

    Attributes
    ----------
    origin : str
        The point under the unit's central marker (a label or ``"A+B"``).
    forward : (str, str)
        The frame's forward axis points from the first point to the second.
    up, right : (str, str) or None
        The second axis (exactly one is given), made orthogonal to ``forward``.
    offset : (3,) tuple
        The unit's position in this frame (forward, up, right; m) from ``origin``.
    """

    origin: str
    forward: tuple[str, str]
    up: tuple[str, str] | None = None
    right: tuple[str, str] | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def points(self) -> tuple[str, ...]:
        """Every point the frame needs."""
        second = self.up if self.up is not None else self.right
        return (self.origin, *self.forward, *(second or ()))


@dataclass(frozen=True)
class MarkerSet:
    """One marker set's table (see the module docstring)."""

    name: str
    description: str = ""
    landmarks: dict[str, tuple[str, ...]] = field(default_factory=dict)
    segments: dict[str, tuple[str, ...]] = field(default_factory=dict)
    units: dict[str, tuple[UnitFrame, ...]] = field(default_factory=dict)


# ============================================================================ reading the tables
def _strings(value, where: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or any(not isinstance(v, str) or not v.strip() for v in value):
        raise MarkerSetError(f"{where} must be a label or a non-empty list of labels, got {value!r}")
    return tuple(v.strip() for v in value)


def _pair(value, where: str) -> tuple[str, str]:
    pair = _strings(value, where)
    if len(pair) != 2:
        raise MarkerSetError(f"{where} must be [from, to], two points, got {value!r}")
    return pair  # type: ignore[return-value]


def _unit_frame(d, where: str) -> UnitFrame:
    if not isinstance(d, dict):
        raise MarkerSetError(f"{where} must be a table with origin, forward and up or right")
    unknown = sorted(set(d) - {"origin", "forward", "up", "right", "offset"})
    if unknown:
        raise MarkerSetError(
            f"{where}: unknown key(s) {unknown}; a unit frame has origin, forward, up or right, offset"
        )
    for key in ("origin", "forward"):
        if key not in d:
            raise MarkerSetError(f"{where}: missing {key}")
    if ("up" in d) == ("right" in d):
        raise MarkerSetError(f"{where}: give exactly one of up = [from, to] or right = [from, to]")
    offset = d.get("offset", [0.0, 0.0, 0.0])
    if (
        not isinstance(offset, list)
        or len(offset) != 3
        or any(isinstance(v, bool) or not isinstance(v, int | float) for v in offset)
    ):
        raise MarkerSetError(f"{where}: offset must be [forward, up, right] in metres, got {offset!r}")
    if max(abs(float(v)) for v in offset) > 0.5:
        raise MarkerSetError(f"{where}: offset {offset} is more than 0.5 m: give metres, not millimetres")
    return UnitFrame(
        origin=_strings(d["origin"], f"{where}.origin")[0],
        forward=_pair(d["forward"], f"{where}.forward"),
        up=_pair(d["up"], f"{where}.up") if "up" in d else None,
        right=_pair(d["right"], f"{where}.right") if "right" in d else None,
        offset=tuple(float(v) for v in offset),  # type: ignore[arg-type]
    )


def _parse_set(name: str, d: dict, source: str, sets: dict[str, dict]) -> MarkerSet:
    where = f"{source}: [{name}]"
    if not isinstance(d, dict):
        raise MarkerSetError(f"{where} must be a table")
    unknown = sorted(set(d) - {"description", "extends", "landmarks", "segments", "units"})
    if unknown:
        raise MarkerSetError(
            f"{where}: unknown key(s) {unknown}; a set has description, extends, landmarks, segments, units"
        )
    merged: dict = {"landmarks": {}, "segments": {}, "units": {}, "description": ""}
    if "extends" in d:
        base_name = d["extends"]
        if base_name not in sets:
            raise MarkerSetError(f"{where}: extends = {base_name!r}, which is not a set defined before it")
        base = sets[base_name]
        merged = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for table in ("landmarks", "segments", "units"):
        part = d.get(table, {})
        if not isinstance(part, dict):
            raise MarkerSetError(f"{where}.{table} must be a table")
        merged[table].update(part)
    merged["description"] = str(d.get("description", merged["description"]))
    sets[name] = merged

    landmarks = {}
    for key, value in merged["landmarks"].items():
        if key not in LANDMARKS:
            raise MarkerSetError(f"{where}.landmarks: unknown landmark {key!r}; landmarks are {list(LANDMARKS)}")
        landmarks[key] = _strings(value, f"{where}.landmarks.{key}")
    missing = [k for k in PELVIS_LANDMARKS if k not in landmarks]
    if missing:
        raise MarkerSetError(f"{where}.landmarks: missing {missing}; every set needs the pelvis landmarks")
    segments = {}
    for key, value in merged["segments"].items():
        if key not in SEGMENT_NAMES:
            raise MarkerSetError(f"{where}.segments: unknown segment {key!r}; segments are {list(SEGMENT_NAMES)}")
        segments[key] = _strings(value, f"{where}.segments.{key}")
    units = {}
    for key, value in merged["units"].items():
        if key not in UNIT_NAMES:
            raise MarkerSetError(f"{where}.units: unknown unit {key!r}; units are {list(UNIT_NAMES)}")
        alternatives = value if isinstance(value, list) else [value]
        units[key] = tuple(_unit_frame(v, f"{where}.units.{key}[{i}]") for i, v in enumerate(alternatives))
    return MarkerSet(name=name, description=merged["description"], landmarks=landmarks, segments=segments, units=units)


def _read_tables(path: Path) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MarkerSetError(f"{path}: marker-set file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise MarkerSetError(f"{path}: not valid TOML ({e})") from None


def load_marker_sets(path: str | Path | None = None) -> dict[str, MarkerSet]:
    """The shipped marker sets, plus (or replaced by) those of a lab's TOML file ``path``."""
    raw: dict[str, dict] = {}
    out: dict[str, MarkerSet] = {}
    for source in [MARKER_SET_FILE] + ([Path(path)] if path is not None else []):
        for name, d in _read_tables(source).items():
            out[name] = _parse_set(name, d, str(source), raw)
    return out


# ============================================================================ resolving labels in a trial
class MarkerLookup:
    """Marker trajectories by normalised label, and points (``"A+B"`` = mean) evaluated on them.

    Parameters
    ----------
    markers : dict of str to (N, 3) array
        A trial's markers; NaN where missing.
    """

    def __init__(self, markers: dict[str, np.ndarray]) -> None:
        self.markers = markers
        self._by_key: dict[str, str] = {}
        for label in markers:
            self._by_key.setdefault(normalise_label(label), label)

    def label(self, name: str) -> str | None:
        """The trial's own label for ``name``, or None."""
        return self._by_key.get(normalise_label(name))

    def labels(self, point: str) -> list[str] | None:
        """The trial labels a point needs, or None if one is absent."""
        out = [self.label(part) for part in point.split("+")]
        return None if any(x is None for x in out) else out  # type: ignore[return-value]

    def has(self, point: str) -> bool:
        return self.labels(point) is not None

    def point(self, point: str) -> np.ndarray:
        """(N, 3) trajectory of a point; NaN where any of its markers is missing."""
        labels = self.labels(point)
        if labels is None:
            raise KeyError(point)
        return np.mean([self.markers[label] for label in labels], axis=0)

    def first(self, alternatives: tuple[str, ...]) -> str | None:
        """The first alternative whose markers are all in the trial."""
        return next((a for a in alternatives if self.has(a)), None)


def landmark_point(marker_set: MarkerSet, lookup: MarkerLookup, landmark: str) -> str | None:
    """The point the trial provides for ``landmark`` (first alternative present), or None."""
    return lookup.first(marker_set.landmarks.get(landmark, ()))


def unit_frame(marker_set: MarkerSet, lookup: MarkerLookup, unit: str) -> UnitFrame | None:
    """The first of the set's frames for ``unit`` whose markers are all in the trial, or None."""
    for frame in marker_set.units.get(unit, ()):
        if all(lookup.has(p) for p in frame.points()):
            return frame
    return None


def segment_markers(marker_set: MarkerSet, lookup: MarkerLookup) -> dict[str, str]:
    """Trial label → segment of every skin marker of the set present in the trial."""
    out: dict[str, str] = {}
    for segment, names in marker_set.segments.items():
        for name in names:
            label = lookup.label(name)
            if label is not None:
                out.setdefault(label, segment)
    return out


def match_problems(marker_set: MarkerSet, lookup: MarkerLookup) -> list[str]:
    """What the trial lacks for this set (empty when it can drive a session)."""
    problems = [
        f"no {name} ({' or '.join(marker_set.landmarks[name])})"
        for name in PELVIS_LANDMARKS
        if landmark_point(marker_set, lookup, name) is None
    ]
    for unit in UNIT_NAMES:
        if unit_frame(marker_set, lookup, unit) is None:
            frames = marker_set.units.get(unit, ())
            options = "; ".join(", ".join(dict.fromkeys(f.points())) for f in frames) or "none defined"
            problems.append(f"no markers for the {unit} unit (needs one of: {options})")
    return problems


def choose_marker_set(
    sets: dict[str, MarkerSet], markers: dict[str, np.ndarray], name: str | None = None, *, source: str = "trial"
) -> MarkerSet:
    """The set ``name``, or the set that fits the trial's labels best.

    A set fits when the trial has its pelvis landmarks and markers for every unit; among
    those, the one with the most landmarks present wins, then the one with the most skin
    markers (a set made for trials *without* some landmark loses to one that has it).
    """
    lookup = MarkerLookup(markers)
    if name is not None:
        if name not in sets:
            raise MarkerSetError(f"unknown marker set {name!r}; sets are {sorted(sets)} (or add one in a TOML file)")
        problems = match_problems(sets[name], lookup)
        if problems:
            raise MarkerSetError(f"{source}: does not fit marker set {name!r}: " + "; ".join(problems))
        return sets[name]
    fitting = [
        (sum(landmark_point(s, lookup, k) is not None for k in s.landmarks), len(segment_markers(s, lookup)), s.name)
        for s in sets.values()
        if not match_problems(s, lookup)
    ]
    if not fitting:
        report = "; ".join(f"{s.name}: {', '.join(match_problems(s, lookup))}" for s in sets.values())
        raise MarkerSetError(
            f"{source}: no marker set fits its labels ({', '.join(sorted(markers))}). {report}. "
            "Add a set for this lab in a marker-set TOML (see gaitsam/mocap/marker_sets.toml)"
        )
    return sets[max(fitting)[2]]
