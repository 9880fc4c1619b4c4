"""The pipeline: session → preprocessing stages → estimator → gait analysis → results folder.

What ``gaitsam run``, the ``--follow`` loop, studies and the demo share:

- :func:`preprocessing_stages`: what a method's config asks to do to the session
  before estimating it (today: the cross-camera refinement of the extrinsics,
  :class:`CameraRefinementStage`);
- :func:`estimate`: the stages, then the estimator, on the session's truth-free
  input, then the calibration's uncertainty added to the estimate's covariance
  (:mod:`gaitsam.calibration.uncertainty`); the stages' reports go into the
  trajectory's diagnostics;
- :func:`follow`: the online form fed one measurement at a time, as if live;
- :func:`run_session`: load, estimate (offline or online), analyse the gait, compare
  with the truth when the session has one, and write the results folder
  (:mod:`gaitsam.results`).

The estimators never see the truth: they receive ``session.input()``; the truth stays
with the session for the metrics.
"""

from __future__ import annotations

import contextlib
import sys
import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np


# =========================================================================== stages
@dataclass
class CameraRefinementStage:
    """Cross-camera refinement of the extrinsics from the trial's own markers (offline).

    The cameras' relative extrinsic error is estimated from the markers two cameras
    see at once, and every observation is moved accordingly
    (:mod:`gaitsam.vision.extrinsics`).  Where it does not apply (one camera,
    unknown camera poses, too few pairs) the session passes unchanged, with the
    reason in the report: it is an improvement, never a reason to fail.
    """

    camera: Any  # gaitsam.factors.camera.CameraConfig
    marker_noise: Any  # gaitsam.factors.marker.MarkerNoise

    name = "camera_extrinsics"

    def apply(self, session, undo: contextlib.ExitStack | None = None) -> tuple[Any, dict]:
        """The refined session and the report.  With ``undo``, the markers are refined in
        place (no second copy of their poses) and put back when ``undo`` closes."""
        from gaitsam.vision.extrinsics import (
            ExtrinsicRefinement,
            ExtrinsicRefinementError,
            refine_session_cameras,
            refined_in_place,
        )

        if len(session.markers.camera_names()) < 2:
            return session, {"applied": False, "reason": "one camera"}
        refinement = ExtrinsicRefinement(
            rotation_sigma_deg=self.camera.rotation_sigma_deg,
            position_sigma_m=self.camera.position_sigma_m,
            marker_noise=self.marker_noise,
        )
        try:
            if undo is None:
                refined, result = refine_session_cameras(session, refinement)
            else:
                refined, result = undo.enter_context(refined_in_place(session, refinement))
        except ExtrinsicRefinementError as exc:
            warnings.warn(f"camera extrinsics not refined: {exc}", stacklevel=3)
            return session, {"applied": False, "reason": str(exc)}
        return refined, {"applied": True, **result.report}


def preprocessing_stages(config: Any) -> list:
    """The offline preprocessing a method's config asks for, in order."""
    stages: list = []
    camera = getattr(config, "camera", None)
    if camera is not None and getattr(camera, "refine", False):
        stages.append(CameraRefinementStage(camera, config.marker.noise()))
    return stages


def skipped_stages(config: Any) -> dict:
    """Why each stage a config turned off did not run (for the diagnostics)."""
    camera = getattr(config, "camera", None)
    if camera is not None and not camera.refine:
        return {"camera_extrinsics": {"applied": False, "reason": "[camera] refine = false"}}
    return {}


# =========================================================================== estimation
def estimate(
    session,
    estimator,
    *,
    in_place: bool = False,
    calibration_bands: bool = True,
    calibration_response: str = "geometry",
) -> Any:
    """Preprocess ``session`` for ``estimator`` and estimate it offline; returns the `Trajectory`.

    ``session`` is a :class:`gaitsam.session.Session` (its truth is not passed on)
    or a truth-free :class:`gaitsam.session.SessionInput`.  With ``in_place`` (a
    caller that owns ``session``), the stages change its arrays where they are for
    the estimate and put them back afterwards, bit for bit, rather than hold a
    second copy beside them (the camera refinement: 41 MB for a 10-minute trial).
    ``calibration_response`` ``"estimator"`` sizes the calibration's bands by the
    estimator's own response to calibration errors (a few more estimates of the trial:
    :func:`gaitsam.calibration.uncertainty.estimator_response_scale`), ``"geometry"`` by
    inverse geometry's (no extra estimate; wider where the estimator resists an offset).
    """
    import dataclasses

    from gaitsam.calibration.uncertainty import add_calibration_uncertainty

    if calibration_response not in ("geometry", "estimator"):
        raise ValueError(f"calibration_response {calibration_response!r}: expected 'geometry' or 'estimator'")
    data = session.input() if hasattr(session, "input") else session
    config = getattr(estimator, "config", None)
    reports = skipped_stages(config)
    with contextlib.ExitStack() as undo:
        t, c = time.perf_counter(), time.process_time()
        for stage in preprocessing_stages(config):
            data, reports[stage.name] = stage.apply(data, undo if in_place else None)
        preprocessing = {"wall_s": time.perf_counter() - t, "cpu_s": time.process_time() - c}
        trajectory = estimator.estimate(data)

        def reestimate(subject):
            other = estimator.estimate(dataclasses.replace(data, subject=subject))
            return other.t, other.q

        # Inside the stages' undo: the re-estimates see the same preprocessed data.
        trajectory, calibration = add_calibration_uncertainty(
            trajectory,
            data.subject,
            enabled=calibration_bands,
            reestimate=reestimate if calibration_response == "estimator" else None,
        )
    trajectory.diagnostics.update(reports)
    if reports:
        trajectory.diagnostics["preprocessing"] = preprocessing
    trajectory.diagnostics["calibration_uncertainty"] = calibration
    return trajectory


