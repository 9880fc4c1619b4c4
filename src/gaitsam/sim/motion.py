"""True joint motion: real gait cycles turned into continuous treadmill walking.

Two real sources drive the simulator (``data/motion``, or ``../shared/data/motion``):

- the OpenSim Gait2392 inverse-kinematics trial ``subject01_walk1_ik.mot``
  (overground, already in our 18 coordinates, OpenSim signs);
- Fukuchi et al. 2018 (PeerJ 6:e4640) cycle-averaged treadmill angles
  ``WBDSxxwalkTyyang.txt`` (clinical, side-mirrored signs; no pelvis translation).

Each is fitted by a Fourier series in the gait phase φ (φ = 0 at right heel
strike), one series per coordinate: a :class:`GaitCycleTemplate`.  Left and right
legs keep their own curves.  :class:`TreadmillGait` then evaluates

    q_j(t) = m_j + o_j(t) + (1 + s_j(t)) · g_j(φ(t)),
    φ(t) = φ_0 + 2π f_0 ∫ (1 + d(τ) + w(τ)) dτ,

with the template's zero-mean curve ``g_j``, smooth random offset ``o_j`` and
amplitude ``s_j`` variations (stride to stride), a slow cadence drift ``d`` and a
stride-scale cadence variation ``w`` (:mod:`gaitsam.sim.noise`).  q̇ and q̈ follow
by the chain rule, exactly: no finite difference anywhere.

Treadmill: the overground trial's mean forward progression is removed (a linear
fit of ``pelvis_tx``), so the pelvis stays on the belt with its real oscillations;
the belt speed is then derived from the leg kinematics of the simulated subject
(minus the mean horizontal heel velocity while the heel is on the floor), so the
stance foot moves backwards at belt speed.

Mapping of the Fukuchi columns (axes inferred from the values, see the dataset
README and :mod:`gaitsam.conventions`): ``Z`` sagittal, ``X`` frontal, ``Y``
transverse; hip flexion = HipZ, adduction = HipX, internal rotation = HipY, knee
flexion = KneeZ, ankle dorsiflexion = AnkleZ, inversion = AnkleX, pelvic
tilt/obliquity/rotation = RPelvisZ/X/Y (right-side report), converted to OpenSim
signs with ``CLINICAL_SIGN`` and :func:`gaitsam.conventions.clinical_pelvis`.
Knee X/Y (a hinge knee has none), Ankle Y, Foot progression and the left-side
pelvis columns are not mapped; the pelvis translations come from the Gait2392 trial.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gaitsam.conventions import (
    CLINICAL_SIGN,
    COORDINATE_INDEX,
    COORDINATE_NAMES,
    DEG2RAD,
    N_DOF,
    ROTATION_INDICES,
)
from gaitsam.io.opensim import MotFileError, read_coordinates
from gaitsam.model import LowerLimbModel
from gaitsam.resources import data_dirs
from gaitsam.series import fit_series, fourier_basis
from gaitsam.sim.noise import SmoothNoise
from gaitsam.subject import Subject

logger = logging.getLogger(__name__)

GAIT2392_FILE = "opensim_gait2392_subject01_walk1_ik.mot"
FUKUCHI_FOLDER = "fukuchi_treadmill"
DEFAULT_FUKUCHI_FILE = "WBDS01walkT05ang.txt"

MOT_HARMONICS = 8
"""Harmonics fitted to a recorded trial (3 cycles at 60 Hz support about 10)."""
TABLE_HARMONICS = 10
"""Harmonics fitted to a 101-point cycle-averaged table."""


class MotionError(ValueError):
    """A motion file that cannot drive the simulator; the message names the file and the fix."""


def motion_data_dirs() -> list[Path]:
    """Where the motion files are looked for, in order.

    ``$GAITSAM_MOTION_DIR``, the shipped ``data/motion`` (copies with licence and
    provenance; :mod:`gaitsam.resources`) and ``../shared/data/motion`` beside a checkout.
    """
    dirs = []
    if os.environ.get("GAITSAM_MOTION_DIR"):
        dirs.append(Path(os.environ["GAITSAM_MOTION_DIR"]))
    dirs += [root / "motion" for root in data_dirs()]
    dirs.append(data_dirs()[0].parent.parent / "shared" / "data" / "motion")
    return dirs


def find_motion_file(name: str) -> Path:
    """Resolve a motion file name (``opensim_gait2392...mot``, ``fukuchi_treadmill/WBDS...``)."""
    path = Path(name)
    if path.is_file():
        return path
    for d in motion_data_dirs():
        for candidate in (d / name, d / FUKUCHI_FOLDER / name):
            if candidate.is_file():
                return candidate
    searched = ", ".join(str(d) for d in motion_data_dirs())
    raise MotionError(f"motion file {name!r} not found (searched {searched}); give a path to a .mot or a cycle table")


# ============================================================================ Fourier series in phase
@dataclass
class GaitCycleTemplate:
    """One gait cycle of all 18 coordinates as Fourier series in the gait phase.

    Attributes
    ----------
    coefficients : (18, 1 + 2H) array
        ``q_j(φ) = c_j0 + Σ_n c_j,2n-1 cos nφ + c_j,2n sin nφ`` (SI, OpenSim signs,
        gaitsam order).  ``pelvis_tx`` holds the forward oscillation only.
    stride_time : float
        Stride duration of the source (s).
    source : str
        Where the curves come from.
    unmapped : list of str
        What in the source could not be mapped to the model (reported to the user).
    filled : list of str
        Coordinates the source lacks, filled from another source or set to zero.
    """

    coefficients: np.ndarray
    stride_time: float
    source: str
    unmapped: list[str] = field(default_factory=list)
    filled: list[str] = field(default_factory=list)

    @property
    def harmonics(self) -> int:
        return (self.coefficients.shape[1] - 1) // 2

    @property
    def mean(self) -> np.ndarray:
        return self.coefficients[:, 0].copy()

    def evaluate(self, phi: np.ndarray, order: int = 0) -> np.ndarray:
        """``d^order q / dφ^order`` at phases ``phi``, shape ``(N, 18)``."""
        return fourier_basis(np.atleast_1d(phi), self.harmonics, order) @ self.coefficients.T

    def shifted(self, delta: float) -> GaitCycleTemplate:
        """The same cycle with its phase origin moved: ``new(φ) = old(φ + delta)``."""
        c = self.coefficients.copy()
        for n in range(1, self.harmonics + 1):
            a, b = c[:, 2 * n - 1].copy(), c[:, 2 * n].copy()
            # a cos(n(φ+δ)) + b sin(n(φ+δ)) = (a cos nδ + b sin nδ) cos nφ + (b cos nδ − a sin nδ) sin nφ
            c[:, 2 * n - 1] = a * np.cos(n * delta) + b * np.sin(n * delta)
            c[:, 2 * n] = b * np.cos(n * delta) - a * np.sin(n * delta)
        return replace(self, coefficients=c)

    def with_coordinates(self, other: GaitCycleTemplate, names: list[str]) -> GaitCycleTemplate:
        """Copy the curves of ``names`` from ``other`` (harmonics padded or cut)."""
        c = self.coefficients.copy()
        h = min(self.harmonics, other.harmonics)
        for name in names:
            i = COORDINATE_INDEX[name]
            c[i] = 0.0
            c[i, : 1 + 2 * h] = other.coefficients[i, : 1 + 2 * h]
        return replace(self, coefficients=c, filled=sorted(set(self.filled) | set(names)))


# ============================================================================ sources
def retilt_pelvis(q: np.ndarray, anterior_deg: float, hip_mid: np.ndarray | None = None) -> np.ndarray:
    """Tilt the pelvis anteriorly by ``anterior_deg`` keeping the femurs fixed in the world.

    ``w_R_pelvis`` becomes ``w_R_pelvis · Rz(−δ)``; the hip flexions gain δ, exact since
    the hip's first rotation is about the pelvis Z axis (Rz(δ) · Rz(f) = Rz(f + δ)); the
    pelvis origin moves so that the mid-hip point ``hip_mid`` (pelvis frame, m; the
    default subject's, i.e. Gait2392's) stays where it was, hence both hip centres and
    everything below them.

    Parameters
    ----------
    q : (N, 18) array
        Coordinates (gaitsam order, SI, OpenSim signs); not modified.
    anterior_deg : float
        Anterior tilt added (deg), e.g. :data:`GAIT2392_PELVIS_TO_ISB_TILT_DEG`.
    """
    q = np.array(q, dtype=float, copy=True)
    if hip_mid is None:
        hip_mid = Subject().hip_centre("r") * np.array([1.0, 1.0, 0.0])
    d = anterior_deg * DEG2RAD
    angles = [COORDINATE_INDEX[n] for n in ("pelvis_tilt", "pelvis_list", "pelvis_rotation")]
    translations = [COORDINATE_INDEX[n] for n in ("pelvis_tx", "pelvis_ty", "pelvis_tz")]
    # The pelvis joint rotates about Z (tilt), X (list), Y (rotation), in this order.
    R = Rotation.from_euler("ZXY", q[:, angles]).as_matrix()
    R_new = R @ Rotation.from_euler("Z", -d).as_matrix()
    q[:, angles] = Rotation.from_matrix(R_new).as_euler("ZXY")
    q[:, translations] += (R - R_new) @ hip_mid
    q[:, [COORDINATE_INDEX["hip_flexion_r"], COORDINATE_INDEX["hip_flexion_l"]]] += d
    return q


def template_from_mot(
    path: str | Path, *, harmonics: int = MOT_HARMONICS, pelvis_tilt_offset_deg: float = 0.0
) -> GaitCycleTemplate:
    """Fit a cycle template to a recorded trial in our 18 coordinates (OpenSim ``.mot``).

    ``pelvis_tilt_offset_deg`` re-tilts the pelvis anteriorly before the fit
    (:func:`retilt_pelvis`): :data:`~gaitsam.conventions.GAIT2392_PELVIS_TO_ISB_TILT_DEG`
    turns the Gait2392 pelvis into the ISB / Plug-in-Gait one the gait scores expect.

    The stride frequency is the one whose Fourier fit (with a linear trend per
    coordinate, then dropped: the overground progression and slow drifts) leaves the
    least residual in the joint angles.  Phase 0 is the trial's first sample; it is
    moved to right heel strike later, by :func:`right_heel_strike_phase`.
    """
    path = Path(path)
    try:
        t, q, missing = read_coordinates(path)
    except MotFileError as e:
        raise MotionError(str(e)) from None
    if t.size < 30:
        raise MotionError(f"{path}: only {t.size} rows; a trial needs at least one full gait cycle (about 1.2 s)")
    if missing:
        # Joint coordinates the file lacks are zero (a neutral joint); the user is told.
        logger.warning("%s: coordinates not in the file, set to zero: %s", path, ", ".join(missing))
        q = np.where(np.isnan(q), 0.0, q)
    duration = t[-1] - t[0]
    if duration < 1.0:
        raise MotionError(f"{path}: {duration:.2f} s of data; a trial needs at least one full gait cycle")
    if pelvis_tilt_offset_deg:
        q = retilt_pelvis(q, pelvis_tilt_offset_deg)
    tc = t - t[0]
    angles = q[:, ROTATION_INDICES]

    def design(f: float) -> np.ndarray:
        return np.column_stack([fourier_basis(2 * np.pi * f * tc, harmonics), tc])

    f_lo = max(0.5, 1.0 / duration)
    freqs = np.linspace(f_lo, 1.5, 400)
    residuals = []
    for f in freqs:
        B = design(f)
        coef, *_ = np.linalg.lstsq(B, angles, rcond=None)
        residuals.append(np.sum((angles - B @ coef) ** 2))
    f0 = float(freqs[int(np.argmin(residuals))])
    # Refine on a fine grid around the best coarse frequency.
    fine = np.linspace(f0 - 0.01, f0 + 0.01, 201)
    res_fine = []
    for f in fine:
        B = design(f)
        coef, *_ = np.linalg.lstsq(B, angles, rcond=None)
        res_fine.append(np.sum((angles - B @ coef) ** 2))
    f0 = float(fine[int(np.argmin(res_fine))])
    B = design(f0)
    coef, *_ = np.linalg.lstsq(B, q, rcond=None)
    coefficients = coef[:-1].T  # drop the linear trends
    coefficients[COORDINATE_INDEX["pelvis_tx"], 0] = 0.0
    coefficients[COORDINATE_INDEX["pelvis_tz"], 0] = 0.0
    coefficients[COORDINATE_INDEX["pelvis_rotation"], 0] = 0.0
    speed = float(coef[-1, COORDINATE_INDEX["pelvis_tx"]])
    logger.info("%s: stride time %.3f s, overground speed %.2f m/s removed", path, 1.0 / f0, speed)
    retilted = f", pelvis re-tilted {pelvis_tilt_offset_deg:+.2f}° anterior" if pelvis_tilt_offset_deg else ""
    return GaitCycleTemplate(
        coefficients=coefficients,
        stride_time=1.0 / f0,
        source=f"{path.name} (mean forward progression {speed:+.3f} m/s removed{retilted})",
        filled=list(missing),
    )


# Fukuchi column → (our coordinate without side, clinical sign handling).
_FUKUCHI_LEG = {
    "HipAngleZ": "hip_flexion",
    "HipAngleX": "hip_adduction",
    "HipAngleY": "hip_rotation",
    "KneeAngleZ": "knee_angle",
    "AnkleAngleZ": "ankle_angle",
    "AnkleAngleX": "subtalar_angle",
}


def read_cycle_table(path: str | Path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a tab- or space-separated cycle table: a header line, a ``Time`` column in
    percent of the gait cycle (0–100), then one column per angle (degrees)."""
    path = Path(path)
    try:
        lines = [line for line in path.read_text(encoding="utf-8-sig").splitlines() if line.strip()]
    except FileNotFoundError:
        raise MotionError(f"{path}: file not found") from None
    if len(lines) < 12:
        raise MotionError(f"{path}: {len(lines)} lines; a cycle table has a header and at least 11 rows")
    header = lines[0].replace(",", " ").split()
    if not header or header[0].lower() not in ("time", "percent", "cycle"):
        raise MotionError(f"{path}: line 1: the first column must be 'Time' (percent of the gait cycle)")
    rows = []
    for k, line in enumerate(lines[1:], start=2):
        fields = line.replace(",", " ").split()
        if len(fields) != len(header):
            raise MotionError(f"{path}: line {k}: {len(fields)} values for {len(header)} columns")
        try:
            rows.append([float(v) for v in fields])
        except ValueError as e:
            raise MotionError(f"{path}: line {k}: not a number ({e})") from None
    table = np.asarray(rows)
    percent = table[:, 0]
    if np.any(np.diff(percent) <= 0) or percent[0] < -1e-9 or percent[-1] > 100 + 1e-9:
        raise MotionError(f"{path}: column Time must increase within 0–100 (percent of the gait cycle)")
    return percent, {name: table[:, i] for i, name in enumerate(header[1:], start=1)}


