"""Gait Deviation Index (Schwartz & Rozumalski 2008).

A stride of one side is its *gait vector*: the 9 kinematic variables of
:data:`gaitsam.gait.variables.GAIT_VARIABLES` at 51 points (every 2 % of the
cycle), 459 numbers in degrees.  From a matrix of control gait vectors:

1. the singular value decomposition ``G = U S Vᵀ`` gives the *gait features*, the
   first 15 right singular vectors (Schwartz & Rozumalski keep 15, which explain
   ~98 % of the variance; the matrix is not mean-centred, as in the paper);
2. each stride is described by its 15 feature coefficients ``c = V₁₅ᵀ g``;
3. its distance to the controls is ``d = ‖c − c̄‖`` with ``c̄`` the controls' mean;
4. ``GDI = 100 − 10 · (ln d − mean(ln d_controls)) / sd(ln d_controls)``.

So the controls score 100 ± 10 by construction, and every 10 points below 100
is one standard deviation further from the controls.  The paper (Mallat 2021,
Sec. II.E) scores each subject against a basis built from the other subjects
(leave one subject out): :func:`leave_one_subject_out_gdi`.

The default basis (``data/gdi/gdi_basis_fukuchi2018.json``) is built from 84 real
strides of 42 healthy adults walking overground at comfortable speed: Fukuchi,
Fukuchi & Duarte 2018, "A public dataset of overground and treadmill walking
kinematics and kinetics in healthy individuals", PeerJ 6:e4640 (CC BY 4.0).

References
----------
.. [1] M. H. Schwartz, A. Rozumalski, "The Gait Deviation Index: a new
   comprehensive index of gait pathology", Gait & Posture 28:351–357, 2008.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
from threadpoolctl import threadpool_limits

from gaitsam.gait.normalise import GDI_POINTS, resample_cycle
from gaitsam.gait.stride_table import StrideKinematics
from gaitsam.gait.variables import GAIT_VARIABLES, check_degrees
from gaitsam.io.atomic import atomic_write_text
from gaitsam.io.files import InputFileError, read_text
from gaitsam.resources import data_path

N_FEATURES: Final = 15
DEFAULT_BASIS_PATH: Final = data_path("gdi/gdi_basis_fukuchi2018.json", must_exist=False)
"""The shipped basis (``data/gdi``)."""


class GdiError(ValueError):
    """Strides or a basis that cannot give a GDI; the message says which and why."""


def gait_vector(stride: StrideKinematics) -> np.ndarray:
    """The 459-vector (9 variables × 51 points, degrees) of one stride, validated."""
    where = f"stride {stride.session}/{stride.side.upper()}/{stride.stride}"
    check_degrees(stride.variables, where)
    return np.concatenate([resample_cycle(np.asarray(stride.variables[v], float), GDI_POINTS) for v in GAIT_VARIABLES])


def gait_matrix(strides: Sequence[StrideKinematics]) -> np.ndarray:
    """Rows of :func:`gait_vector` for every stride."""
    if len(strides) == 0:
        raise GdiError("no strides given")
    return np.stack([gait_vector(s) for s in strides])


@dataclass
class GdiBasis:
    """Gait features and control statistics (Schwartz & Rozumalski 2008, steps 1–4).

    Attributes
    ----------
    features : (m, 459)
        The first ``m`` right singular vectors of the control gait matrix.
    control_mean : (m,)
        Mean feature coefficients of the controls.
    ln_distance_mean, ln_distance_sd : float
        Mean and SD (ddof 1) of the controls' ln distance to ``control_mean``.
    variance_explained : float
        Fraction of the control matrix's sum of squares the ``m`` features keep.
    n_controls : int
    source : str
        Where the controls came from.
    """

    features: np.ndarray
    control_mean: np.ndarray
    ln_distance_mean: float
    ln_distance_sd: float
    variance_explained: float
    n_controls: int
    source: str = ""

    def ln_distance(self, G: np.ndarray) -> np.ndarray:
        c = np.atleast_2d(G) @ self.features.T
        d = np.linalg.norm(c - self.control_mean, axis=1)
        # A stride exactly at the control mean has d = 0; floor it so the GDI stays finite
        # (and very high) rather than becoming inf.
        floor = 1e-9 * np.exp(self.ln_distance_mean)
        return np.log(np.maximum(d, floor))

    def score(self, strides: Sequence[StrideKinematics]) -> np.ndarray:
        """GDI of each stride."""
        return 100.0 - 10.0 * (self.ln_distance(gait_matrix(strides)) - self.ln_distance_mean) / self.ln_distance_sd

    def to_json(self) -> str:
        return json.dumps(
            {
                "format": "gaitsam GDI basis 1",
                "method": "Schwartz & Rozumalski 2008, Gait & Posture 28:351-357",
                "variables": list(GAIT_VARIABLES),
                "n_points": GDI_POINTS,
                "units": "deg",
                "n_features": int(self.features.shape[0]),
                "n_controls": self.n_controls,
                "variance_explained": self.variance_explained,
                "ln_distance_mean": self.ln_distance_mean,
                "ln_distance_sd": self.ln_distance_sd,
                "control_mean": self.control_mean.tolist(),
                "features": self.features.tolist(),
                "source": self.source,
            },
            indent=1,
        )

    def save(self, path: str | Path) -> Path:
        return atomic_write_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path | None = None) -> GdiBasis:
        """Read a basis written by :meth:`save`; the default is the shipped Fukuchi 2018 basis."""
        path = Path(path) if path is not None else DEFAULT_BASIS_PATH
        if not path.is_file():
            raise FileNotFoundError(
                f"{path}: no such GDI basis (build one with `gaitsam gdi-basis CONTROLS --out FILE`)"
            )
        try:
            doc = json.loads(read_text(path, what="GDI basis"))
        except (json.JSONDecodeError, InputFileError) as e:
            raise GdiError(f"{path}: not a JSON GDI basis ({e})") from e
        if not isinstance(doc, dict) or doc.get("format") != "gaitsam GDI basis 1":
            raise GdiError(f"{path}: not a gaitsam GDI basis (no field 'format' = 'gaitsam GDI basis 1')")
        if doc.get("variables") != list(GAIT_VARIABLES) or doc.get("n_points") != GDI_POINTS:
            raise GdiError(f"{path}: basis variables/points differ from {list(GAIT_VARIABLES)} at {GDI_POINTS}")
        try:
            features = np.asarray(doc["features"], dtype=float)
            control_mean = np.asarray(doc["control_mean"], dtype=float)
            sd = float(doc["ln_distance_sd"])
        except (KeyError, TypeError, ValueError) as e:
            raise GdiError(f"{path}: malformed GDI basis ({e})") from e
        n_vector = len(GAIT_VARIABLES) * GDI_POINTS
        if features.ndim != 2 or features.shape[1] != n_vector or control_mean.shape != (features.shape[0],):
            raise GdiError(
                f"{path}: features {features.shape} / control_mean {control_mean.shape} do not fit "
                f"(m, {n_vector}) / (m,)"
            )
        if not (np.all(np.isfinite(features)) and np.isfinite(sd) and sd > 0.0):
            raise GdiError(f"{path}: non-finite features or a non-positive ln-distance SD; rebuild the basis")
        return cls(
            features=features,
            control_mean=control_mean,
            ln_distance_mean=float(doc["ln_distance_mean"]),
            ln_distance_sd=sd,
            variance_explained=float(doc["variance_explained"]),
            n_controls=int(doc["n_controls"]),
            source=str(doc.get("source", "")),
        )


def build_gdi_basis(
    controls: Sequence[StrideKinematics], *, n_features: int = N_FEATURES, source: str = ""
) -> GdiBasis:
    """Build the gait features and control statistics from control strides."""
    min_controls = n_features + 5
    if len(controls) < min_controls:
        raise GdiError(
            f"{len(controls)} control strides are too few for {n_features} gait features; "
            f"give at least {min_controls} (Schwartz & Rozumalski used 166 controls)"
        )
    return basis_from_gait_matrix(gait_matrix(controls), n_features=n_features, source=source)


def basis_from_gait_matrix(G: np.ndarray, *, n_features: int = N_FEATURES, source: str = "") -> GdiBasis:
    """:func:`build_gdi_basis` on an already validated control gait matrix (rows = strides)."""
    if G.shape[0] <= n_features:
        raise GdiError(f"{G.shape[0]} control strides are too few for {n_features} gait features")
    # One BLAS thread: on 2 busy cores OpenBLAS's threads made this 82×459 SVD 40× slower.
    with threadpool_limits(1):
        _, s, vt = np.linalg.svd(G, full_matrices=False)
    features = vt[:n_features]
    c = G @ features.T
    control_mean = c.mean(axis=0)
    ln_d = np.log(np.linalg.norm(c - control_mean, axis=1))
    sd = float(ln_d.std(ddof=1))
    if not np.isfinite(sd) or sd <= 0.0:
        raise GdiError("the control strides are identical in feature space; their spread defines the GDI scale")
    return GdiBasis(
        features=features,
        control_mean=control_mean,
        ln_distance_mean=float(ln_d.mean()),
        ln_distance_sd=sd,
        variance_explained=float(np.sum(s[:n_features] ** 2) / np.sum(s**2)),
        n_controls=int(G.shape[0]),
        source=source,
    )


def gait_deviation_index(strides: Sequence[StrideKinematics], basis: GdiBasis | None = None) -> np.ndarray:
    """GDI of each stride against ``basis`` (default: the shipped Fukuchi 2018 basis)."""
    basis = basis if basis is not None else GdiBasis.load()
    return basis.score(strides)


def leave_one_subject_out_gdi(
    strides: Sequence[StrideKinematics],
    subjects: Sequence[str] | None = None,
    *,
    n_features: int = N_FEATURES,
) -> np.ndarray:
    """GDI of every stride, each subject scored against a basis built from the others.

    This is the protocol of Mallat et al. 2021 (Sec. II.E).  ``subjects`` gives the
    subject of each stride; by default the stride's session.
    """
    subjects = list(subjects) if subjects is not None else [s.session for s in strides]
    if len(subjects) != len(strides):
        raise GdiError(f"{len(subjects)} subject labels for {len(strides)} strides")
    labels = np.asarray(subjects)
    unique = list(dict.fromkeys(subjects))
    if len(unique) < 2:
        raise GdiError("leave-one-subject-out needs strides from at least 2 subjects")
    G = gait_matrix(strides)  # validated once, reused by every fold
    out = np.empty(len(strides))
    for subject in unique:
        test = labels == subject
        if np.count_nonzero(~test) < n_features + 5:
            raise GdiError(f"leaving out {subject} leaves too few control strides for {n_features} features")
        basis = basis_from_gait_matrix(G[~test], n_features=n_features)
        out[test] = 100.0 - 10.0 * (basis.ln_distance(G[test]) - basis.ln_distance_mean) / basis.ln_distance_sd
    return out
