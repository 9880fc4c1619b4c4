"""The 3D animation of a trial: skeleton, units and markers, cameras, floor and uncertainty.

One scene feeds both ``gaitsam view`` (a full-window page opened in the browser) and
the HTML report (the same page embedded in an ``<iframe srcdoc>``).  It is drawn by
MeshCat, Pinocchio's own viewer: its three.js bundle (``main.min.js``, shipped in the
``meshcat`` wheel) is inlined into the page together with the drawing commands, so
the page opens offline, from a file, with nothing fetched from the network.  MeshCat's
control panel ("Open Controls" → Animations) has play, pause and the time slider.

What is drawn, in R0 (X forward, Y up, Z right; MeshCat's own Z-up world is one fixed
rotation away):

- the segments, joint centres, units and their three markers, with the shapes of
  :func:`gaitsam.model.segment_visuals` (the URDF's ``<visual>`` elements), moved by
  forward kinematics of the estimate;
- the markers the cameras saw, as small spheres in each camera's colour, shown only in
  the frames where that camera saw them;
- each camera with a known pose as a frustum;
- the floor (y = 0) as a 0.5 m grid;
- the uncertainty: an ellipsoid of ``sigma`` standard deviations around each joint
  centre, heel and toe, from the estimate's covariance propagated through the
  position Jacobian (``Σ_p = J Σ_q Jᵀ``).
"""

from __future__ import annotations

import html
import importlib.resources
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gaitsam.conventions import SEGMENT_NAMES, matrix_to_quat

BACKGROUND_RGB = (232, 238, 246)
"""Uniform background of the 3D view (MeshCat's default is a gradient)."""

VIEW_CAMERA_OFFSET = np.array([1.1, 0.3, 1.8])
"""Where the viewer's camera starts, relative to the scene centre, in R0 (m): front
right of the subject, a little above the pelvis, looking at the centre."""
VIEW_CAMERA_FOV_DEG = 75.0
"""MeshCat's camera: a three.js ``PerspectiveCamera`` with this vertical field of view."""

UNCERTAINTY_POINTS = (
    "hip_centre_r",
    "hip_centre_l",
    "knee_centre_r",
    "knee_centre_l",
    "ankle_centre_r",
    "ankle_centre_l",
    "heel_r_point",
    "heel_l_point",
    "toe_r",
    "toe_l",
)
CAMERA_COLOURS = (0xE377C2, 0x2CA02C, 0xFF7F0E, 0x9467BD, 0x8C564B, 0x17BECF)
HIDDEN_SCALE = 1e-6
"""Scale of an observed-marker sphere in frames where its camera did not see it."""

ROOT = "/meshcat/gaitsam"
GENERATOR = "gaitsam 3D view"
"""The page's ``<meta name="generator">``: how ``gaitsam view`` knows a page it may replace."""


@dataclass
class Scene3D:
    """MeshCat drawing commands of one trial, ready to be put in a page.

    Attributes
    ----------
    commands : list of bytes
        msgpack-encoded MeshCat commands, in order.
    centre : (3,) array
        The R0 point at the view's origin (the mean pelvis position).
    camera_offset : (3,) array
        The view camera's start position relative to ``centre`` (R0, m).
    t0, duration : float
        Trial time of the animation's first frame and its length (s).
    n_frames : int
    first_pose : dict of str to (4, 4) array
        The R0 pose of each segment in the first frame (what a still page shows).
    notes : list of str
        What could not be drawn and why.
    """

    commands: list[bytes]
    centre: np.ndarray
    camera_offset: np.ndarray
    t0: float
    duration: float
    n_frames: int
    first_pose: dict[str, np.ndarray]
    notes: list[str] = field(default_factory=list)


def _rgb_int(rgba: tuple[float, ...]) -> int:
    r, g, b = (round(255 * c) for c in rgba[:3])
    return (r << 16) | (g << 8) | b


def _pack(command: Any) -> bytes:
    import umsgpack

    # Single-precision floats: half the page size, and 0.1 µm at 1 m is far below what is drawn.
    return umsgpack.packb(command.lower() if hasattr(command, "lower") else command, force_float_precision="single")