def latency_statistics(latencies_s: np.ndarray) -> dict:
    """Median, p95, p99 and max of per-measurement latencies, in milliseconds."""
    x = np.asarray(latencies_s, dtype=float) * 1e3
    if x.size == 0:
        return {"n": 0}
    return {
        "n": int(x.size),
        "median_ms": float(np.median(x)),
        "p95_ms": float(np.percentile(x, 95)),
        "p99_ms": float(np.percentile(x, 99)),
        "max_ms": float(x.max()),
        "mean_ms": float(x.mean()),
    }


SHOWN_COORDINATES: tuple[tuple[str, str], ...] = (
    ("hip_flexion_r", "hip flex R"),
    ("knee_angle_r", "knee flex R"),
    ("hip_flexion_l", "hip flex L"),
    ("knee_angle_l", "knee flex L"),
)
"""What :func:`follow` prints live, in clinical signs (knee flexion positive)."""


def follow(
    session, estimator, *, paced: bool, out=None, quiet: bool = False, calibration_bands: bool = True
) -> tuple[Any, dict]:
    """Feed ``session`` to ``estimator.online`` one measurement at a time, as if live.

    Prints the current estimate about once per second of session time.  Returns the
    finished trajectory and the run diagnostics (latencies, lateness).  Ctrl-C stops
    the feed; what was estimated until then is finished and returned.
    """
    from gaitsam.calibration.uncertainty import add_calibration_uncertainty
    from gaitsam.conventions import COORDINATE_INDEX, coordinates_to_display, opensim_to_clinical

    out = out or sys.stdout
    data = session.input() if hasattr(session, "input") else session
    online = estimator.online(data)
    latencies: list[float] = []
    estimate_latencies: list[float] = []
    lateness: list[float] = []
    n_estimates = 0
    t0_session = None
    wall0 = time.perf_counter()
    next_print = 0.0
    interrupted = False
    try:
        for item in data.measurement_stream():
            if t0_session is None:
                t0_session = item.t
                wall0 = time.perf_counter()
            if paced:
                wait = wall0 + (item.t - t0_session) - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                else:
                    lateness.append(-wait)
            start = time.perf_counter()
            current = online.push(item)
            latencies.append(time.perf_counter() - start)
            if current is None:
                continue
            n_estimates += 1
            estimate_latencies.append(latencies[-1])
            if not quiet and item.t - t0_session >= next_print:
                next_print += 1.0
                shown = coordinates_to_display(opensim_to_clinical(np.asarray(current.q)))
                parts = [f"{label} {shown[COORDINATE_INDEX[c]]:6.1f}°" for c, label in SHOWN_COORDINATES]
                recent = latency_statistics(np.array(estimate_latencies[-200:]))
                print(
                    f"t = {current.t:7.2f} s  " + "  ".join(parts) + f"  | p95 latency {recent['p95_ms']:.1f} ms",
                    file=out,
                    flush=True,
                )
    except KeyboardInterrupt:
        # Ctrl-C ends the live session: keep and write what was estimated so far.
        interrupted = True
        print("stopped by Ctrl-C: finishing with the measurements received so far", file=out, flush=True)
    wall = time.perf_counter() - wall0
    trajectory = online.finish()
    trajectory, calibration = add_calibration_uncertainty(trajectory, data.subject, enabled=calibration_bands)
    span = float(trajectory.t[-1] - trajectory.t[0]) if len(trajectory) > 1 else 0.0
    diag = {
        "online": {
            "paced": paced,
            "interrupted": interrupted,
            "measurements": len(latencies),
            "estimates": n_estimates,
            "latency": latency_statistics(np.array(latencies)),
            "estimate_latency": latency_statistics(np.array(estimate_latencies)),
            "late_measurements": len(lateness),
            "max_lateness_ms": float(max(lateness) * 1e3) if lateness else 0.0,
            "wall_time_s": wall,
            "real_time_factor": span / wall if wall > 0 else None,
        },
        "calibration_uncertainty": calibration,
    }
    return trajectory, diag


