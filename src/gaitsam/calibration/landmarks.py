"""Wand-pointed landmarks: tip positions, repeated pointings averaged, their spread reported.

The operator holds the wand's tip on a landmark for about half a second while the cameras
track its marker (:mod:`gaitsam.vision.wand`); each frame gives a tip position
``w_T_wand · tip``.  A pointing is the robust mean of its frames (a frame whose IPPE
alternative pose puts the tip nearer the others is taken with that pose, as a flipped
detection would be).  A landmark pointed several times gets the mean of its pointings and
their spread, the precision of the re-palpation; a spread beyond
:data:`MAX_POINTING_SPREAD_M` means one pointing missed the landmark and is refused.

Pointing averages only what varies between pointings.  Where the examiner systematically
puts the tip relative to the bony landmark does not average out, and no recording can show
it (``docs/calibration.md``).

Pelvis landmarks are pointed one after the other while the subject sways: with the
pointing's time, each is expressed in the sacrum unit's frame at that instant
(Cappozzo et al. 1995's calibrated anatomical system technique), which removes the sway.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.calibration import CalibrationError
from gaitsam.conventions import pose_from_position_quat

WAND_COLUMNS: tuple[str, ...] = (
    "name",
    "pointing",
    "t",
    "frame",
    "camera",
    "px",
    "py",
    "pz",
    "qw",
    "qx",
    "qy",
    "qz",
    "alt_px",
    "alt_py",
    "alt_pz",
    "alt_qw",
    "alt_qx",
    "alt_qy",
    "alt_qz",
)
"""Header of a wand recording (``wand_pivot.csv``, ``landmarks_<k>.csv``): wand marker
poses in R0, one row per (camera, frame); ``name`` and ``pointing`` say which landmark and
which pointing of it (empty and 0 in a pivot recording).  The ``alt_*`` pose (the other
IPPE solution) may be empty."""

MAX_POINTING_SPREAD_M = 0.015
"""Pointings of one landmark farther than this (RMS about their mean) are refused."""
MAX_TIP_SLIP_M = 0.010
"""A tip whose mean position differs by more than this between the two halves of one pointing slipped."""
PELVIS_LANDMARKS = ("mid_psis", "asis_r", "asis_l")


@dataclass
class WandRows:
    """A wand recording: marker poses per (camera, frame) and their labels."""

    name: np.ndarray
    pointing: np.ndarray
    t: np.ndarray
    camera: np.ndarray
    poses: np.ndarray
    alt_poses: np.ndarray  # NaN where absent

    def __len__(self) -> int:
        return int(self.t.size)

    def tips(self, tip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip positions from the main and the alternative poses (NaN without one)."""
        tip = np.asarray(tip, dtype=float)
        main = np.einsum("nij,j->ni", self.poses[:, :3, :3], tip) + self.poses[:, :3, 3]
        alt = np.einsum("nij,j->ni", self.alt_poses[:, :3, :3], tip) + self.alt_poses[:, :3, 3]
        return main, alt


def wand_rows(columns: dict[str, np.ndarray]) -> WandRows:
    """Build :class:`WandRows` from the columns of a wand CSV (strings for name/camera)."""
    p = np.column_stack([columns[c] for c in ("px", "py", "pz")])
    q = np.column_stack([columns[c] for c in ("qw", "qx", "qy", "qz")])
    pa = np.column_stack([columns[c] for c in ("alt_px", "alt_py", "alt_pz")])
    qa = np.column_stack([columns[c] for c in ("alt_qw", "alt_qx", "alt_qy", "alt_qz")])
    has_alt = np.isfinite(pa).all(axis=1) & np.isfinite(qa).all(axis=1)
    alt = np.full((p.shape[0], 4, 4), np.nan)
    if has_alt.any():
        alt[has_alt] = pose_from_position_quat(pa[has_alt], qa[has_alt] / np.linalg.norm(qa[has_alt], axis=1)[:, None])
    return WandRows(
        name=np.asarray(columns["name"], dtype=str),
        pointing=np.asarray(columns["pointing"], dtype=int),
        t=np.asarray(columns["t"], dtype=float),
        camera=np.asarray(columns["camera"], dtype=str),
        poses=pose_from_position_quat(p, q / np.linalg.norm(q, axis=1)[:, None]),
        alt_poses=alt,
    )


@dataclass
class Pointing:
    """One pointing of one landmark: its position (R0), time and within-hold jitter."""

    name: str
    index: int
    t: float
    position: np.ndarray
    frames: int
    jitter_m: float