class _Commands:
    """Collects MeshCat commands (the messages its server would forward to the browser)."""

    def __init__(self) -> None:
        self.items: list[bytes] = []

    def set_object(self, path: str, geometry: Any, material: Any = None) -> None:
        from meshcat.commands import SetObject
        from meshcat.path import Path

        self.items.append(_pack(SetObject(geometry, material, Path(tuple(p for p in path.split("/") if p)))))

    def set_transform(self, path: str, T: np.ndarray) -> None:
        from meshcat.commands import SetTransform
        from meshcat.path import Path

        self.items.append(_pack(SetTransform(np.asarray(T, dtype=float), Path(tuple(p for p in path.split("/") if p)))))

    def set_property(self, path: str, key: str, value: Any) -> None:
        self.items.append(_pack({"type": "set_property", "path": path, "property": key, "value": value}))

    def set_animation(self, clips: list[dict], *, play: bool, repetitions: int) -> None:
        self.items.append(
            _pack(
                {
                    "type": "set_animation",
                    "animations": clips,
                    "options": {"play": play, "repetitions": repetitions},
                    "path": "",
                }
            )
        )


def _shape(visual: Any) -> tuple[Any, np.ndarray]:
    """MeshCat geometry of a model visual and the extra local transform it needs."""
    import meshcat.geometry as g

    extra = np.eye(4)
    if visual.shape == "box":
        return g.Box(list(visual.size)), extra
    if visual.shape == "cylinder":
        # three.js cylinders run along Y, URDF's along Z: turn Y onto Z.
        extra[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
        return g.Cylinder(visual.size[1], visual.size[0]), extra
    return g.Sphere(visual.size[0]), extra


def _track(name: str, jstype: str, times: np.ndarray, values: np.ndarray) -> dict:
    return {
        "name": f".{name}",
        "type": jstype,
        "keys": [{"time": float(t), "value": v} for t, v in zip(times.tolist(), np.asarray(values).tolist())],
    }


def _clip(path: str, tracks: list[dict]) -> dict:
    # fps 1: key times are seconds (three.js scales key times by 1 / fps).
    return {"path": path, "clip": {"fps": 1, "name": "default", "tracks": tracks}}


def _pose_tracks(times: np.ndarray, poses: np.ndarray) -> list[dict]:
    quat_wxyz = matrix_to_quat(poses[:, :3, :3])
    xyzw = np.concatenate([quat_wxyz[:, 1:], quat_wxyz[:, :1]], axis=1)
    return [
        _track("position", "vector3", times, poses[:, :3, 3]),
        _track("quaternion", "quaternion", times, xyzw),
    ]


def _frame_indices(t: np.ndarray, rate_hz: float, t_start: float | None, t_end: float | None) -> np.ndarray:
    lo = t[0] if t_start is None else t_start
    hi = t[-1] if t_end is None else t_end
    inside = np.flatnonzero((t >= lo - 1e-9) & (t <= hi + 1e-9))
    if inside.size == 0:
        raise ValueError(f"no trajectory sample between {lo:.2f} s and {hi:.2f} s (trial {t[0]:.2f}–{t[-1]:.2f} s)")
    native = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else rate_hz
    step = max(1, round(native / rate_hz))
    return inside[::step]


def position_covariances(model: Any, Q: np.ndarray, Q_cov: np.ndarray, frame: str) -> np.ndarray:
    """``(N, 3, 3)`` covariance of a frame origin's world position, ``J Σ_q Jᵀ``."""
    out = np.empty((Q.shape[0], 3, 3))
    for k, (q, cov) in enumerate(zip(Q, Q_cov)):
        J = model.frame_jacobian(q, frame, reference="world_aligned")[:3]
        out[k] = J @ cov @ J.T
    return out


def _ellipsoid_tracks(times: np.ndarray, centres: np.ndarray, covariances: np.ndarray, sigma: float) -> list[dict]:
    eigval, eigvec = np.linalg.eigh(covariances)
    eigvec = np.where(np.linalg.det(eigvec)[:, None, None] < 0, eigvec * np.array([1.0, 1.0, -1.0]), eigvec)
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    poses[:, :3, :3] = eigvec
    poses[:, :3, 3] = centres
    scale = sigma * np.sqrt(np.maximum(eigval, 0.0)) + 1e-5
    return [*_pose_tracks(times, poses), _track("scale", "vector3", times, scale)]


def _floor(commands: _Commands, centre: np.ndarray, half: float = 3.0, step: float = 0.5) -> None:
    import meshcat.geometry as g

    ticks = np.arange(-half, half + 1e-9, step)
    x0, z0 = np.round(centre[0] / step) * step, np.round(centre[2] / step) * step
    segments = []
    for d in ticks:
        segments += [[x0 + d, 0.0, z0 - half], [x0 + d, 0.0, z0 + half]]
        segments += [[x0 - half, 0.0, z0 + d], [x0 + half, 0.0, z0 + d]]
    points = np.asarray(segments, dtype=np.float32).T
    commands.set_object(f"{ROOT}/floor", g.LineSegments(g.PointsGeometry(points), g.LineBasicMaterial(color=0x8A8F98)))


def _camera_frustum(commands: _Commands, name: str, w_T_camera: np.ndarray, colour: int) -> None:
    import meshcat.geometry as g

    # OpenCV camera frame: Z along the optical axis, X right, Y down in the image.
    depth, half_w, half_h = 0.35, 0.22, 0.16
    corners = np.array(
        [[-half_w, -half_h, depth], [half_w, -half_h, depth], [half_w, half_h, depth], [-half_w, half_h, depth]]
    )
    segments = []
    for k in range(4):
        segments += [[0.0, 0.0, 0.0], corners[k], corners[k], corners[(k + 1) % 4]]
    segments += [[-0.06, -half_h - 0.05, depth], [0.06, -half_h - 0.05, depth]]  # "up" tick
    points = np.asarray(segments, dtype=np.float32).T
    path = f"{ROOT}/cameras/{name}"
    commands.set_object(path, g.LineSegments(g.PointsGeometry(points), g.LineBasicMaterial(color=colour)))
    commands.set_transform(path, w_T_camera)


def build_scene(
    trajectory: Any,
    subject: Any,
    session: Any | None = None,
    *,
    rate_hz: float = 30.0,
    t_start: float | None = None,
    t_end: float | None = None,
    sigma: float = 2.0,
    play: bool = True,
) -> Scene3D:
    """The MeshCat scene of a trajectory.

    Parameters
    ----------
    trajectory : Trajectory
        The estimate (its ``q_cov``, when present, gives the uncertainty ellipsoids).
    subject : Subject
        The calibrated subject (the model that is drawn).
    session : Session, optional
        For the observed markers and the camera poses.
    rate_hz : float
        Animation frame rate (the trajectory's samples are subsampled, never interpolated).
    t_start, t_end : float, optional
        Trial times to animate (default: all).
    sigma : float
        Size of the uncertainty ellipsoids in standard deviations.
    play : bool
        Start playing (looping) when the page opens.
    """
    import meshcat.geometry as g

    from gaitsam.model import LowerLimbModel

    model = LowerLimbModel(subject)
    index = _frame_indices(trajectory.t, rate_hz, t_start, t_end)
    t = trajectory.t[index]
    Q = trajectory.q[index]
    times = t - t[0]
    notes: list[str] = []
    commands = _Commands()

    segments = {s: model.frame_poses_batch(Q, s) for s in SEGMENT_NAMES}
    centre = segments["pelvis"][:, :3, 3].mean(axis=0)
    centre[1] = max(centre[1] * 0.6, 0.3)  # between the pelvis and the floor: the whole body in view

    # The page: plain background, MeshCat's grid and axes replaced by the R0 floor.
    commands.set_property("/Background", "visible", False)  # the page's own plain colour shows through
    commands.set_property("/Grid", "visible", False)
    commands.set_property("/Axes", "visible", False)
    root = np.eye(4)
    root[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]  # R0 (Y up) -> MeshCat (Z up)
    root[:3, 3] = -root[:3, :3] @ centre
    commands.set_transform(ROOT, root)
    # The camera node's parent is rotated so that its coordinates are R0's axes.
    commands.set_property("/Cameras/default/rotated/<object>", "position", VIEW_CAMERA_OFFSET.tolist())
    _floor(commands, centre)

    clips: list[dict] = []
    for visual in model.visuals():
        segment, frame_T = model.segment_of_frame(visual.frame)
        geometry, extra = _shape(visual)
        material = g.MeshLambertMaterial(color=_rgb_int(visual.rgba), opacity=visual.rgba[3])
        path = f"{ROOT}/segments/{segment}/{visual.name}"
        commands.set_object(path, geometry, material)
        commands.set_transform(path, frame_T @ visual.frame_T_visual @ extra)
    for segment, poses in segments.items():
        path = f"{ROOT}/segments/{segment}"
        commands.set_transform(path, poses[0])
        clips.append(_clip(path, _pose_tracks(times, poses)))

    if trajectory.q_cov is not None:
        sphere_material = g.MeshLambertMaterial(color=0xF2B134, opacity=0.45)
        for point in UNCERTAINTY_POINTS:
            path = f"{ROOT}/uncertainty/{point}"
            centres = model.frame_poses_batch(Q, point)[:, :3, 3]
            cov = position_covariances(model, Q, trajectory.q_cov[index], point)
            commands.set_object(path, g.Sphere(1.0), sphere_material)
            tracks = _ellipsoid_tracks(times, centres, cov, sigma)
            clips.append(_clip(path, tracks))
    else:
        notes.append(f"{trajectory.method or 'this estimate'} has no covariance: no uncertainty ellipsoids")

    if session is not None:
        _observed_markers(commands, clips, session, t, times)
        posed = {name: T for name, T in session.cameras.items() if T is not None}
        for k, (name, T) in enumerate(posed.items()):
            _camera_frustum(commands, name, T, CAMERA_COLOURS[k % len(CAMERA_COLOURS)])
        unposed = sorted(set(session.cameras) - set(posed))
        if unposed:
            notes.append(f"cameras without a pose in session.toml are not drawn: {', '.join(unposed)}")
    else:
        notes.append("no session: observed markers and cameras are not drawn")

    if len(times) > 1:
        commands.set_animation(clips, play=play, repetitions=1_000_000)
    return Scene3D(
        commands=commands.items,
        centre=centre,
        camera_offset=VIEW_CAMERA_OFFSET.copy(),
        t0=float(t[0]),
        duration=float(times[-1]),
        n_frames=len(times),
        first_pose={s: p[0] for s, p in segments.items()},
        notes=notes,
    )


def _observed_markers(commands: _Commands, clips: list[dict], session: Any, t: np.ndarray, times: np.ndarray) -> None:
    import meshcat.geometry as g

    obs = session.markers
    cameras = obs.camera_names()
    rates = []
    for camera in cameras:
        frame_t = np.unique(obs.t[obs.camera == camera])
        if frame_t.size > 1:
            rates.append(float(np.median(np.diff(frame_t))))
    tolerance = 0.6 * min(rates) if rates else 0.02
    geometry = g.Sphere(0.012)
    for k, camera in enumerate(cameras):
        material = g.MeshLambertMaterial(color=CAMERA_COLOURS[k % len(CAMERA_COLOURS)])
        for unit in session.unit_names:
            for role in ("central", "left", "right"):
                rows = obs.select((obs.camera == camera) & (obs.unit == unit) & (obs.role == role))
                if not len(rows):
                    continue
                j = np.clip(np.searchsorted(rows.t, t), 1, len(rows) - 1) if len(rows) > 1 else np.zeros(t.size, int)
                if len(rows) > 1:
                    j = np.where(np.abs(rows.t[j - 1] - t) < np.abs(rows.t[j] - t), j - 1, j)
                seen = np.abs(rows.t[j] - t) <= tolerance
                path = f"{ROOT}/observed/{camera}/{unit}_{role}"
                commands.set_object(path, geometry, material)
                scale = np.where(seen[:, None], 1.0, HIDDEN_SCALE) * np.ones((t.size, 3))
                clips.append(
                    _clip(
                        path,
                        [
                            _track("position", "vector3", times, rows.position[j]),
                            _track("scale", "vector3", times, scale),
                        ],
                    )
                )


def _meshcat_js() -> str:
    bundle = importlib.resources.files("meshcat") / "viewer" / "dist" / "main.min.js"
    return bundle.read_text(encoding="utf-8")


def scene_html(scene: Scene3D, *, title: str = "gaitsam 3D view", legend: str = "") -> str:
    """A standalone page with the viewer's script inlined: it opens offline from a file."""
    import base64

    # Each command is a msgpack blob decoded by the viewer, in order (as its server would send them).
    blobs = ",".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in scene.commands)
    note = "".join(f"<div>{html.escape(n)}</div>" for n in scene.notes)
    legend_html = (
        f"<div id='gaitsam-legend'><b>{html.escape(title)}</b><br>{legend}"
        f"<br>time 0 = trial time {scene.t0:.2f} s; {scene.duration:.1f} s, {scene.n_frames} frames. "
        "Controls → Animations: play, pause, time slider.{note}</div>"
    ).replace("{note}", note)
    script = _meshcat_js().replace("</script", "<\\/script")
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><meta name="generator" content="{GENERATOR}"><title>{html.escape(title)}</title>
<style>
body {{ margin: 0; background: rgb{BACKGROUND_RGB}; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#gaitsam-legend {{ position: absolute; left: 8px; bottom: 8px; max-width: 46%; font: 12px sans-serif;
  color: #222; background: rgba(255, 255, 255, 0.8); padding: 4px 8px; border-radius: 4px; }}
</style></head>
<body><div id="meshcat-pane"></div>{legend_html}
<script>{script}</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
var blobs = [{blobs}];
for (var i = 0; i < blobs.length; i++) {{
  var raw = atob(blobs[i]);
  var bytes = new Uint8Array(raw.length);
  for (var k = 0; k < raw.length; k++) bytes[k] = raw.charCodeAt(k);
  viewer.handle_command_bytearray(bytes);
}}
// The Animations folder (play, pause, time slider) in view from the start; the scene tree folded.
viewer.gui.open();
viewer.gui.__folders["Scene"].close();
</script></body></html>
"""


def legend_text(subject_name: str, method: str, sigma: float, has_covariance: bool) -> str:
    """The legend under the view: what the colours and shapes mean."""
    parts = [
        f"{html.escape(method)} on subject {html.escape(subject_name)}: right leg blue, left red; units blue "
        "with their three markers; coloured dots: markers the cameras saw (one colour per camera, frustums alike)."
    ]
    if has_covariance:
        parts.append(f"Yellow ellipsoids: {sigma:g}σ of the joint-centre, heel and toe positions.")
    return " ".join(parts)


def iframe(page: str, *, height: int = 520, element_id: str = "animation3d") -> str:
    """The page embedded in a report: an ``<iframe srcdoc>`` (still one self-contained file)."""
    srcdoc = page.replace("&", "&amp;").replace('"', "&quot;")
    return (
        f'<iframe id="{element_id}" title="3D animation" srcdoc="{srcdoc}" '
        f'style="width: 100%; height: {height}px; border: 1px solid #ccc;"></iframe>'
    )


def project_to_pixels(point_r0: np.ndarray, scene: Scene3D, width: int, height: int) -> tuple[float, float]:
    """Pixel (x right, y down) where a R0 point appears in the view's starting camera.

    The camera looks from ``centre + camera_offset`` at ``centre`` with Y up (MeshCat's
    orbit controls), with a vertical field of view of :data:`VIEW_CAMERA_FOV_DEG`.
    """
    eye = scene.centre + scene.camera_offset
    forward = (scene.centre - eye) / np.linalg.norm(scene.centre - eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = np.asarray(point_r0, dtype=float) - eye
    z = d @ forward
    f = 0.5 * height / np.tan(np.deg2rad(VIEW_CAMERA_FOV_DEG) / 2.0)
    return width / 2.0 + f * (d @ right) / z, height / 2.0 - f * (d @ up) / z