def _fit_cycle_curve(percent: np.ndarray, values: np.ndarray, harmonics: int, shift: float = 0.0) -> np.ndarray:
    """Fourier coefficients of one averaged cycle; the small end-to-start mismatch of an
    averaged curve is spread linearly over the cycle so that the curve is periodic."""
    x = percent / 100.0
    if x[-1] > 0.99:
        closing = values[-1] - values[0]
        values = values - closing * (x - x[0]) / (x[-1] - x[0])
        x, values = x[:-1], values[:-1]
    phi = 2.0 * np.pi * (x + shift)
    return fit_series(np.atleast_1d(phi), values[:, None], harmonics)[:, 0]


def template_from_cycle_table(
    path: str | Path,
    *,
    stride_time: float,
    left_phase: float = 0.5,
    translations: GaitCycleTemplate | None = None,
    harmonics: int = TABLE_HARMONICS,
) -> GaitCycleTemplate:
    """Fit a template to a cycle-averaged angle table (Fukuchi layout).

    Right-side columns are against the right cycle (0 % = right heel strike), left
    columns against the left cycle, which starts ``left_phase`` of a cycle later.
    Pelvis translations, absent from such tables, come from ``translations``
    (normally the Gait2392 trial, phase 0 at its right heel strike), else stay zero.
    """
    path = Path(path)
    percent, columns = read_cycle_table(path)
    c = np.zeros((N_DOF, 1 + 2 * harmonics))
    used: set[str] = set()
    found: set[str] = set()
    # A left-cycle fraction x sits at right-cycle phase x + left_phase: left heel strike
    # (x = 0) at left_phase.
    for side, prefix, shift in (("r", "R", 0.0), ("l", "L", left_phase)):
        for col, joint in _FUKUCHI_LEG.items():
            name = f"{prefix}{col}"
            if name not in columns:
                continue
            coord = f"{joint}_{side}"
            # Clinical (side-mirrored) values to OpenSim signs, degrees to radians.
            curve = CLINICAL_SIGN[coord] * columns[name] * DEG2RAD
            c[COORDINATE_INDEX[coord]] = _fit_cycle_curve(percent, curve, harmonics, shift)
            used.add(name)
            found.add(coord)
    pelvis = {"RPelvisAngleZ": "tilt", "RPelvisAngleX": "obliquity", "RPelvisAngleY": "rotation"}
    if all(k in columns for k in pelvis):
        tilt = columns["RPelvisAngleZ"] * DEG2RAD
        obliquity = columns["RPelvisAngleX"] * DEG2RAD
        rotation = columns["RPelvisAngleY"] * DEG2RAD
        # clinical_pelvis(q, "r") = (−tilt_os, −list, rotation): invert it.
        for coord, curve in (
            ("pelvis_tilt", CLINICAL_SIGN["pelvis_tilt"] * tilt),
            ("pelvis_list", -obliquity),
            ("pelvis_rotation", rotation),
        ):
            c[COORDINATE_INDEX[coord]] = _fit_cycle_curve(percent, curve, harmonics)
            found.add(coord)
        used.update(pelvis)
        c[COORDINATE_INDEX["pelvis_rotation"], 0] = 0.0  # walking straight along the belt
    unmapped = sorted(set(columns) - used)
    filled = sorted(set(COORDINATE_NAMES) - found)
    template = GaitCycleTemplate(
        coefficients=c, stride_time=stride_time, source=path.name, unmapped=unmapped, filled=[]
    )
    translations_needed = [n for n in ("pelvis_tx", "pelvis_ty", "pelvis_tz") if n in filled]
    if translations is not None and translations_needed:
        template = template.with_coordinates(translations, translations_needed)
    template.filled = filled
    if unmapped:
        _warn_once(f"{path}: columns not mapped to the 18-DoF model: {', '.join(unmapped)}")
    missing_angles = [n for n in filled if n not in ("pelvis_tx", "pelvis_ty", "pelvis_tz")]
    if missing_angles:
        _warn_once(f"{path}: coordinates absent from the table, held at zero: {', '.join(missing_angles)}")
    return template