def _consistent_tips(main: np.ndarray, alt: np.ndarray, radius: float = 0.015) -> np.ndarray:
    """Each frame's tip from whichever IPPE pose agrees with the others.

    A flipped pose mirrors the marker about its camera's viewing ray, so flipped tips
    scatter (differently in each camera) while the true ones gather: the centre is the
    candidate (main or alternative, of any frame) with the most candidates within
    ``radius`` (main ones counting double), and each frame keeps its candidate nearer to
    it.  Seen by one camera only, with a flip in most frames, the wrong cluster can win:
    repeated pointings then disagree and :func:`average_pointings` refuses them.
    """
    has_alt = np.isfinite(alt).all(axis=1)
    candidates = np.vstack([main, alt[has_alt]])
    # The main solution is the better-fitting one and right far more often: it counts double.
    weight = np.r_[np.ones(len(main)), np.full(int(has_alt.sum()), 0.5)]
    d = np.linalg.norm(candidates[:, None, :] - candidates[None, :, :], axis=2)
    centre = candidates[int(np.argmax((d < radius).astype(float) @ weight))]
    d_main = np.linalg.norm(main - centre, axis=1)
    d_alt = np.where(np.isfinite(alt).all(axis=1), np.linalg.norm(alt - centre, axis=1), np.inf)
    return np.where((d_alt < d_main)[:, None], alt, main)


def pointings_from_wand(rows: WandRows, tip: np.ndarray, *, source: str = "wand recording") -> list[Pointing]:
    """Each labelled pointing's tip position: the mean of its consistent frames, flipped
    detections taken with their other pose (:func:`_consistent_tips`)."""
    main, alt = rows.tips(tip)
    out = []
    labelled = rows.name != ""
    keys = sorted({(str(n), int(i)) for n, i in zip(rows.name[labelled], rows.pointing[labelled])})
    for name, i in keys:
        sel = np.flatnonzero((rows.name == name) & (rows.pointing == i))
        chosen = _consistent_tips(main[sel], alt[sel])
        centre = np.median(chosen, axis=0)
        dist = np.linalg.norm(chosen - centre, axis=1)
        good = dist <= max(3.0 * np.median(dist), 0.002)
        if good.sum() < 3:
            raise CalibrationError(
                f"{source}: pointing {i} of {name} has only {int(good.sum())} consistent wand frames; "
                "hold the tip on the landmark for half a second with the wand's marker in view"
            )
        # A slip moves the tip for good: compare the two halves of the hold (per-frame
        # noise, several millimetres for a wand marker at 2 m, averages out in each half).
        t_good = rows.t[sel][good]
        early = t_good <= np.median(t_good)
        slip = float(np.linalg.norm(chosen[good][early].mean(axis=0) - chosen[good][~early].mean(axis=0)))
        if early.all() or slip > MAX_TIP_SLIP_M:
            raise CalibrationError(
                f"{source}: the tip moved by {1000 * slip:.0f} mm during pointing {i} of {name}: it slipped, or the "
                "wand was not held still; point it again"
            )
        out.append(
            Pointing(
                name=name,
                index=i,
                t=float(np.median(rows.t[sel][good])),
                position=chosen[good].mean(axis=0),
                frames=int(good.sum()),
                jitter_m=float(np.sqrt(np.mean(dist[good] ** 2))),
            )
        )
    return out


def average_pointings(
    pointings: list[Pointing], *, pose_at=None, reference_pose: np.ndarray | None = None, source: str = "landmarks"
) -> tuple[dict[str, np.ndarray], dict]:
    """Landmark positions (R0) from pointings, with each landmark's spread.

    ``pose_at(t)``, when given with ``reference_pose``, is the sacrum unit's pose at a time:
    each pelvis landmark is moved with the pelvis from its pointing's instant to
    ``reference_pose`` (the static posture's mean), removing the sway.

    Returns the positions and a report: per landmark the number of pointings, their RMS
    spread about the mean and its standard error (spread / √(n − 1)), in mm.
    """
    groups: dict[str, list[np.ndarray]] = {}
    for p in pointings:
        x = np.asarray(p.position, dtype=float)
        if pose_at is not None and reference_pose is not None and p.name in PELVIS_LANDMARKS:
            S = pose_at(p.t)
            if S is not None:
                x = reference_pose[:3, :3] @ (S[:3, :3].T @ (x - S[:3, 3])) + reference_pose[:3, 3]
        groups.setdefault(p.name, []).append(x)
    positions, report = {}, {}
    for name, xs in groups.items():
        xs = np.asarray(xs)
        mean = xs.mean(axis=0)
        n = xs.shape[0]
        spread = float(np.sqrt(np.mean(np.sum((xs - mean) ** 2, axis=1)))) if n > 1 else None
        if spread is not None and spread > MAX_POINTING_SPREAD_M:
            raise CalibrationError(
                f"{source}: the {n} pointings of {name} spread by {1000 * spread:.0f} mm RMS (more than "
                f"{1000 * MAX_POINTING_SPREAD_M:.0f} mm): one missed the landmark; palpate and point it again"
            )
        positions[name] = mean
        report[name] = {
            "pointings": n,
            "spread_rms_mm": None if spread is None else 1000 * spread,
            "standard_error_mm": None if spread is None else 1000 * spread / np.sqrt(max(n - 1, 1)),
        }
    return positions, report