# =========================================================================== one session
def analyse(trajectory, session, options) -> tuple[dict | None, dict | None]:
    """Gait analysis of the estimate and, when the session has a truth, the comparison with it."""
    from gaitsam.gait import trial
    from gaitsam.trajectory import Trajectory

    def gait_of(traj, subject):
        return trial.analyse_gait(traj, subject, belt_speed=session.belt_speed, session_name=session.name)

    gait = gait_of(trajectory, session.subject) if options.gait else None
    metrics = None
    truth = getattr(session, "truth", None)
    if truth is not None and len(trajectory) >= 2:
        metrics = trial.truth_metrics(trajectory, truth, skip_s=options.skip_s)
        if options.gait:
            # A simulated truth is on the IMU clock, the estimate (and its events) on the camera clock.
            truth_gait = gait_of(
                Trajectory(t=truth.times_on_camera_clock(), q=truth.q, method="truth"),
                truth.subject if truth.subject is not None else session.subject,
            )
            metrics["stride_lengths"] = trial.stride_errors(gait["strides"], truth_gait["strides"])
            metrics["truth_gdi"] = truth_gait["gdi"]
            metrics["truth_events"] = truth_gait["events"]
    return gait, metrics


def write(
    folder,
    trajectory,
    session,
    *,
    method: str,
    session_folder=None,
    config=None,
    overrides: dict | None = None,
    estimator_config: dict | None = None,
    options=None,
    diagnostics: dict | None = None,
):
    """Analyse ``trajectory`` of ``session`` (:func:`analyse`) and write its results folder.

    The last stage of :func:`run_session`, for an estimate made elsewhere; the
    arguments are those of :func:`gaitsam.results.write_results`.
    """
    from gaitsam.checks import check_outputs
    from gaitsam.results import RunOptions, write_results

    options = options or RunOptions()
    gait, metrics = analyse(trajectory, session, options)
    # Plausibility before certification: a failing estimate is written, but flagged.
    output_checks = check_outputs(trajectory, session)
    diagnostics = {**(diagnostics or {}), "output_checks": output_checks.as_dict()}
    return write_results(
        folder,
        trajectory,
        method=method,
        session_name=session.name,
        session_folder=session_folder,
        config=config,
        overrides=overrides,
        estimator_config=estimator_config,
        options=options,
        diagnostics=diagnostics,
        gait=gait,
        metrics=metrics,
        flagged=output_checks.problems,
    )


def run_session(
    session_folder,
    method: str,
    out,
    *,
    config=None,
    overrides: dict | None = None,
    options=None,
    paced: bool = False,
    quiet: bool = True,
    stream=None,
):
    """Load a session folder, estimate it with ``method`` and write the results folder ``out``.

    Offline by default; with ``options.online`` the estimator's online form is fed the
    measurements one at a time (:func:`follow`, ``paced`` to their timestamps or back
    to back).  This is ``gaitsam run`` without the command line, and what every study
    pair does.  Returns the results folder.
    """
    from gaitsam.io.atomic import output_lock
    from gaitsam.results import check_results_destination

    # One writer per results folder, refused before any work when it is not gaitsam's.
    with output_lock(out, what="results folder"):
        check_results_destination(out)
        return _run_session(session_folder, method, out, config, overrides, options, paced, quiet, stream)


def _run_session(session_folder, method, out, config, overrides, options, paced, quiet, stream):
    from gaitsam.checks import require_estimable
    from gaitsam.estimators.registry import make_estimator
    from gaitsam.results import RunOptions, estimation_failed, estimator_config_dict
    from gaitsam.session import Session

    options = options or RunOptions()
    session = Session.load(session_folder)
    input_checks = require_estimable(session)  # refuses impossible inputs before any estimation
    estimator = make_estimator(method, config, overrides)
    if not quiet and not options.online:
        estimator.progress_stream = stream if stream is not None else sys.stdout  # windows, trial seconds
    wall, cpu = time.perf_counter(), time.process_time()
    try:
        if options.online:
            trajectory, diagnostics = follow(
                session, estimator, paced=paced, out=stream, quiet=quiet, calibration_bands=options.calibration_bands
            )
        else:
            # The session is this run's own: its markers are refined in place, then restored for the checks.
            trajectory = estimate(session, estimator, in_place=True, calibration_bands=options.calibration_bands)
            diagnostics = {}
    except (RuntimeError, ArithmeticError, ValueError, np.linalg.LinAlgError, IndexError, KeyError) as e:
        raise estimation_failed(session_folder, method, e) from e  # e.g. GTSAM's RuntimeError from a solve
    diagnostics["input_checks"] = input_checks.as_dict()
    timings = {"wall_time_s": time.perf_counter() - wall, "cpu_time_s": time.process_time() - cpu}
    span = float(trajectory.t[-1] - trajectory.t[0]) if len(trajectory) > 1 else 0.0
    timings["real_time_factor"] = span / timings["wall_time_s"] if timings["wall_time_s"] > 0 else None
    diagnostics["timings"] = timings
    if not trajectory.method:
        trajectory.method = method
    return write(
        out,
        trajectory,
        session,
        method=method,
        session_folder=session_folder,
        config=config,
        overrides=overrides,
        estimator_config=estimator_config_dict(estimator),
        options=options,
        diagnostics=diagnostics,
    )


__all__ = [
    "CameraRefinementStage",
    "analyse",
    "estimate",
    "follow",
    "latency_statistics",
    "preprocessing_stages",
    "run_session",
    "write",
]
