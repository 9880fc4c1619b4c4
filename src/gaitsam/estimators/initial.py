"""Initial values of a batch window: inverse geometry of the observed unit poses (paper Sec. II.D, x̂₀).

Each node's unit poses (the IMU poses its marker observations imply) are solved for
q by a few damped Gauss–Newton steps warm-started from the previous node
(:meth:`InitialTrajectory.inverse_geometry`); among several observations of a unit
the one closest to the previous node's prediction is used, so that an ArUco flip
does not derail the start.  The frame-wise answer is then smoothed
(:func:`smooth_trajectory`), which also gives q̇.  Nodes before the first seen one
hold its estimate; a window without any observation starts standing (:func:`standing_q`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from importlib import resources

import gtsam
import numpy as np
import pinocchio as pin

from gaitsam.conventions import COORDINATE_INDEX, GRAVITY, N_DOF, ROTATION_INDICES, THETA_M, TRANSLATION_INDICES
from gaitsam.factors import keys

_LOCAL = pin.ReferenceFrame.LOCAL
_PIN_TO_GTSAM = np.array([3, 4, 5, 0, 1, 2])
_KNEES = np.array([COORDINATE_INDEX["knee_angle_r"], COORDINATE_INDEX["knee_angle_l"]])


def _pose_distance(A: np.ndarray, B: np.ndarray, position_scale: float = 0.05) -> float:
    """Rotation angle (rad) plus translation in units of ``position_scale`` rad per 5 cm."""
    dR = A[:3, :3].T @ B[:3, :3]
    angle = np.arccos(np.clip(0.5 * (np.trace(dR) - 1.0), -1.0, 1.0))
    return float(angle + np.linalg.norm(A[:3, 3] - B[:3, 3]) / position_scale)


def _pose_distances(T: np.ndarray) -> np.ndarray:
    """:func:`_pose_distance` between every pair of the poses ``T`` (n, 4, 4): (n, n)."""
    trace = np.einsum("aji,bji->ab", T[:, :3, :3], T[:, :3, :3])
    angle = np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0))
    return angle + np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=2) / 0.05


def standing_q(model) -> np.ndarray:
    """The mean angles θ_M with the pelvis raised until the heels touch the floor (R0's y = 0).

    The start of a window that no camera sees: the IMUs observe neither the height of
    the pelvis nor where it is, and a pelvis left at the floor is a metre off.
    """
    q = THETA_M.copy()
    heels = [model.point_position(q, name)[1] for name in ("heel_r", "heel_l")]
    q[COORDINATE_INDEX["pelvis_ty"]] = -min(heels)
    return q


def smooth_trajectory(t: np.ndarray, Q: np.ndarray, window_s: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """Savitzky–Golay smoothing (cubic, ~0.15 s) of a frame-wise trajectory, and its derivative.

    Frame-wise inverse geometry jitters by degrees from frame to frame; finite
    differences of it would give velocities of hundreds of degrees per second and
    an initial motion-prior error that costs the optimiser many iterations.
    """
    from scipy.signal import savgol_filter

    n = t.size
    if n < 5:
        V = np.gradient(Q, t, axis=0) if n > 1 else np.zeros_like(Q)
        return Q, V
    dt = float(np.median(np.diff(t)))
    window = min(n - (1 - n % 2), max(5, round(window_s / dt) | 1))
    Qs = savgol_filter(Q, window, 3, axis=0, mode="interp")
    Vs = savgol_filter(Q, window, 3, deriv=1, delta=dt, axis=0, mode="interp")
    return Qs, Vs


class InitialTrajectory:
    """Warm-started inverse geometry of a window's observed unit poses.

    Parameters
    ----------
    model : gaitsam.model.LowerLimbModel
    units : sequence of str
        The problem's units (the marker rows' unit indices).
    placements : dict of str to UnitPlacement
    observations_at : callable
        ``k → [(MarkerRows, rows, dt), ...]`` as for the marker family.
    knee_limit_deg : float
        The knee-extension limit the inverse geometry respects (a stiff hinge).
    """

    def __init__(self, model, units, placements, observations_at: Callable, knee_limit_deg: float = 0.0) -> None:
        self.model = model
        self.units = tuple(units)
        self.observations_at = observations_at
        self.knee_limit = float(np.deg2rad(knee_limit_deg))
        self.v_T_imu = {u: np.asarray(placements[u].unit_T_imu, dtype=float) for u in self.units}

    def trajectory(self, times: np.ndarray, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """q and q̇ (n, 18) for nodes ``[k0, k1)`` at ``times`` (their node times)."""
        n = k1 - k0
        Q = np.empty((n, N_DOF))
        seen = np.zeros(n, dtype=bool)
        q_prev = None
        for i, k in enumerate(range(k0, k1)):
            observed = self._unit_observations(k)
            if not observed:
                Q[i] = q_prev if q_prev is not None else standing_q(self.model)
                continue
            poses = {u: self._consensus_pose(u, candidates, q_prev) for u, candidates in observed.items()}
            if q_prev is None:
                unit_poses = {u: T @ np.linalg.inv(self.v_T_imu[u]) for u, T in poses.items()}
                q_prev = self.model.inverse_geometry(unit_poses)
            q_prev = self.inverse_geometry(poses, q_prev)
            Q[i] = q_prev
            seen[i] = True
        if np.any(seen) and not np.all(seen):
            first = int(np.argmax(seen))
            Q[:first] = Q[first]
        return smooth_trajectory(np.asarray(times, dtype=float), Q)

    def starts(self, times: np.ndarray, k0: int, k1: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """The window's starts to solve from, ``[(name, q, q̇)]``: here inverse geometry only."""
        return [("inverse-geometry", *self.trajectory(times, k0, k1))]

    def _unit_observations(self, k: int) -> dict[str, list[tuple[np.ndarray, np.ndarray | None]]]:
        """Per unit, the (main, alternative or None) IMU poses of its observations at node k."""
        out: dict[str, list] = {}
        for table, rows, _ in self.observations_at(k):
            for r in rows:
                if not table.usable[r]:
                    continue
                alt = table.imu_alt[r] if np.all(np.isfinite(table.alt[r])) else None
                out.setdefault(self.units[table.unit[r]], []).append((table.imu[r], alt))
        return out

    def _consensus_pose(self, unit: str, candidates: list, q_prev: np.ndarray | None) -> np.ndarray:
        """One ``w_T_imu`` for a unit from all its observations at a node, robust to flips.

        With three or more observations, the medoid of their main solutions (a flipped
        marker disagrees with the others); with fewer, the main solution closest to
        the previous node's prediction, or its IPPE alternative when that is far
        closer (the rule of :func:`gaitsam.factors.marker.choose_ippe_solutions`).
        """
        mains = np.stack([main for main, _ in candidates])
        if len(candidates) >= 3 or q_prev is None:
            return mains[int(np.argmin(_pose_distances(mains).sum(axis=1)))]
        predicted = self.model.frame_pose(q_prev, f"{unit}_imu")
        best, best_d = mains[0], np.inf
        for main, alt in candidates:
            d = _pose_distance(main, predicted)
            if alt is not None and d > 0.2 and 4.0 * _pose_distance(alt, predicted) < d:
                main, d = alt, _pose_distance(alt, predicted)
            if d < best_d:
                best, best_d = main, d
        return best

    def inverse_geometry(
        self,
        imu_poses: dict[str, np.ndarray],
        q0: np.ndarray,
        iterations: int = 8,
        tolerance: float = 1e-8,
        step_tolerance: float = 1e-6,
    ) -> np.ndarray:
        """Warm-started Levenberg–Marquardt inverse geometry on the units' IMU-frame poses.

        The cost of :meth:`LowerLimbModel.inverse_geometry` (pose residuals, a weak c1
        pull, the knee limit), solved in a few damped steps from the previous node's
        solution: 0.1–0.3 ms instead of 1–2 ms for a cold scipy solve.  The leg
        chains are ill-conditioned near knee extension, hence the damping and the
        cost check on every step.  It stops when a step gains less than ``tolerance``
        of the cost or moves no coordinate by ``step_tolerance`` (rad or m): tighter
        settings moved the initial trajectory by under 0.001° on paper2021, which the
        smoothing and the solve then erase, at 40 % more FK passes.
        """
        from scipy.linalg.lapack import dgesv

        mdl, data = self.model.model, self.model.data
        perm, back = self.model._pin_from_gaitsam, self.model._gaitsam_from_pin
        w = np.concatenate([np.full(3, 1.0 / np.deg2rad(1.0)), np.full(3, 1.0 / 0.003)])
        prior_w = 1.0 / np.deg2rad(30.0)
        limit_w = 1.0 / np.deg2rad(1.0)
        units = [
            (self.model.frame_id(f"{u}_imu"), gtsam.Pose3(gtsam.Rot3(T[:3, :3]), T[:3, 3]))
            for u, T in imu_poses.items()
        ]
        m = 6 * len(units)
        # Rows: the units' weighted pose errors, the c1 pull on the 12 leg joints, the
        # two knee hinges; the c1 block of the Jacobian is constant.
        A_template = np.zeros((m + 14, N_DOF))
        A_template[m + np.arange(12), np.arange(6, 18)] = prior_w
        knee_rows = m + 12 + np.arange(2)

        def residual(q: np.ndarray):
            pin.computeJointJacobians(mdl, data, q[perm])
            r = np.empty(m + 14)
            A = A_template.copy()
            for i, (fid, Z) in enumerate(units):
                oMf = pin.updateFramePlacement(mdl, data, fid)
                H = np.zeros((6, 6), order="F")
                e = gtsam.Pose3.Logmap(Z.between(gtsam.Pose3(gtsam.Rot3(oMf.rotation), oMf.translation)), H)
                r[6 * i : 6 * i + 6] = w * e
                J = pin.getFrameJacobian(mdl, data, fid, _LOCAL)[_PIN_TO_GTSAM][:, back]
                A[6 * i : 6 * i + 6] = (w[:, None] * H) @ J
            r[m : m + 12] = prior_w * (q[6:] - THETA_M[6:])
            over = q[_KNEES] - self.knee_limit
            r[m + 12 :] = np.maximum(over, 0.0) * limit_w
            A[knee_rows, _KNEES] = np.where(over > 0, limit_w, 0.0)
            return r, A

        q = np.asarray(q0, dtype=float).copy()
        r, A = residual(q)
        cost = float(r @ r)
        lam = 1e-4
        for _ in range(iterations):
            g, H = A.T @ r, A.T @ A
            while True:
                # LAPACK's gesv as numpy.linalg.solve uses, without its per-call overhead (~15 µs).
                _, _, dq, info = dgesv(H + lam * (np.diag(np.diag(H)) + 1e-9 * np.eye(N_DOF)), -g)
                if info != 0:
                    raise np.linalg.LinAlgError("singular inverse-geometry step")
                # The Jacobian comes with the trial: an accepted step (the rule) needs no second FK pass.
                r_new, A_new = residual(q + dq)
                new_cost = float(r_new @ r_new)
                if new_cost <= cost or lam > 1e6:
                    break
                lam *= 10.0
            if new_cost > cost:
                break
            q = q + dq
            lam = max(lam / 10.0, 1e-8)
            converged = cost - new_cost < tolerance * max(cost, 1.0) or np.max(np.abs(dq)) < step_tolerance
            cost, r, A = new_cost, r_new, A_new
            if converged:
                break
        return q


