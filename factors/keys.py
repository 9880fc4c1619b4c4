"""The key scheme of gaitsam's factor graph: one place that names every variable.

Variables live at *nodes* ``k = 0, 1, ...`` (camera capture times, or a user grid)
and at *coefficient nodes* ``j`` (the slowly varying Fourier series).  Keys are
:func:`gtsam.symbol` values so that printed graphs stay readable:

=============================  ===========  ==========================  ==============
variable                       key          GTSAM type                  dimension
=============================  ===========  ==========================  ==============
joint coordinates q_k          ``q<k>``     Vector                      18
joint velocities q̇_k           ``v<k>``     Vector                      18
unit u's IMU pose w_T_imu      ``x<uN+k>``  Pose3                       6
unit u's IMU world velocity    ``w<uN+k>``  Vector (3), NavState part   3
unit u's IMU bias              ``b<uN+j>``  imuBias.ConstantBias        6
unit u's side marker v_T_m     ``m<…+j>``   Pose3 (bracelet transform)  6
camera c's pose w_T_camera     ``e<cN+j>``  Pose3                       6
gait phase and frequency       ``p<k>``     Vector [φ, ω]               2
Fourier coefficients           ``c<j>``     Vector (18·(1+2 N_H))       162 for N_H=4
subject's mean leg posture μ   ``u<j>``     Vector (c1's centre)        12
=============================  ===========  ==========================  ==============

``u`` is the unit's index in :data:`gaitsam.conventions.UNIT_NAMES` and ``N`` is
:data:`UNIT_STRIDE`, so one trial can hold up to ten million nodes per unit.  The
unit pose is the pose of the unit's **IMU frame** (``<unit>_imu`` in the model),
so that GTSAM's IMU preintegration applies to it without a body-to-sensor
transform; marker observations are mapped onto it through ``imu_T_marker``.

Slowly varying variables live at *blocks* ``j`` of nodes or of time, each a random
walk from the previous block: the IMU bias (``bias_interval`` nodes per block), the
bracelet transforms and camera poses (``interval_s`` seconds per block), the Fourier
coefficients (``node_spacing_s``).  Per-block variables instead of one for the whole
trial keep every elimination clique local (one variable shared by the whole history
sits in every clique of iSAM2's Bayes tree).

:data:`VALUE_TYPES` says which GTSAM type each key letter holds, so that a variable
can be copied out of a ``Values`` without knowing its family (:func:`subset`).
"""

from __future__ import annotations

import gtsam

from gaitsam.conventions import MARKER_ROLES, UNIT_NAMES

UNIT_STRIDE = 10_000_000
"""Index offset between units in the per-unit key families."""


def unit_index(unit: str) -> int:
    """Index of ``unit`` in :data:`UNIT_NAMES` (raises a clear KeyError otherwise)."""
    try:
        return UNIT_NAMES.index(unit)
    except ValueError:
        raise KeyError(f"unknown unit {unit!r}; expected one of {UNIT_NAMES}") from None


def Q(k: int) -> int:
    """Key of the joint coordinates q_k (18-vector)."""
    return gtsam.symbol("q", k)


def V(k: int) -> int:
    """Key of the joint velocities q̇_k (18-vector)."""
    return gtsam.symbol("v", k)


def X(unit: str, k: int) -> int:
    """Key of the unit's IMU-frame pose ``w_T_imu`` at node k (Pose3)."""
    return gtsam.symbol("x", unit_index(unit) * UNIT_STRIDE + k)


def W(unit: str, k: int) -> int:
    """Key of the unit's IMU-origin world velocity at node k (3-vector, NavState velocity)."""
    return gtsam.symbol("w", unit_index(unit) * UNIT_STRIDE + k)


def B(unit: str, j: int) -> int:
    """Key of the unit's IMU bias at bias node j (``imuBias.ConstantBias``)."""
    return gtsam.symbol("b", unit_index(unit) * UNIT_STRIDE + j)


def M(unit: str, role: str, j: int = 0) -> int:
    """Key of a bracelet transform ``v_T_m`` (marker ``role`` in the unit frame, Pose3) at block j."""
    if role not in MARKER_ROLES:
        raise KeyError(f"unknown marker role {role!r}; expected one of {MARKER_ROLES}")
    return gtsam.symbol("m", (3 * unit_index(unit) + MARKER_ROLES.index(role)) * UNIT_STRIDE + j)


def E(camera: int, j: int = 0) -> int:
    """Key of camera ``camera``'s pose ``w_T_camera`` (Pose3) at block j; cameras by index."""
    return gtsam.symbol("e", int(camera) * UNIT_STRIDE + j)


def P(k: int) -> int:
    """Key of the gait phase and frequency ``[φ_k, ω_k]`` (rad, rad/s) at node k."""
    return gtsam.symbol("p", k)


def C(j: int) -> int:
    """Key of the Fourier coefficients at coefficient node j (``[a0, a1, b1, ..., aH, bH]``, 18 each)."""
    return gtsam.symbol("c", j)


def U(j: int = 0) -> int:
    """Key of the subject's mean leg posture μ (12-vector, joints 7–18), the centre of c1."""
    return gtsam.symbol("u", j)


def unit_of(key: int) -> str:
    """The unit of a per-unit key (``X``, ``W``, ``B``)."""
    return UNIT_NAMES[gtsam.Symbol(key).index() // UNIT_STRIDE]


def describe(key: int) -> str:
    """Readable name of a key, e.g. ``x(heel_r, 12)`` or ``q(12)``."""
    s = gtsam.Symbol(key)
    ch, index = chr(s.chr()), s.index()
    if ch in "xwb":
        return f"{ch}({UNIT_NAMES[index // UNIT_STRIDE]}, {index % UNIT_STRIDE})"
    if ch == "m":
        pair, j = divmod(index, UNIT_STRIDE)
        return f"m({UNIT_NAMES[pair // 3]}, {MARKER_ROLES[pair % 3]}, {j})"
    if ch == "e":
        return f"e(camera {index // UNIT_STRIDE}, {index % UNIT_STRIDE})"
    return f"{ch}({index})"


VALUE_TYPES: dict[str, str] = {
    "q": "Vector",
    "v": "Vector",
    "w": "Vector",
    "p": "Vector",
    "c": "Vector",
    "u": "Vector",
    "x": "Pose3",
    "m": "Pose3",
    "e": "Pose3",
    "b": "ConstantBias",
}
"""GTSAM value type of each key letter (the ``Values.at<Type>`` accessor to read it with)."""


def value(values: gtsam.Values, key: int):
    """The value of ``key`` in ``values``, whatever its family."""
    return getattr(values, "at" + VALUE_TYPES[chr(gtsam.Symbol(key).chr())])(key)


def subset(values: gtsam.Values, wanted) -> gtsam.Values:
    """A new ``Values`` with the variables ``wanted`` (keys) copied from ``values``."""
    # One C++ call: inserting key by key goes through pybind11's overload resolution of
    # ``Values.insert`` (23 µs for a pose, 120 µs for a bias).
    return values.extract(list(dict.fromkeys(wanted)))
