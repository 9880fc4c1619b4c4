"""`Trajectory`: what every estimator returns.

Timestamps, joint coordinates q (18, gaitsam order, SI), and where the estimator
has them the velocities q̇, accelerations q̈, per-sample covariance of q, and
diagnostics (innovations, NIS, per-unit tracking residuals...).

On disk a trajectory is one ``trajectory.npz`` (arrays, lossless) plus a JSON
side-car for the diagnostics that are not arrays; ``.mot`` export for OpenSim
lives in :mod:`gaitsam.io.opensim`.  The per-sample covariance is stored as its upper
triangle (171 of the 324 numbers; float64 by default, float32 on request), which is
about half the size of the full matrices; files that hold the full matrices
(``q_cov``, as gaitsam wrote them before) still load.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gaitsam.conventions import COORDINATE_NAMES, N_DOF
from gaitsam.io.atomic import atomic_write_bytes
from gaitsam.io.files import regular_file


class TrajectoryError(ValueError):
    """A trajectory whose arrays do not fit together; the message says which."""


_UPPER = np.triu_indices(N_DOF)
"""Row and column of each entry of an 18 × 18 matrix's upper triangle, row by row."""

COVARIANCE_DTYPES = ("float64", "float32")
"""How ``trajectory.npz`` may store the covariance's upper triangle."""


def pack_covariance(q_cov: np.ndarray, dtype: str = "float64") -> np.ndarray:
    """The upper triangles (N, 171) of symmetric covariances (N, 18, 18), row by row.

    The lower triangle is the upper's mirror (the rounding asymmetry of a computed
    covariance, about 1e-16 relative, is not kept); ``float32`` keeps 7 significant
    digits, enough for uncertainty bands, at half the size again.
    """
    if dtype not in COVARIANCE_DTYPES:
        raise ValueError(f"covariance dtype must be one of {COVARIANCE_DTYPES}, got {dtype!r}")
    return np.ascontiguousarray(q_cov[:, _UPPER[0], _UPPER[1]], dtype=dtype)


def unpack_covariance(packed: np.ndarray) -> np.ndarray:
    """Symmetric covariances (N, 18, 18), float64, from their upper triangles (N, 171)."""
    packed = np.asarray(packed)
    if packed.ndim != 2 or packed.shape[1] != _UPPER[0].size:
        raise TrajectoryError(f"q_cov_upper has shape {packed.shape}; expected (N, {_UPPER[0].size})")
    q_cov = np.empty((packed.shape[0], N_DOF, N_DOF))
    q_cov[:, _UPPER[0], _UPPER[1]] = packed
    q_cov[:, _UPPER[1], _UPPER[0]] = packed
    return q_cov