def imu_consistent_velocities(
    values: gtsam.Values, units, k0: int, k1: int, imu_factors: dict, link_sigma: float
) -> None:
    """Initial unit velocities in ``values`` that agree with both the kinematics and the IMU.

    The velocities of FK(q̂, q̂̇) from the smoothed inverse geometry miss the swing's
    peaks by tenths of a m/s, while preintegration pins velocity increments to mm/s:
    at the initial guess the IMU factors held over 99 % of the cost, and
    Levenberg–Marquardt spent its first iterations reconciling them.  So per unit and
    axis the velocities ``W_k`` solve the linear least-squares problem
    ``Σ |W_k − W_k^FK|²/σ_link² + Σ |W_k+1 − W_k − (R_k Δv_k + g Δt_k)|²/σ_Δv,k²`` (the
    velocity rows of the IMU factor at zero bias, rotations from FK), a tridiagonal
    system.  ``imu_factors`` maps ``(unit, k)`` to the ``ImuFactor`` between k and k+1.
    """
    from scipy.linalg import solveh_banded

    n = k1 - k0
    gravity = np.asarray(GRAVITY, dtype=float)
    for u in units:
        W_fk = np.stack([values.atVector(keys.W(u, k)) for k in range(k0, k1)])
        d = np.zeros((n - 1, 3))
        weight = np.zeros(n - 1)
        for i in range(n - 1):
            factor = imu_factors.get((u, k0 + i))
            if factor is None:
                continue
            pim = factor.preintegratedMeasurements()
            R = values.atPose3(keys.X(u, k0 + i)).rotation().matrix()
            d[i] = R @ pim.deltaVij() + gravity * pim.deltaTij()
            weight[i] = 3.0 / max(float(np.trace(pim.preintMeasCov()[6:9, 6:9])), 1e-12)
        w_link = 1.0 / link_sigma**2
        # Banded (upper form) normal matrix of the chain: diagonal and super-diagonal.
        diag = np.full(n, w_link)
        diag[:-1] += weight
        diag[1:] += weight
        banded = np.zeros((2, n))
        banded[0, 1:] = -weight
        banded[1] = diag
        rhs = w_link * W_fk
        rhs[:-1] -= weight[:, None] * d
        rhs[1:] += weight[:, None] * d
        W = solveh_banded(banded, rhs)
        for i, k in enumerate(range(k0, k1)):
            values.update(keys.W(u, k), W[i])


