"""What a factor family is: the places of the problem where it puts factors and variables.

A family is bound to one problem (its node times, units and data) and answers, for
the solvers, four questions; each answer depends only on the node indices and on a
``gtsam.Values`` holding the current guess of the variables involved (the initial
guess in a batch, the prediction online), never on which solver asks:

- :meth:`Family.variables`: the family's own variables that start at node k, with
  their initial values (a bias at the first node of its block, a phase per node...);
  the problem's own variables at every node are q_k, q̇_k and each unit's NavState
  ``(X, W)``;
- :meth:`Family.node`: the factors on node k alone;
- :meth:`Family.transition`: the factors between nodes k and k+1;
- :meth:`Family.anchor`: the priors that fix the gauge of a problem starting at node k0.

Each answer is a :class:`~gaitsam.factors.adapter.Bundle` of built-in factors and
Python residuals.  :class:`Blocks` lays out the slowly varying variables.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.config import check_bool, check_positive_fields

from .adapter import Bundle


class Family:
    """A factor family bound to one problem; subclasses override what they use.

    Attributes
    ----------
    name : str
        The family's config section (``marker``, ``imu``, ...).
    """

    name = ""

    def variables(self, k: int, values, first: bool = False) -> dict:
        """Key → initial value of the family's variables that start at node k.

        ``first``: node k is the first of the problem (or window), so every variable
        the family uses at k starts there.
        """
        return {}

    def node(self, k: int, values) -> Bundle:
        """Factors on node k alone."""
        return Bundle()

    def nodes(self, k0: int, k1: int, values) -> list[Bundle]:
        """:meth:`node` for nodes ``[k0, k1)``; a family may do it at once for a whole window."""
        return [self.node(k, values) for k in range(k0, k1)]

    def transition(self, k: int, values) -> Bundle:
        """Factors between nodes k and k+1."""
        return Bundle()

    def anchor(self, k0: int, values) -> Bundle:
        """Gauge priors of a problem (or window) whose first node is k0."""
        return Bundle()


class Blocks:
    """Blocks of consecutive nodes that share one slowly varying variable.

    Either ``interval_nodes`` nodes per block (node k in block ``k // interval_nodes``)
    or ``interval_s`` seconds per block from ``origin_s`` (node k in block
    ``⌊(t_k − origin) / interval_s⌋``); ``interval_s = 0`` puts every node in block 0.

    Parameters
    ----------
    times : indexable of float
        Node times (an array, or a list that grows online).
    """

    def __init__(self, times, *, interval_nodes: int = 0, interval_s: float = 0.0, origin_s: float = 0.0) -> None:
        self.times = times
        self.interval_nodes = int(interval_nodes)
        self.interval_s = float(interval_s)
        self.origin_s = float(origin_s)

    def of(self, k: int) -> int:
        """Block of node k."""
        if self.interval_nodes > 0:
            return k // self.interval_nodes
        if self.interval_s > 0:
            return max(0, int(np.floor((float(self.times[k]) - self.origin_s) / self.interval_s + 1e-9)))
        return 0

    def starts(self, k: int) -> bool:
        """True when node k is the first node of its block (k = 0 starts block 0)."""
        return k == 0 or self.of(k - 1) != self.of(k)

    def duration(self, j: int) -> float:
        """Nominal length of a block (s), for its random walk; ``node_period`` for node blocks."""
        return self.interval_s

    def __repr__(self) -> str:
        return f"Blocks(interval_nodes={self.interval_nodes}, interval_s={self.interval_s})"


class SlowPoses:
    """Calibrated rigid transforms as variables: one Pose3 per block, a prior, a random walk.

    What the bracelet and the camera families share: each transform ``i`` has a
    calibrated value, the calibration's prior on the first block of a problem
    (``σ`` per axis, right perturbation) and a random walk between blocks
    (``σ_walk · √Δt``, so that a strap that slips or a tripod that is knocked is
    followed, slowly).

    Parameters
    ----------
    calibrated : dict
        Name → (4, 4) calibrated pose.
    key : callable
        ``(name, block) → key``.
    blocks : Blocks
    prior_sigmas, walk_sigmas : (6,) arrays
        [rotation (rad) × 3, position (m) × 3]; the walk per √s.
    """

    def __init__(self, calibrated: dict, key, blocks: Blocks, prior_sigmas, walk_sigmas) -> None:
        import gtsam

        self._gtsam = gtsam
        self.calibrated = {name: gtsam.Pose3(np.asarray(T, dtype=float)) for name, T in calibrated.items()}
        self.key_of = key
        self.blocks = blocks
        self.prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(prior_sigmas, dtype=float))
        self.walk_sigmas = np.asarray(walk_sigmas, dtype=float)

    def key(self, name, k: int) -> int:
        return self.key_of(name, self.blocks.of(k))

    def variables(self, k: int, first: bool) -> dict:
        if not (first or self.blocks.starts(k)):
            return {}
        j = self.blocks.of(k)
        return {self.key_of(name, j): pose for name, pose in self.calibrated.items()}

    def transition(self, k: int) -> Bundle:
        j0, j1 = self.blocks.of(k), self.blocks.of(k + 1)
        if j0 == j1:
            return Bundle()
        gtsam = self._gtsam
        dt = self.blocks.duration(j0) or float(self.blocks.times[k + 1] - self.blocks.times[k])
        noise = gtsam.noiseModel.Diagonal.Sigmas(self.walk_sigmas * np.sqrt(max(dt, 1e-6)))
        return Bundle(
            factors=[
                gtsam.BetweenFactorPose3(self.key_of(name, j0), self.key_of(name, j1), gtsam.Pose3(), noise)
                for name in self.calibrated
            ]
        )

    def anchor(self, k0: int) -> Bundle:
        gtsam = self._gtsam
        j = self.blocks.of(k0)
        return Bundle(
            factors=[
                gtsam.PriorFactorPose3(self.key_of(name, j), pose, self.prior_noise)
                for name, pose in self.calibrated.items()
            ]
        )


@dataclass
class CalibratedPoseConfig:
    """What a section of calibrated transforms as variables holds (``[bracelet]``, ``[camera]``).

    Attributes
    ----------
    variables
        Estimate the transforms (else they are fixed at the calibration).
    rotation_sigma_deg, position_sigma_m
        The calibration prior (right perturbation, per axis).
    interval_s
        Seconds per variable (0: one for the whole problem).
    walk_rotation_sigma_deg, walk_position_sigma_m
        Random walk between consecutive variables, per √s.
    """

    variables: bool = False
    rotation_sigma_deg: float = 1.0
    position_sigma_m: float = 0.001
    interval_s: float = 2.0
    walk_rotation_sigma_deg: float = 0.02
    walk_position_sigma_m: float = 0.0002

    section = ""

    def __post_init__(self) -> None:
        prefix = f"{self.section}."
        check_bool(prefix + "variables", self.variables)
        check_positive_fields(
            self,
            ("rotation_sigma_deg", "position_sigma_m", "walk_rotation_sigma_deg", "walk_position_sigma_m"),
            prefix,
        )
        check_positive_fields(self, ("interval_s",), prefix, allow_zero=True)


class CalibratedPoseFamily(Family):
    """Calibrated transforms as variables: :class:`SlowPoses` under a key scheme.

    Parameters
    ----------
    config : CalibratedPoseConfig
    calibrated : dict
        Name → (4, 4) calibrated pose.
    key : callable
        ``(name, block) → key``.
    times : indexable of float
        Node times.
    origin_s : float
        Time of block 0's start.
    """

    def __init__(self, config: CalibratedPoseConfig, calibrated: dict, key, times, origin_s: float) -> None:
        self.config = config
        self.poses = SlowPoses(
            calibrated,
            key,
            Blocks(times, interval_s=config.interval_s, origin_s=origin_s),
            pose_sigmas(config.rotation_sigma_deg, config.position_sigma_m),
            pose_sigmas(config.walk_rotation_sigma_deg, config.walk_position_sigma_m),
        )

    def variables(self, k: int, values, first: bool = False) -> dict:
        return self.poses.variables(k, first)

    def transition(self, k: int, values) -> Bundle:
        return self.poses.transition(k)

    def anchor(self, k0: int, values) -> Bundle:
        return self.poses.anchor(k0)


def pose_sigmas(rotation_deg: float, position_m: float) -> np.ndarray:
    """``[σ_rot × 3, σ_pos × 3]`` in rad and m from degrees and metres."""
    return np.concatenate([np.full(3, np.deg2rad(rotation_deg)), np.full(3, position_m)])