_WARNED: set[str] = set()


def _warn_once(message: str) -> None:
    """Log ``message`` the first time in this process: a table is read again for every session made from it."""
    if message not in _WARNED:
        _WARNED.add(message)
        logger.warning("%s", message)


def right_heel_strike_phase(template: GaitCycleTemplate, model) -> float:
    """Phase (rad) of the template's right heel strike, for :meth:`GaitCycleTemplate.shifted`.

    Heel strike is Zeni et al. 2008 (Gait Posture 27:710): the right heel most forward
    relative to the sacrum, on one noise-free cycle through ``model``
    (a :class:`~gaitsam.model.LowerLimbModel`).  ``template.shifted(phase)`` then has
    its phase 0 at right heel strike.
    """
    t, q, _ = nominal_cycle(template)
    heel = model.point_positions_batch(q, "heel_r")
    sacrum = model.point_positions_batch(q, "sacrum")
    k = int(np.argmax(heel[:, 0] - sacrum[:, 0]))
    return float(2 * np.pi * t[k] / template.stride_time)


_TEMPLATE_CACHE: dict[tuple, GaitCycleTemplate] = {}


def _cached_mot_template(path: Path, pelvis_tilt_offset_deg: float = 0.0) -> GaitCycleTemplate:
    """:func:`template_from_mot`, fitted once per file version and tilt (the fit takes ~0.3 s)."""
    path = path.resolve()
    key = (str(path), path.stat().st_mtime_ns, float(pelvis_tilt_offset_deg))
    if key not in _TEMPLATE_CACHE:
        _TEMPLATE_CACHE[key] = template_from_mot(path, pelvis_tilt_offset_deg=pelvis_tilt_offset_deg)
    cached = _TEMPLATE_CACHE[key]
    return replace(
        cached, coefficients=cached.coefficients.copy(), unmapped=list(cached.unmapped), filled=list(cached.filled)
    )