class FilterStart:
    """Initial values of a batch window from a filter's trajectory over the whole trial.

    A forward filter (EKF-CA or EKF-FS, ``[batch] start``) carries the motion through
    what defeats per-node inverse geometry: near knee extension a calibration error of
    a centimetre in the leg's length is worth 20° of knee flexion to a single node's
    unit poses, and a leg whose heel unit no camera sees is held at θ_M.  Started from
    inverse geometry, Levenberg–Marquardt settled on paper2021 seed 1 (30 s) with the
    left knee 14° too flexed at every terminal swing (2.79° mean RMSD); from the
    tuned EKF-CA's trajectory it reached 2.46°.

    Nodes inside the filter's first ``warm_up_s`` (its transient) start from
    ``fallback``, blended into the filter's values over 0.25 s.  A window that the
    filter does not cover, where its unit poses are implausibly far from the observed
    ones (median beyond ``max_rotation_deg`` or ``max_position_m``), or where it moves
    implausibly fast (pelvis beyond ``max_speed_mps``, a joint beyond
    ``max_angular_speed_deg`` per second: a filter that lost track where no camera
    saw), starts from ``fallback`` throughout.

    A window where the filter is merely doubtful (the 90th percentile of its unit
    poses' rotation from the observed ones beyond ``doubtful_rotation_deg``) is solved
    from both starts, and the lower final cost is kept (:meth:`starts`).  On the
    ``hard`` preset (seed 4, 60 s) the EKF-CA's knees were 15–45° off throughout
    (its unit poses 16–20° off at the 90th percentile, against 3° on ``paper2021``);
    Levenberg–Marquardt recovered in two windows of three and stalled in the third
    (cost 45 374 against 28 651 from inverse geometry; 4.85° mean RMSD against 3.65°).

    Parameters
    ----------
    t, q, v : arrays
        The filter's trajectory: times on the camera clock (n,), q and q̇ (n, 18).
    fallback : InitialTrajectory
        The inverse geometry of the same problem.
    """

    def __init__(
        self,
        t: np.ndarray,
        q: np.ndarray,
        v: np.ndarray,
        fallback: InitialTrajectory,
        max_rotation_deg: float = 20.0,
        max_position_m: float = 0.10,
        warm_up_s: float = 2.0,
        max_speed_mps: float = 10.0,
        max_angular_speed_deg: float = 2000.0,
        doubtful_rotation_deg: float = 9.0,
        name: str = "filter",
    ) -> None:
        self.t, self.q, self.v = (np.asarray(a, dtype=float) for a in (t, q, v))
        self.warm_up_s = float(warm_up_s)
        self.max_speed_mps = float(max_speed_mps)
        self.max_angular_speed = float(np.deg2rad(max_angular_speed_deg))
        self.fallback = fallback
        self.max_rotation = float(np.deg2rad(max_rotation_deg))
        self.max_position = float(max_position_m)
        self.doubtful_rotation = float(np.deg2rad(doubtful_rotation_deg))
        self.name = name
        self.fallback_windows: list[tuple[int, int, str]] = []
        self.doubtful_windows: list[tuple[int, int, str]] = []

    def trajectory(self, times: np.ndarray, k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
        """q and q̇ (n, 18) for nodes ``[k0, k1)`` at ``times``: the filter's, else the fallback's."""
        times = np.asarray(times, dtype=float)
        why, _ = self._assess(times, k0, k1)
        if why is not None:
            self.fallback_windows.append((k0, k1, why))
            return self.fallback.trajectory(times, k0, k1)
        return self._filter_trajectory(times, k0)

    def starts(self, times: np.ndarray, k0: int, k1: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """The window's starts to solve from, ``[(name, q, q̇)]``: the filter's, the fallback's, or both."""
        times = np.asarray(times, dtype=float)
        why, doubt = self._assess(times, k0, k1)
        if why is not None:
            self.fallback_windows.append((k0, k1, why))
            return self.fallback.starts(times, k0, k1)
        filtered = (self.name, *self._filter_trajectory(times, k0))
        if doubt is None:
            return [filtered]
        self.doubtful_windows.append((k0, k1, doubt))
        return [filtered, *self.fallback.starts(times, k0, k1)]

    def _filter_trajectory(self, times: np.ndarray, k0: int) -> tuple[np.ndarray, np.ndarray]:
        """The filter's q and q̇ at ``times``, its transient replaced by the fallback's."""
        Q = np.stack([np.interp(times, self.t, self.q[:, i]) for i in range(N_DOF)], axis=1)
        V = np.stack([np.interp(times, self.t, self.v[:, i]) for i in range(N_DOF)], axis=1)
        settled = self.t[0] + self.warm_up_s
        if times[0] < settled:
            # A filter starts from rest and one frame's poses and converges over its first second or
            # so: there inverse geometry starts the nodes, blended into the filter over 0.25 s.  (From the
            # transient, a 1.3 s window of a 3 s ideal session settled 32° of knee away from the answer.)
            m = int(np.searchsorted(times, settled))
            Q_ig, V_ig = self.fallback.trajectory(times[: max(m, 2)], k0, k0 + max(m, 2))
            m = min(m, len(Q_ig))
            w = np.clip((times[:m] - (settled - 0.25)) / 0.25, 0.0, 1.0)[:, None]
            Q[:m], V[:m] = (1.0 - w) * Q_ig[:m] + w * Q[:m], (1.0 - w) * V_ig[:m] + w * V[:m]
        return Q, V

    def _assess(self, times: np.ndarray, k0: int, k1: int) -> tuple[str | None, str | None]:
        """Why the filter cannot start this window (or None), and why it is doubtful there (or None)."""
        inside = (self.t >= times[0] - 0.05) & (self.t <= times[-1] + 0.05)
        if self.t.size < 2 or times[0] < self.t[0] - 0.5 or times[-1] > self.t[-1] + 0.5:
            return "the filter's trajectory does not cover the window", None
        if not (np.isfinite(self.q[inside]).all() and np.isfinite(self.v[inside]).all()):
            return "the filter's trajectory is not finite there", None
        # Through a camera outage a filter can lose track where no observation shows it (EKF-CA: the
        # pelvis 10⁷ m away after 0.6 s without frames on a 3 s ideal session): bound its velocities.
        v = self.v[inside]
        v_pelvis = float(np.max(np.abs(v[:, TRANSLATION_INDICES]), initial=0.0))
        v_joints = float(np.max(np.abs(v[:, ROTATION_INDICES]), initial=0.0))
        if v_pelvis > self.max_speed_mps or v_joints > self.max_angular_speed:
            return (
                f"the filter lost track there (pelvis speed up to {v_pelvis:.3g} m/s, joint rates up to "
                f"{np.rad2deg(v_joints):.3g}°/s)"
            ), None
        model, rotation, position = self.fallback.model, [], []
        # Every 5th node: a median needs no more, and each costs a forward kinematics.
        for i, k in list(enumerate(range(k0, k1)))[::5]:
            observed = self.fallback._unit_observations(k)
            if not observed:
                continue
            q = np.array([np.interp(times[i], self.t, self.q[:, j]) for j in range(N_DOF)])
            for u, candidates in observed.items():
                Z = self.fallback._consensus_pose(u, candidates, q)
                P = model.frame_pose(q, f"{u}_imu")
                dR = Z[:3, :3].T @ P[:3, :3]
                rotation.append(np.arccos(np.clip(0.5 * (np.trace(dR) - 1.0), -1.0, 1.0)))
                position.append(np.linalg.norm(Z[:3, 3] - P[:3, 3]))
        if not rotation:
            return None, None
        r, p = float(np.median(rotation)), float(np.median(position))
        if r > self.max_rotation or p > self.max_position:
            return (
                f"the filter's unit poses are {np.rad2deg(r):.1f}° and {100 * p:.1f} cm from the observed ones (median)"
            ), None
        r90 = float(np.percentile(rotation, 90))
        if r90 > self.doubtful_rotation:
            # Noisy observations or a filter off the answer: the cost, not this statistic, decides.
            return None, f"the filter's unit poses are {np.rad2deg(r90):.1f}° from the observed ones (90th percentile)"
        return None, None


MIN_FILTER_SPAN_S = 6.0
"""A filter start needs at least this much trial: its first 2 s are its transient (:class:`FilterStart`)."""


def filter_start(
    session, start: str, fallback: InitialTrajectory, doubtful_rotation_deg: float = 9.0
) -> tuple[FilterStart | InitialTrajectory, dict]:
    """Run the ``start`` filter (``"ekf-ca"`` or ``"ekf-fs"``) over ``session``: the start and its diagnostics.

    A filter that gives no trajectory (no camera frame to start from), or one shorter
    than :data:`MIN_FILTER_SPAN_S`, leaves ``fallback``.  ``doubtful_rotation_deg``
    is :class:`FilterStart`'s threshold for solving a window from both starts.
    """
    from gaitsam.estimators.registry import make_estimator

    t, c = time.perf_counter(), time.process_time()
    if start == "ekf-ca":
        with resources.as_file(resources.files("gaitsam") / "configs" / "ekf-ca-tuned.toml") as path:
            estimator = make_estimator("ekf-ca", path)
    else:
        estimator = make_estimator(start)
    try:
        traj = estimator.estimate(session)
    except ValueError as e:
        # No estimate at all (a session without camera frames: the filters need one to start).
        info = {"start": "inverse-geometry", "start_note": f"the {start} start gave no trajectory ({e})"}
        return fallback, info
    span = float(traj.t[-1] - traj.t[0]) if traj.t.size else 0.0
    if span < MIN_FILTER_SPAN_S:
        # Mostly the filter's transient: on a 3 s ideal session the batch from it ended 0.11° behind the
        # same problem solved online from inverse geometry.
        info = {
            "start": "inverse-geometry",
            "start_note": f"the trial ({span:.1f} s) is shorter than a {start} start needs ({MIN_FILTER_SPAN_S:g} s)",
        }
        return fallback, info
    v = traj.v if traj.v is not None else np.gradient(traj.q, traj.t, axis=0)
    info = {"start": start, "start_s": time.perf_counter() - t, "start_cpu_s": time.process_time() - c}
    if traj.diagnostics.get("diverged"):
        # A filter that diverged stopped stepping; its trajectory ends there.
        info["start_note"] = f"the {start} start diverged at t = {traj.t[-1]:.2f} s"
    return FilterStart(traj.t, traj.q, v, fallback, doubtful_rotation_deg=doubtful_rotation_deg, name=start), info
