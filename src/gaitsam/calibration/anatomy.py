"""Anatomical (sensor-to-segment) calibration from wand-pointed landmarks (paper Sec. II.B.2).

The wand pin-points 11 landmarks in R0 while the subject stands still: mid-PSIS,
right and left ASIS, lateral and medial femoral epicondyles and lateral and medial
malleoli on each side.  From them:

- the pelvis frame follows ISB (Wu et al. 2002): origin at the mid-ASIS point, Z from
  the left to the right ASIS, X forward in the plane of the ASIS and the mid-PSIS, Y up;
- the hip joint centres come from Bell, Pedersen & Brand 1989 (default) or Harrington
  et al. 2007 (selectable), in the pelvis frame;
- knee centres are the epicondyle midpoints, ankle centres the malleolus midpoints;
- femur and tibia frames follow ISB where the landmarks allow: Y from the distal to the
  proximal joint centre, Z medio-lateral (pointing right on both sides) from the
  epicondyles or malleoli, X = Y × Z forward;
- **the foot**, which has no toe landmark, takes the tibia's orientation in the static
  posture: static ankle flexion and inversion are zero by definition (as the
  Conventional Gait Model's "foot flat" static option does), and its heel and toe points
  keep the subject template's values;
- segment lengths are the distances between consecutive joint centres;
- the static joint angles are found by fitting the model's segment frames to these
  landmark frames, and each unit's pose on its segment is
  ``segment_T_unit = (w_T_segment)⁻¹ · w_T_unit`` in that posture.

References
----------
Bell, Pedersen & Brand, "Prediction of hip joint centre location from external
landmarks", Human Movement Science 8:3–16, 1989.
Harrington, Zavatsky, Lawson, Yuan & Theologis, "Prediction of the hip joint centre in
adults, children, and patients with cerebral palsy based on magnetic resonance imaging",
J. Biomech. 40:595–602, 2007.
Wu et al., "ISB recommendation on definitions of joint coordinate system of various
joints for the reporting of human joint motion — part I", J. Biomech. 35:543–548, 2002.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

from gaitsam.calibration import CalibrationError
from gaitsam.conventions import N_DOF, UNIT_NAMES
from gaitsam.model import LowerLimbModel
from gaitsam.subject import Subject

LANDMARK_NAMES = (
    "mid_psis",
    "asis_r",
    "asis_l",
    "lateral_epicondyle_r",
    "medial_epicondyle_r",
    "lateral_epicondyle_l",
    "medial_epicondyle_l",
    "lateral_malleolus_r",
    "medial_malleolus_r",
    "lateral_malleolus_l",
    "medial_malleolus_l",
)
"""The 11 landmarks of the paper, in R0 (m)."""

HJC_METHODS = ("bell", "harrington")


def hip_joint_centres(pelvis_width: float, pelvis_depth: float, method: str = "bell") -> dict[str, np.ndarray]:
    """Hip joint centres in the ISB pelvis frame (X forward, Y up, Z right), metres.

    ``pelvis_width`` is the inter-ASIS distance, ``pelvis_depth`` the distance from the
    mid-ASIS to the mid-PSIS point.

    - Bell 1989: (−0.19 PW, −0.30 PW, ±0.36 PW).
    - Harrington 2007: (−0.24 PD − 9.9 mm, −0.30 PW − 10.9 mm, ±(0.33 PW + 7.3 mm)).
    """
    if method == "bell":
        x, y, z = -0.19 * pelvis_width, -0.30 * pelvis_width, 0.36 * pelvis_width
    elif method == "harrington":
        x = -0.24 * pelvis_depth - 0.0099
        y = -0.30 * pelvis_width - 0.0109
        z = 0.33 * pelvis_width + 0.0073
    else:
        raise CalibrationError(f"unknown hip-joint-centre method {method!r}; choose one of {HJC_METHODS}")
    return {"r": np.array([x, y, z]), "l": np.array([x, y, -z])}


def _frame(origin: np.ndarray, y_axis: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
    """Right-handed frame with Y along ``y_axis`` and Z as close as possible to ``z_hint``."""
    y = y_axis / np.linalg.norm(y_axis)
    x = np.cross(y, z_hint)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = origin
    return T


@dataclass
class AnatomicalCalibration:
    """Build a :class:`Subject` from landmarks and the units' static poses.

    Parameters
    ----------
    hjc_method : {"bell", "harrington"}
    template : Subject, optional
        Supplies what the landmarks cannot: heel and toe points, the units' internal
        geometry (IMU and bracelet transforms, marker ids), height and mass.

    Attributes
    ----------
    subject_ : Subject
    q_static_ : (18,) array
        Joint coordinates of the static posture (rad, m).
    landmark_frames_ : dict
        World poses of the pelvis, femur, tibia and foot frames built from the landmarks.
    report_ : dict
        Pelvis width and depth, segment lengths, and the residual of the posture fit.
    """

    hjc_method: str = "bell"
    template: Subject | None = None

    def calibrate(
        self, landmarks: dict[str, np.ndarray], static_unit_poses: dict[str, np.ndarray]
    ) -> AnatomicalCalibration:
        lm = self._check_landmarks(landmarks)
        missing_units = [u for u in UNIT_NAMES if u not in static_unit_poses]
        if missing_units:
            raise CalibrationError(
                f"static poses missing for unit(s) {missing_units}: each unit must be seen in the static trial"
            )
        template = copy.deepcopy(self.template) if self.template is not None else Subject()

        mid_asis = 0.5 * (lm["asis_r"] + lm["asis_l"])
        z_p = lm["asis_r"] - lm["asis_l"]
        pelvis_width = float(np.linalg.norm(z_p))
        z_p /= pelvis_width
        forward = mid_asis - lm["mid_psis"]
        x_p = forward - (forward @ z_p) * z_p
        pelvis_depth = float(np.linalg.norm(forward))
        x_p /= np.linalg.norm(x_p)
        y_p = np.cross(z_p, x_p)
        if y_p[1] < 0.0:
            raise CalibrationError(
                "the pelvis frame built from the ASIS and PSIS points faces downwards: "
                "asis_r and asis_l look swapped (left and right); check the landmark labels"
            )
        w_T_pelvis = np.eye(4)
        w_T_pelvis[:3, :3] = np.column_stack([x_p, y_p, z_p])
        w_T_pelvis[:3, 3] = mid_asis
        hjc_local = hip_joint_centres(pelvis_width, pelvis_depth, self.hjc_method)

        frames = {"pelvis": w_T_pelvis}
        lengths = {}
        for side in ("r", "l"):
            lat_e, med_e = lm[f"lateral_epicondyle_{side}"], lm[f"medial_epicondyle_{side}"]
            lat_m, med_m = lm[f"lateral_malleolus_{side}"], lm[f"medial_malleolus_{side}"]
            outward = 1.0 if side == "r" else -1.0  # lateral is to the right on the right side
            for name, lat, med in (("epicondyles", lat_e, med_e), ("malleoli", lat_m, med_m)):
                if outward * ((lat - med) @ z_p) <= 0.0:
                    raise CalibrationError(
                        f"the lateral and medial {name} of side '{side}' are on the wrong sides of each other "
                        "(lateral must be further from the midline): labels swapped between medial and lateral, "
                        "or between left and right"
                    )
            hjc = w_T_pelvis[:3, :3] @ hjc_local[side] + mid_asis
            kjc = 0.5 * (lat_e + med_e)
            ajc = 0.5 * (lat_m + med_m)
            z_knee = outward * (lat_e - med_e)
            z_ankle = outward * (lat_m - med_m)
            frames[f"femur_{side}"] = _frame(hjc, hjc - kjc, z_knee)
            frames[f"tibia_{side}"] = _frame(kjc, kjc - ajc, z_ankle)
            foot = frames[f"tibia_{side}"].copy()
            foot[:3, 3] = ajc
            frames[f"foot_{side}"] = foot
            lengths[f"femur_length_{side}"] = float(np.linalg.norm(hjc - kjc))
            lengths[f"tibia_length_{side}"] = float(np.linalg.norm(kjc - ajc))
        kjc_r = frames["tibia_r"][:3, 3]
        kjc_l = frames["tibia_l"][:3, 3]
        if (kjc_r - kjc_l) @ z_p <= 0.0:
            raise CalibrationError(
                "the right knee landmarks lie to the left of the left ones: left and right are swapped"
            )

        d = template.to_dict()
        d["skeleton"]["hip_centre_r"] = hjc_local["r"].tolist()
        d["skeleton"]["hip_centre_l"] = hjc_local["l"].tolist()
        d["skeleton"].update(lengths)
        subject = Subject.from_dict(d, source="anatomical calibration")
        model = LowerLimbModel(subject)
        q_static, fit_rms = self._fit_posture(model, frames)
        for unit in UNIT_NAMES:
            segment = subject.units[unit].segment
            w_T_seg = model.segment_pose(q_static, segment)
            subject.units[unit].segment_T_unit = np.linalg.inv(w_T_seg) @ np.asarray(
                static_unit_poses[unit], dtype=float
            )
        subject.validate("anatomical calibration")
        self.subject_ = subject
        self.q_static_ = q_static
        self.landmark_frames_ = frames
        self.report_ = {
            "hjc_method": self.hjc_method,
            "pelvis_width_m": pelvis_width,
            "pelvis_depth_m": pelvis_depth,
            **lengths,
            "posture_fit_rms": fit_rms,
            "foot_frame": "tibia orientation in the static posture (no toe landmark): static ankle angles are zero",
        }
        return self

    @staticmethod
    def _check_landmarks(landmarks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        missing = [n for n in LANDMARK_NAMES if n not in landmarks]
        if missing:
            raise CalibrationError(
                f"landmark(s) {missing} missing; the anatomical calibration needs all of {list(LANDMARK_NAMES)}"
            )
        out = {}
        for name in LANDMARK_NAMES:
            p = np.asarray(landmarks[name], dtype=float).reshape(-1)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise CalibrationError(f"landmark {name} must be a finite [x, y, z] in metres, got {landmarks[name]!r}")
            out[name] = p
        if np.linalg.norm(out["asis_r"] - out["asis_l"]) > 1.0:
            raise CalibrationError("the ASIS are more than 1 m apart: landmarks must be in metres, not millimetres")
        return out

    @staticmethod
    def _fit_posture(model: LowerLimbModel, frames: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
        """q whose segment frames best match the landmark frames (pose log-map residuals)."""
        names = list(frames)
        targets = {n: pin.SE3(frames[n]).inverse() for n in names}

        def fun(q: np.ndarray) -> np.ndarray:
            res = []
            for n in names:
                T = model.frame_pose(q, n)
                res.append(pin.log6(targets[n] * pin.SE3(T)).vector * np.array([10.0, 10.0, 10.0, 1.0, 1.0, 1.0]))
            return np.concatenate(res)

        q0 = np.zeros(N_DOF)
        q0[:6] = model.pelvis_from_sacrum(frames["pelvis"] @ model.subject.units["sacrum"].segment_T_unit)
        sol = least_squares(fun, q0, method="lm", xtol=1e-12, ftol=1e-12)
        return sol.x, float(np.sqrt(np.mean(sol.fun**2)))