def load_template(
    source: str,
    *,
    stride_time: float | None = None,
    left_phase: float = 0.5,
    pelvis_tilt_offset_deg: float = 0.0,
) -> GaitCycleTemplate:
    """A template from ``"gait2392"``, ``"fukuchi"`` (default file), a Fukuchi file name,
    or a user's ``.mot`` / cycle table path.

    A ``.mot`` gives its own stride time, and its pelvis is re-tilted anteriorly by
    ``pelvis_tilt_offset_deg`` (:func:`retilt_pelvis`; OpenSim Gait2392 coordinates,
    whose pelvis is 2.45° from the ISB one); a cycle table uses ``stride_time``
    (default 1.1 s, typical of comfortable treadmill walking) and clinical pelvis
    angles as they are.
    """
    if source == "gait2392":
        return _cached_mot_template(find_motion_file(GAIT2392_FILE), pelvis_tilt_offset_deg)
    if source == "fukuchi":
        source = DEFAULT_FUKUCHI_FILE
    path = find_motion_file(source)
    if path.suffix.lower() in (".mot", ".sto"):
        return _cached_mot_template(path, pelvis_tilt_offset_deg)
    try:
        translations = _cached_mot_template(find_motion_file(GAIT2392_FILE))
    except MotionError:
        logger.warning("Gait2392 trial not found: pelvis translations held at zero for %s", path)
        translations = None
    else:
        # The table's phase 0 is right heel strike, the trial's is its first sample: align
        # the trial's translations to its own right heel strike before pasting them.
        translations = translations.shifted(right_heel_strike_phase(translations, LowerLimbModel()))
    return template_from_cycle_table(
        path,
        stride_time=1.1 if stride_time is None else stride_time,
        left_phase=left_phase,
        translations=translations,
    )