@dataclass
class Trajectory:
    """Estimated joint kinematics of one trial.

    Attributes
    ----------
    t : (N,) array
        Sample times (s), strictly increasing.
    q : (N, 18) array
        Joint coordinates in :data:`gaitsam.conventions.COORDINATE_NAMES` order (rad, m).
    v, a : (N, 18) arrays or None
        Joint velocities and accelerations, when the estimator has them.
    q_cov : (N, 18, 18) array or None
        Marginal covariance of q per sample, when the estimator has it.
    method : str
        Name of the estimator that produced it (``ekf-ca``, ``batch``...).
    diagnostics : dict
        Arrays (per-sample innovations, NIS, residuals...) and scalars (timings,
        iteration counts).  Arrays are stored in the npz, the rest as JSON.
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray | None = None
    a: np.ndarray | None = None
    q_cov: np.ndarray | None = None
    method: str = ""
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        self.q = np.asarray(self.q, dtype=float)
        n = self.t.size
        if self.q.shape != (n, N_DOF):
            raise TrajectoryError(f"q has shape {self.q.shape}; expected ({n}, {N_DOF}) for {n} timestamps")
        for name in ("v", "a"):
            arr = getattr(self, name)
            if arr is not None:
                arr = np.asarray(arr, dtype=float)
                if arr.shape != (n, N_DOF):
                    raise TrajectoryError(f"{name} has shape {arr.shape}; expected ({n}, {N_DOF})")
                setattr(self, name, arr)
        if self.q_cov is not None:
            self.q_cov = np.asarray(self.q_cov, dtype=float)
            if self.q_cov.shape != (n, N_DOF, N_DOF):
                raise TrajectoryError(f"q_cov has shape {self.q_cov.shape}; expected ({n}, {N_DOF}, {N_DOF})")
        if n > 1 and not np.all(np.diff(self.t) > 0):
            raise TrajectoryError("trajectory timestamps must be strictly increasing")

    def __len__(self) -> int:
        return self.t.size

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return COORDINATE_NAMES

    def q_std(self) -> np.ndarray | None:
        """Per-sample standard deviation of each coordinate, (N, 18), or None."""
        if self.q_cov is None:
            return None
        return np.sqrt(np.clip(np.diagonal(self.q_cov, axis1=1, axis2=2), 0.0, None))

    def interpolate(self, t: np.ndarray) -> np.ndarray:
        """q linearly interpolated at times ``t`` (inside the trajectory's span), (M, 18)."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.t, self.q[:, j]) for j in range(N_DOF)], axis=1)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path, *, covariance_dtype: str = "float64") -> Path:
        """Write ``trajectory.npz`` (arrays and JSON diagnostics inside), atomically.

        The covariance is stored as its upper triangle (``q_cov_upper``, in
        ``covariance_dtype``: ``float64`` keeps every value, ``float32`` halves the size).
        """
        path = Path(path)
        arrays: dict[str, np.ndarray] = {"t": self.t, "q": self.q}
        for name in ("v", "a"):
            if getattr(self, name) is not None:
                arrays[name] = getattr(self, name)
        if self.q_cov is not None:
            arrays["q_cov_upper"] = pack_covariance(self.q_cov, covariance_dtype)
        scalars = {}
        for key, value in self.diagnostics.items():
            if isinstance(value, np.ndarray):
                arrays[f"diag__{key}"] = value
            else:
                scalars[key] = value
        meta = {"method": self.method, "coordinates": list(COORDINATE_NAMES), "diagnostics": scalars}
        arrays["meta_json"] = np.frombuffer(json.dumps(meta, default=_json_default).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return atomic_write_bytes(path, buf.getbuffer())  # no copy of a long trial's file

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        path = Path(path)
        try:
            with np.load(regular_file(path, what="trajectory file"), allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except FileNotFoundError:
            raise TrajectoryError(f"{path}: trajectory file not found") from None
        except (OSError, ValueError, EOFError) as e:
            raise TrajectoryError(f"{path}: not a gaitsam trajectory.npz ({e})") from None
        if "t" not in arrays or "q" not in arrays or "meta_json" not in arrays:
            raise TrajectoryError(f"{path}: missing arrays t, q or meta_json; was it written by Trajectory.save?")
        meta = json.loads(arrays.pop("meta_json").tobytes().decode())
        if list(meta.get("coordinates", [])) != list(COORDINATE_NAMES):
            raise TrajectoryError(f"{path}: coordinates {meta.get('coordinates')} differ from gaitsam's order")
        diagnostics = dict(meta.get("diagnostics", {}))
        for key in [k for k in arrays if k.startswith("diag__")]:
            diagnostics[key[len("diag__") :]] = arrays.pop(key)
        q_cov = arrays.get("q_cov")  # the full matrices, as files written before the upper triangle hold them
        if "q_cov_upper" in arrays:
            try:
                q_cov = unpack_covariance(arrays["q_cov_upper"])
            except TrajectoryError as e:
                raise TrajectoryError(f"{path}: {e}") from None
        return cls(
            t=arrays["t"],
            q=arrays["q"],
            v=arrays.get("v"),
            a=arrays.get("a"),
            q_cov=q_cov,
            method=str(meta.get("method", "")),
            diagnostics=diagnostics,
        )


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot store {type(obj).__name__} in trajectory diagnostics")
