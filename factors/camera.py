"""Camera extrinsics family: each camera's pose ``w_T_camera`` as a variable.

A camera's pose in R0 comes from its views of the floor marker
(:mod:`gaitsam.vision.world`), a few tenths of a degree and millimetres off.  With
this family on, the poses become variables ``E(camera, j)`` with that calibration as
their prior, and the marker factors see each observation in its camera's frame
(:class:`~gaitsam.factors.marker.MarkerResidual`), so that the cameras' disagreement
is explained by their poses rather than by the subject.  A slow random walk between
blocks of ``interval_s`` follows a tripod that is knocked.

The section also holds the pipeline's preprocessing stage that refines the cameras
before an offline estimate, from the markers two cameras see at once
(:mod:`gaitsam.vision.extrinsics`): ``refine``, with the same calibration prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gaitsam.config import check_bool

from . import keys
from .family import CalibratedPoseConfig, CalibratedPoseFamily


@dataclass
class CameraConfig(CalibratedPoseConfig):
    """``[camera]``: the cameras' extrinsic calibration.

    Attributes
    ----------
    refine
        Offline preprocessing: estimate the cameras' relative extrinsic error from the
        markers two cameras see at once and move every observation accordingly (the
        common error of R0 stays).  Skipped, with the reason in the diagnostics, for a
        single camera, unknown camera poses or too few pairs.
    variables, interval_s, walk_rotation_sigma_deg, walk_position_sigma_m
        Camera poses as variables of the graph (offline and online), as in
        :class:`CalibratedPoseConfig`.
    rotation_sigma_deg, position_sigma_m
        Each camera's floor-marker calibration error (right perturbation, per axis):
        the prior of both the refinement and the variables.
    """

    refine: bool = True
    rotation_sigma_deg: float = 0.2
    position_sigma_m: float = 0.002
    walk_rotation_sigma_deg: float = 0.005
    walk_position_sigma_m: float = 0.0001

    section = "camera"

    def __post_init__(self) -> None:
        super().__post_init__()
        check_bool("camera.refine", self.refine)


class CameraFamily(CalibratedPoseFamily):
    """Camera pose variables, their calibration priors and random walks.

    Parameters
    ----------
    config : CameraConfig
    cameras : dict of str to (4, 4) array or None
        Calibrated ``w_T_camera``; cameras without one keep their observations fixed.
    times : indexable of float
        Node times.
    origin_s : float
        Time of block 0's start.
    """

    name = "camera"

    def __init__(self, config: CameraConfig, cameras: dict, times, origin_s: float = 0.0) -> None:
        known = sorted(name for name, pose in cameras.items() if pose is not None)
        self.index = {name: i for i, name in enumerate(known)}
        self._camera_T_w = {name: np.linalg.inv(np.asarray(cameras[name], dtype=float)) for name in known}
        calibrated = {name: cameras[name] for name in known}
        super().__init__(config, calibrated, lambda name, j: keys.E(self.index[name], j), times, origin_s)

    def key(self, camera: str, k: int) -> int | None:
        """The pose variable of ``camera`` at node k (None for a camera without calibration)."""
        return self.poses.key(camera, k) if camera in self.index else None

    def in_camera_frame(self, camera: str, w_T_marker: np.ndarray) -> np.ndarray:
        """``c_T_m = w_T_c⁻¹ · w_T_m`` with the calibrated camera pose."""
        return self._camera_T_w[camera] @ w_T_marker