# ============================================================================ treadmill synthesis
@dataclass
class VariabilityConfig:
    """Stride-to-stride variability of the synthesised walking.

    Attributes
    ----------
    stride_time_cv : float
        Target coefficient of variation of the stride time (real adults: 1–3 %).
    cadence_drift : float
        Standard deviation of the slow relative cadence drift (periods of 20–200 s).
    amplitude_cv : float
        Per-joint relative amplitude variation, stride to stride.
    offset_std_deg : float
        Per-joint offset variation, stride to stride (deg).
    translation_offset_std : float
        Pelvis translation variation, stride to stride (m).
    belt_position_std : float
        Slow drift of the mean pelvis position on the belt, forward and sideways (m).
    heading_std_deg : float
        Slow drift of the walking direction (pelvis rotation, deg).
    """

    stride_time_cv: float = 0.02
    cadence_drift: float = 0.01
    amplitude_cv: float = 0.03
    offset_std_deg: float = 0.7
    translation_offset_std: float = 0.002
    belt_position_std: float = 0.02
    heading_std_deg: float = 1.0


class TreadmillGait:
    """Continuous treadmill walking with analytic q, q̇, q̈.

    Parameters
    ----------
    template : GaitCycleTemplate
        The real cycle (phase 0 at right heel strike).
    variability : VariabilityConfig
    rng : numpy Generator
    stride_time : float, optional
        Mean stride time (s); the template's by default.
    pelvis_height : float
        Mean ``pelvis_ty`` (m), normally set so that the feet touch the floor y = 0.
    start_phase : float
        Gait phase at t = 0 (rad).
    """

    def __init__(
        self,
        template: GaitCycleTemplate,
        variability: VariabilityConfig,
        rng: np.random.Generator,
        *,
        stride_time: float | None = None,
        pelvis_height: float = 0.0,
        start_phase: float = 0.0,
    ) -> None:
        self.template = template
        self.variability = variability
        self.stride_time = float(template.stride_time if stride_time is None else stride_time)
        self.f0 = 1.0 / self.stride_time
        self.start_phase = float(start_phase)
        mean = template.mean
        mean[COORDINATE_INDEX["pelvis_ty"]] = pelvis_height
        self.mean = mean
        self._g = replace(template, coefficients=template.coefficients.copy())
        self._g.coefficients[:, 0] = 0.0
        var = variability
        stride_band = (0.25 * self.f0, 1.0 * self.f0)
        # A stride-scale cadence process of std σ gives a stride-time CV of about 0.55 σ
        # (averaging over one stride removes part of it; measured over 6 × 300 s walks);
        # scale so that the CV hits the target.
        self._cadence_fast = SmoothNoise.sample(rng, var.stride_time_cv / 0.55, band_hz=stride_band)
        self._cadence_slow = SmoothNoise.sample(rng, var.cadence_drift, band_hz=(0.005, 0.05))
        offset_std = np.where(
            np.isin(np.arange(N_DOF), ROTATION_INDICES), var.offset_std_deg * DEG2RAD, var.translation_offset_std
        )
        self._offset = SmoothNoise.sample(rng, offset_std, band_hz=stride_band, channels=N_DOF)
        self._amplitude = SmoothNoise.sample(rng, var.amplitude_cv, band_hz=stride_band, channels=N_DOF)
        slow = np.zeros(N_DOF)
        slow[COORDINATE_INDEX["pelvis_tx"]] = var.belt_position_std
        slow[COORDINATE_INDEX["pelvis_tz"]] = 0.5 * var.belt_position_std
        slow[COORDINATE_INDEX["pelvis_rotation"]] = var.heading_std_deg * DEG2RAD
        self._slow = SmoothNoise.sample(rng, slow, band_hz=(0.01, 0.1), channels=N_DOF)

    def phase(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gait phase φ (unwrapped, rad) and its first two time derivatives."""
        t = np.asarray(t, dtype=float).reshape(-1)
        w = 2.0 * np.pi * self.f0
        integral = t + self._cadence_fast.integral(t)[:, 0] + self._cadence_slow.integral(t)[:, 0]
        rate = 1.0 + self._cadence_fast(t)[:, 0] + self._cadence_slow(t)[:, 0]
        rate_dot = self._cadence_fast(t, 1)[:, 0] + self._cadence_slow(t, 1)[:, 0]
        return self.start_phase + w * integral, w * rate, w * rate_dot

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``q, q̇, q̈`` (each ``(N, 18)``) at times ``t``."""
        t = np.asarray(t, dtype=float).reshape(-1)
        phi, phi_d, phi_dd = self.phase(t)
        g0, g1, g2 = (self._g.evaluate(phi, k) for k in range(3))
        o0, o1, o2 = (self._offset(t, k) + self._slow(t, k) for k in range(3))
        s0, s1, s2 = (self._amplitude(t, k) for k in range(3))
        pd, pdd = phi_d[:, None], phi_dd[:, None]
        q = self.mean + o0 + (1.0 + s0) * g0
        v = o1 + s1 * g0 + (1.0 + s0) * g1 * pd
        a = o2 + s2 * g0 + 2.0 * s1 * g1 * pd + (1.0 + s0) * (g2 * pd**2 + g1 * pdd)
        return q, v, a

    def heel_strike_times(self, t_end: float, t_start: float = 0.0) -> np.ndarray:
        """Times where the phase crosses a multiple of 2π: the template's right heel strike."""
        step = 0.002
        t = np.arange(t_start, t_end, step)
        phi, _, _ = self.phase(t)
        k = np.floor(phi / (2 * np.pi))
        idx = np.flatnonzero(np.diff(k) > 0)
        # Linear interpolation inside a 2 ms step: the phase is smooth, the error is ~1 µs.
        frac = ((k[idx + 1]) * 2 * np.pi - phi[idx]) / (phi[idx + 1] - phi[idx])
        return t[idx] + frac * step


def nominal_cycle(template: GaitCycleTemplate, samples: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One noise-free cycle at the template's stride time: ``t, q, q̇`` with pelvis_ty at its mean."""
    f0 = 1.0 / template.stride_time
    t = np.arange(samples) / samples * template.stride_time
    phi = 2 * np.pi * f0 * t
    q = template.evaluate(phi)
    v = template.evaluate(phi, 1) * 2 * np.pi * f0
    return t, q, v
