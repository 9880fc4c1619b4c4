"""Rigid bracelet family: the side markers' transforms ``v_T_m`` as variables (paper c2).

Each VIMU's two side markers are tied to its central marker by transforms from the
bracelet calibration (paper Eq. 2; :mod:`gaitsam.calibration.bracelet`).  With this
family on, they become variables ``M(unit, role, j)`` with the calibration as a
tight prior, so that the marker factors (:class:`~gaitsam.factors.marker.MarkerResidual`)
can correct a small calibration error; a slow random walk between blocks of
``interval_s`` follows a strap that slips.  Off (the default), the marker factors use
the calibration as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

from . import keys
from .family import CalibratedPoseConfig, CalibratedPoseFamily

SIDE_ROLES = ("left", "right")


@dataclass
class BraceletConfig(CalibratedPoseConfig):
    """``[bracelet]``: side-marker transforms as variables (fields of :class:`CalibratedPoseConfig`).

    The default prior (1°, 1 mm) is the bracelet calibration's; the paper's
    c2 = 1e-3 ≈ 0.03 rad / 3 cm is looser.
    """

    section = "bracelet"


class BraceletFamily(CalibratedPoseFamily):
    """The side-marker transform variables, their calibration priors and random walks.

    Parameters
    ----------
    config : BraceletConfig
    placements : dict of str to gaitsam.subject.UnitPlacement
    units : sequence of str
    times : indexable of float
        Node times.
    origin_s : float
        Time of block 0's start.
    """

    name = "bracelet"

    def __init__(self, config: BraceletConfig, placements, units, times, origin_s: float = 0.0) -> None:
        calibrated = {(u, role): placements[u].unit_T_marker(role) for u in units for role in SIDE_ROLES}
        super().__init__(config, calibrated, lambda name, j: keys.M(name[0], name[1], j), times, origin_s)

    def key(self, unit: str, role: str, k: int) -> int | None:
        """The variable of ``(unit, role)`` at node k; None for the central marker (the unit frame)."""
        if role not in SIDE_ROLES:
            return None
        return self.poses.key((unit, role), k)
