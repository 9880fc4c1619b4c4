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
- the hip joint centres may instead come from a hip movement (:mod:`.functional_hjc`),
  given in the sacrum unit's frame and carried into the pelvis frame through the static
  posture;
- **the foot**, which has no toe landmark, takes by default the tibia's orientation in the
  static posture: static ankle flexion and inversion are zero by definition.  With
  ``feet_flat`` (both feet flat on the floor in the static posture, the Conventional Gait
  Model's "foot flat" option) the foot's pitch and roll come from the floor instead
  (:data:`FOOT_FLAT_DEFINITION`) and only its heading from the tibia; its heel and toe
  points keep the subject template's values;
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
from scipy.spatial.transform import Rotation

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

FOOT_LANDMARK_NAMES = (
    "posterior_calcaneus_r",
    "second_metatarsal_head_r",
    "posterior_calcaneus_l",
    "second_metatarsal_head_l",
)
"""Optional landmarks (the model's heel and toe points): with the feet flat, they give each foot's
heading, which otherwise comes from the knee and ankle axes (epicondyles and malleoli 7–10 cm
apart, so 5 mm of palpation error turns them by several degrees; heel to toe is 20 cm)."""
FOOT_HEADING_WEIGHT = 3.0
"""Weight of the measured foot heading against the segment frames of the landmarks in the
static posture's fit (1 for those)."""

HJC_METHODS = ("bell", "harrington", "functional")

FOOT_FLAT_DEFINITION = (
    "a foot is flat when its heel and toe points are at the same height and its medio-lateral (Z) axis is level"
)
"""What "foot flat on the floor" means for the model's foot frame (simulator and calibration alike)."""
MAX_FLAT_ANKLE_DEG = 25.0
"""A foot-flat static posture whose ankle or subtalar angle comes out beyond this is refused."""


def foot_flat_residual(w_T_foot: np.ndarray, subject: Subject, side: str) -> np.ndarray:
    """How far a foot pose is from flat (:data:`FOOT_FLAT_DEFINITION`): the heel-to-toe
    direction's and the foot Z axis's vertical components (0 when flat)."""
    d = subject.toe_point(side) - subject.heel_point(side)
    R = np.asarray(w_T_foot)[:3, :3]
    return np.array([(R @ d)[1] / np.linalg.norm(d), R[1, 2]])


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
    hjc_method : {"bell", "harrington", "functional"}
        ``functional`` takes the centres given to :meth:`calibrate` as ``hip_centres_unit``.
    feet_flat : bool
        Both feet stood flat on the floor in the static posture: the foot frames' pitch and
        roll come from the floor (:data:`FOOT_FLAT_DEFINITION`), not from the tibia.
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
    feet_flat: bool = False

    def calibrate(
        self,
        landmarks: dict[str, np.ndarray],
        static_unit_poses: dict[str, np.ndarray],
        *,
        hip_centres_unit: dict[str, np.ndarray] | None = None,
    ) -> AnatomicalCalibration:
        """Calibrate from landmarks (R0) and the units' mean poses in the same static posture.

        ``hip_centres_unit`` (``{"r": (3,), "l": (3,)}``, in the sacrum unit's frame) replaces
        the regression when ``hjc_method == "functional"``.
        """
        if self.hjc_method not in HJC_METHODS:
            raise CalibrationError(f"unknown hip-joint-centre method {self.hjc_method!r}; choose one of {HJC_METHODS}")
        if (self.hjc_method == "functional") != (hip_centres_unit is not None):
            raise CalibrationError(
                "the functional hip joint centres need hip_centres_unit (from a hip movement), and only they use it"
            )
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
        if hip_centres_unit is not None:
            w_T_sacrum = np.asarray(static_unit_poses["sacrum"], dtype=float)
            hjc_local = {
                side: w_T_pelvis[:3, :3].T @ (w_T_sacrum[:3, :3] @ np.asarray(c) + w_T_sacrum[:3, 3] - mid_asis)
                for side, c in hip_centres_unit.items()
            }
        else:
            hjc_local = hip_joint_centres(pelvis_width, pelvis_depth, self.hjc_method)

        frames = {"pelvis": w_T_pelvis}
        foot_weight: dict[str, float] = {}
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
            if self.feet_flat and f"posterior_calcaneus_{side}" in lm:
                foot[:3, :3] = self._flat_foot_heading(
                    template, side, lm[f"posterior_calcaneus_{side}"], lm[f"second_metatarsal_head_{side}"], foot
                )
                foot_weight[f"foot_{side}"] = FOOT_HEADING_WEIGHT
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
        q_static, fit_rms = self._fit_posture(model, frames, foot_weight)
        if self.feet_flat:
            q_static = self._feet_flat(model, q_static)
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
            "foot_frame": (
                f"feet flat on the floor ({FOOT_FLAT_DEFINITION}); heading from the tibia"
                if self.feet_flat
                else "tibia orientation in the static posture (no toe landmark): static ankle angles are zero"
            ),
            "foot_heading": (
                "posterior calcaneus to second metatarsal head" if foot_weight else "tibia (knee and ankle axes)"
            ),
            "hip_centre_r": hjc_local["r"].tolist(),
            "hip_centre_l": hjc_local["l"].tolist(),
        }
        return self

    @staticmethod
    def _flat_foot_heading(
        template: Subject, side: str, heel: np.ndarray, toe: np.ndarray, start: np.ndarray
    ) -> np.ndarray:
        """The rotation of a flat foot (:data:`FOOT_FLAT_DEFINITION`) whose heel-to-toe line
        points along the pointed calcaneus-to-metatarsal line, seen from above."""
        h = np.asarray(toe, dtype=float) - np.asarray(heel, dtype=float)
        length = float(np.linalg.norm(h))
        if not 0.10 <= length <= 0.35:
            raise CalibrationError(
                f"the {side} posterior calcaneus and second metatarsal head are {100 * length:.0f} cm apart (a foot "
                "is 10–35 cm from heel to toe): a landmark is wrong or in millimetres; point them again"
            )
        h[1] = 0.0
        h /= np.linalg.norm(h)
        d = template.toe_point(side) - template.heel_point(side)
        d /= np.linalg.norm(d)

        def fun(x: np.ndarray) -> np.ndarray:
            R = Rotation.from_rotvec(x).as_matrix()
            return np.r_[R @ d - h, R[1, 2]]

        x0 = Rotation.from_matrix(start[:3, :3]).as_rotvec()
        return Rotation.from_rotvec(least_squares(fun, x0, xtol=1e-14, ftol=1e-14).x).as_matrix()

    @staticmethod
    def _feet_flat(model: LowerLimbModel, q: np.ndarray) -> np.ndarray:
        """The static posture with each foot's ankle and subtalar angles making it flat."""
        from gaitsam.conventions import COORDINATE_INDEX

        out = q.copy()
        for side in ("r", "l"):
            idx = [COORDINATE_INDEX[f"ankle_angle_{side}"], COORDINATE_INDEX[f"subtalar_angle_{side}"]]

            def fun(x, idx=idx, side=side):
                qq = out.copy()
                qq[idx] = x
                return foot_flat_residual(model.segment_pose(qq, f"foot_{side}"), model.subject, side)

            sol = least_squares(fun, np.zeros(2), xtol=1e-14, ftol=1e-14)
            angles = np.rad2deg(sol.x)
            if np.any(np.abs(angles) > MAX_FLAT_ANKLE_DEG) or np.max(np.abs(sol.fun)) > 1e-6:
                raise CalibrationError(
                    f"with foot {side} flat on the floor its ankle would be at {angles[0]:.0f} deg flexion and "
                    f"{angles[1]:.0f} deg inversion: the feet were not flat, or the knee and ankle landmarks are wrong; "
                    "record the static posture standing upright with both feet flat, or drop --feet-flat"
                )
            out[idx] = sol.x
        return out

    @staticmethod
    def _check_landmarks(landmarks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        missing = [n for n in LANDMARK_NAMES if n not in landmarks]
        if missing:
            raise CalibrationError(
                f"landmark(s) {missing} missing; the anatomical calibration needs all of {list(LANDMARK_NAMES)}"
            )
        out = {}
        present = [n for n in FOOT_LANDMARK_NAMES if n in landmarks]
        if present and len(present) != len(FOOT_LANDMARK_NAMES):
            missing = sorted(set(FOOT_LANDMARK_NAMES) - set(present))
            raise CalibrationError(
                f"foot landmark(s) {missing} missing: point all four {list(FOOT_LANDMARK_NAMES)}, or none"
            )
        for name in (*LANDMARK_NAMES, *present):
            p = np.asarray(landmarks[name], dtype=float).reshape(-1)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                raise CalibrationError(f"landmark {name} must be a finite [x, y, z] in metres, got {landmarks[name]!r}")
            out[name] = p
        if np.linalg.norm(out["asis_r"] - out["asis_l"]) > 1.0:
            raise CalibrationError("the ASIS are more than 1 m apart: landmarks must be in metres, not millimetres")
        return out

    @staticmethod
    def _fit_posture(
        model: LowerLimbModel, frames: dict[str, np.ndarray], rotation_weight: dict[str, float] | None = None
    ) -> tuple[np.ndarray, float]:
        """q whose segment frames best match the landmark frames (pose log-map residuals;
        ``rotation_weight`` weighs some frames' orientation more)."""
        names = list(frames)
        targets = {n: pin.SE3(frames[n]).inverse() for n in names}
        weights = {n: np.array([10.0, 10.0, 10.0, *([(rotation_weight or {}).get(n, 1.0)] * 3)]) for n in names}

        def fun(q: np.ndarray) -> np.ndarray:
            res = []
            for n in names:
                T = model.frame_pose(q, n)
                res.append(pin.log6(targets[n] * pin.SE3(T)).vector * weights[n])
            return np.concatenate(res)

        q0 = np.zeros(N_DOF)
        q0[:6] = model.pelvis_from_sacrum(frames["pelvis"] @ model.subject.units["sacrum"].segment_T_unit)
        sol = least_squares(fun, q0, method="lm", xtol=1e-12, ftol=1e-12)
        return sol.x, float(np.sqrt(np.mean(sol.fun**2)))
