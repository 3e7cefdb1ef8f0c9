"""What each rig message becomes in the viewer: entity paths, the blueprint, and :class:`Drawer`.

Every entity is on the ``sim_time`` timeline (s of sim time, the rig's one clock), so a live rig and a
replayed recording look the same. Entity paths (:data:`PATHS`):

* ``world/<body>``: each body's pose (``Transform3D`` from the plant's ``SceneState.qpos``, or a
  simulate recording's per-tick ``qpos``), its geoms below it as static shapes built from the MuJoCo
  model (:mod:`shared.geoms`);
* ``camera/image``: vision's frames (JPEG-compressed for the browser); ``camera/image/tip``: the
  tracker's estimate (``TipEstimate.pixel``); ``camera/image/predicted``: where the tracker expected
  it, the constant-velocity step its window follows (:meth:`services.vision.tracker.TipTracker.predicted_window`),
  recomputed from the two estimates before;
* ``plots/rho/*``: rho1, rho2; ``plots/force/*``: |f_int| (``f_1 - rho_1 (f_1 + f_2)``, horizontal) of the
  measured hand forces (the plant's ``eval/ground_truth``, a tool may read it; a simulate recording's
  ``f_int_xy``) and of the commanded ones (``controller/state``: ~0 by the DBF's construction), and the
  paper's 4 N bound; ``plots/theta/*``: the
  controller's tilt estimate (deg); ``plots/timing/*``: deadline lateness and compute per tick (us),
  ``plots/tip_age/ms``: tip age per tick (ms);
* ``events``: phase changes, safe states and faults, the plant's watchdog, grip changes (the swap of hands).

``rerun`` is imported here: this module is loaded only by ``handover view`` (the ``[view]`` extra).
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from handover.view.events import RigEvents, internal_force_N
from shared.geoms import BodyPoser, GeomShape, frame_name, geom_shapes, posed_bodies, rig_model
from shared.messages import (
    CameraFrame,
    ControllerState,
    ControllerTiming,
    GripStatus,
    GroundTruth,
    Message,
    PlantFault,
    SceneState,
    TipEstimate,
)
from shared.paper import INTERNAL_FORCE_BOUND_N
from shared.rig import DEFAULT_PARAMS, RigParams

TIMELINE = "sim_time"
PATHS: dict[str, str] = {
    "world": "world",
    "image": "camera/image",
    "tip": "camera/image/tip",
    "predicted": "camera/image/predicted",
    "rho1": "plots/rho/rho1",
    "rho2": "plots/rho/rho2",
    "f_int": "plots/force/f_int_N",
    "f_int_cmd": "plots/force/f_int_commanded_N",
    "f_bound": "plots/force/paper_bound_4N",
    "theta_x": "plots/theta/x_deg",
    "theta_y": "plots/theta/y_deg",
    "lateness": "plots/timing/lateness_us",
    "compute": "plots/timing/compute_us",
    "tip_age": "plots/tip_age/ms",
    "events": "events",
}
"""Every entity the view logs (see the module docstring)."""
JPEG_QUALITY = 80
START_UP_TICKS = 30
"""Timing of the first batch of ticks is not plotted: the controller's start-up (its first tick's compute
is ~200 ms) would flatten the plot; ``handover report timing`` has every tick."""
TIP_DRAW_INTERVAL_S = 1.0 / 20.0
"""Tip overlays drawn at most at 20 Hz of sim time (the camera's frames are drawn at 10 Hz)."""


def blueprint() -> rrb.Blueprint:
    """The layout: the 3D scene and the camera on the left, the plots and the event log on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="rig"),
                rrb.Spatial2DView(origin="camera", name="camera"),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="plots/rho", name="rho1, rho2"),
                rrb.TimeSeriesView(origin="plots/force", name="internal force (N)"),
                rrb.TimeSeriesView(origin="plots/theta", name="theta estimate (deg)"),
                rrb.TimeSeriesView(origin="plots/timing", name="lateness, compute (us)"),
                rrb.TimeSeriesView(origin="plots/tip_age", name="tip age (ms)"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIMELINE),
        collapse_panels=True,
    )


def _xyzw(quat_wxyz: np.ndarray) -> rr.Quaternion:
    w, x, y, z = (float(v) for v in quat_wxyz)
    return rr.Quaternion(xyzw=[x, y, z, w])


def shape_archetype(s: GeomShape) -> rr.AsComponents:
    """The rerun archetype of one geom, centred on its own frame (MuJoCo sizes, see :mod:`geoms`)."""
    color = [np.clip(s.rgba, 0.0, 1.0).tolist()]
    sx, sy, sz = (float(v) for v in s.size)
    if s.kind == "box":
        return rr.Boxes3D(half_sizes=[[sx, sy, sz]], colors=color, fill_mode="solid")
    if s.kind == "plane":
        return rr.Boxes3D(half_sizes=[[sx, sy, 1e-3]], centers=[[0.0, 0.0, -1e-3]], colors=color, fill_mode="solid")
    if s.kind == "sphere":
        return rr.Ellipsoids3D(half_sizes=[[sx, sx, sx]], colors=color, fill_mode="solid")
    if s.kind == "ellipsoid":
        return rr.Ellipsoids3D(half_sizes=[[sx, sy, sz]], colors=color, fill_mode="solid")
    if s.kind == "capsule":  # rerun's capsule runs from its origin along +z: start it at -half length
        return rr.Capsules3D(lengths=[2 * sy], radii=[sx], translations=[[0.0, 0.0, -sy]], colors=color)
    if s.kind == "cylinder":
        return rr.Cylinders3D(lengths=[2 * sy], radii=[sx], colors=color, fill_mode="solid")
    vertices, faces = s.mesh()
    return rr.Mesh3D(vertex_positions=vertices, triangle_indices=faces, albedo_factor=color[0])


class Drawer:
    """Logs rig messages to one recording stream ``rec`` (see the module docstring for the paths).

    Call :meth:`setup` once (the static geometry and the plot styles), then the message methods in
    any order; each sets the ``sim_time`` of what it logs. ``counts`` says what was logged per kind.
    The events come from :class:`~handover.view.events.RigEvents` (its state: last phase, fault,
    watchdog, grips, rho); the drawer keeps the two last tip
    pixels for the prediction.
    """

    def __init__(self, rec: rr.RecordingStream, period_s: float, params: RigParams = DEFAULT_PARAMS) -> None:
        self.rec = rec
        self.period_s = period_s
        model = rig_model(params)
        self.shapes = geom_shapes(model)
        self.poser = BodyPoser(model, tuple(b for b in posed_bodies(self.shapes) if b != "world"))
        self.counts: dict[str, int] = {}
        self.rig_events = RigEvents()
        self._pixels: list[np.ndarray] = []
        self._series: dict[str, tuple[list[float], list[float]]] = {}
        self._scene_t: list[float] = []
        self._scene_p: list[np.ndarray] = []
        self._scene_q: list[np.ndarray] = []
        self._last_tip_drawn_s = -1e9

    def _count(self, kind: str, n: int = 1) -> None:
        self.counts[kind] = self.counts.get(kind, 0) + n

    def _scalar(self, name: str, t_s: float, value: float) -> None:
        times, values = self._series.setdefault(PATHS[name], ([], []))
        times.append(t_s)
        values.append(value)

    def flush(self) -> None:
        """Send the buffered time series and body poses, one column batch per entity (far cheaper for
        the viewer to take in than one row per sample); the feed calls it once per drawing step."""
        for path, (times, values) in self._series.items():
            if times:
                self.rec.send_columns(
                    path,
                    indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times))],
                    columns=rr.Scalars.columns(scalars=np.asarray(values)),
                )
        self._series = {}
        if self._scene_t:
            scene_times = [rr.TimeColumn(TIMELINE, duration=np.asarray(self._scene_t))]
            p, q = np.stack(self._scene_p), np.stack(self._scene_q)  # (n, bodies, 3), (n, bodies, 4)
            for i, body in enumerate(self.poser.bodies):
                self.rec.send_columns(
                    f"{PATHS['world']}/{frame_name(body)}",
                    indexes=scene_times,
                    columns=rr.Transform3D.columns(translation=p[:, i], quaternion=q[:, i]),
                )
            self._scene_t, self._scene_p, self._scene_q = [], [], []

    def _at(self, t_s: float) -> None:
        self.rec.set_time(TIMELINE, duration=float(t_s))

    def setup(self) -> None:
        """Static content: every geom under its body (pose in the body), the series' names and colours."""
        rec = self.rec
        rec.log(PATHS["world"], rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for i, s in enumerate(self.shapes):
            path = f"{PATHS['world']}/{frame_name(s.body)}/{i:02d}_{frame_name(s.name)}"
            rec.log(path, rr.Transform3D(translation=s.pos_B, quaternion=_xyzw(s.quat_B)), static=True)
            rec.log(path, shape_archetype(s), static=True)
        styles = {
            "rho1": ([0, 114, 178], "rho1"),
            "rho2": ([213, 94, 0], "rho2"),
            "f_int": ([0, 158, 115], "|f_int| measured"),
            "f_int_cmd": ([150, 150, 150], "|f_int| commanded"),
            "f_bound": ([200, 0, 0], "paper bound 4 N"),
            "theta_x": ([0, 114, 178], "theta x"),
            "theta_y": ([213, 94, 0], "theta y"),
            "lateness": ([204, 121, 167], "lateness"),
            "compute": ([86, 180, 233], "compute"),
            "tip_age": ([230, 159, 0], "tip age"),
        }
        for name, (color, label) in styles.items():
            rec.log(PATHS[name], rr.SeriesLines(colors=[color], names=[label]), static=True)

    def scene(self, t_s: float, qpos: np.ndarray) -> None:
        """Every body's pose for ``qpos`` (nq,) at sim time ``t_s``, buffered (:meth:`flush`)."""
        p_W, q_W = self.poser(qpos)
        self._scene_t.append(t_s)
        self._scene_p.append(p_W)
        self._scene_q.append(q_W[:, [1, 2, 3, 0]])  # (w, x, y, z) -> rerun's (x, y, z, w)
        self._count("scene")

    def frame(self, msg: CameraFrame) -> None:
        """One camera frame at its capture time (JPEG for the browser; mono8 as is)."""
        self._at(msg.t_capture_s)
        img = msg.image()
        if msg.encoding == "bgr8":
            img = img[:, :, ::-1]
        image = rr.Image(img, color_model="L" if msg.encoding == "mono8" else "RGB")
        self.rec.log(PATHS["image"], image.compress(jpeg_quality=JPEG_QUALITY))
        self._count("frame")

    def tip(self, msg: TipEstimate) -> None:
        """The estimate (green) and the position predicted from the two before it (yellow), at capture
        time; drawn at most every :data:`TIP_DRAW_INTERVAL_S` (the prediction follows every estimate)."""
        predicted = 2.0 * self._pixels[1] - self._pixels[0] if len(self._pixels) == 2 else None
        self._pixels = ([*self._pixels, np.array(msg.pixel)])[-2:] if msg.found else []
        if msg.t_capture_s - self._last_tip_drawn_s < TIP_DRAW_INTERVAL_S and msg.t_capture_s >= self._last_tip_drawn_s:
            return
        self._last_tip_drawn_s = msg.t_capture_s
        self._at(msg.t_capture_s)
        if predicted is not None:
            self.rec.log(PATHS["predicted"], rr.Points2D([predicted], radii=6.0, colors=[[255, 210, 0]]))
        if msg.found:
            self.rec.log(PATHS["tip"], rr.Points2D([msg.pixel], radii=4.0, colors=[[0, 220, 90]]))
        else:
            self.rec.log(PATHS["tip"], rr.Clear(recursive=False))
        self._count("tip")

    def state(self, msg: ControllerState) -> None:
        """rho, internal force and its bound, theta estimate (buffered, :meth:`flush`); phase and fault
        changes as events."""
        t = msg.t_sim_s
        self._scalar("rho1", t, float(msg.rho[0]))
        self._scalar("rho2", t, float(msg.rho[1]))
        self._scalar("f_int_cmd", t, internal_force_N(msg.f_W_hand, msg.rho))
        self._scalar("f_bound", t, INTERNAL_FORCE_BOUND_N)
        self._scalar("theta_x", t, float(np.degrees(msg.theta_hat[0])))
        self._scalar("theta_y", t, float(np.degrees(msg.theta_hat[1])))
        self._events(t, msg)
        self._count("state")

    def ground_truth(self, msg: GroundTruth) -> None:
        """The measured internal force: the plant's hand forces on the base (evaluation key) with the
        controller's latest rho, while both grippers are closed (as the paper measures it)."""
        f_int = self.rig_events.internal_force(msg)
        if f_int is not None:
            self.internal_force(msg.t_sim_s, f_int)

    def internal_force(self, t_s: float, f_int_N: float) -> None:
        """One measured |f_int| (N) at sim time ``t_s`` (buffered, :meth:`flush`)."""
        self._scalar("f_int", t_s, f_int_N)
        self._count("f_int")

    def timing(self, msg: ControllerTiming) -> None:
        """One batch of per-tick timing on the ticks' sim times (tick x period), buffered (:meth:`flush`)."""
        keep = np.asarray(msg.tick) >= START_UP_TICKS
        times = (np.asarray(msg.tick, dtype=np.float64)[keep] * self.period_s).tolist()
        for name, values in (("lateness", msg.lateness_us), ("compute", msg.compute_us), ("tip_age", msg.tip_age_ms)):
            buf_t, buf_v = self._series.setdefault(PATHS[name], ([], []))
            buf_t.extend(times)
            buf_v.extend(np.asarray(values, dtype=np.float64)[keep].tolist())
        self._events(msg.t_sim_s, msg)
        self._count("timing")

    def plant_fault(self, msg: PlantFault) -> None:
        """The plant's watchdog engaging or releasing, as an event."""
        self._events(msg.t_sim_s, msg)
        self._count("plant_fault")

    def grip(self, msg: GripStatus) -> None:
        """A gripper closing or opening (the swap of hands), or a refused request, as an event."""
        self._events(msg.t_sim_s, msg)
        self._count("grip")

    def _events(self, t_s: float, msg: Message) -> None:
        """The events ``msg`` shows (:class:`~handover.view.events.RigEvents`), each at ``t_s``."""
        events = self.rig_events.of(msg)
        if events:
            self._at(t_s)
        for text, level in events:
            self.event(text, level)

    def event(self, text: str, level: str) -> None:
        """One line of the event log at the current time."""
        self.rec.log(PATHS["events"], rr.TextLog(text, level=level))
        self._count("event")

    def draw(self, row: str, msg: Message) -> None:
        """Draw one decoded message by its type (``row``, the wiring row it came on, unused but logged)."""
        if isinstance(msg, SceneState):
            self.scene(msg.t_sim_s, msg.qpos)
        elif isinstance(msg, CameraFrame):
            self.frame(msg)
        elif isinstance(msg, TipEstimate):
            self.tip(msg)
        elif isinstance(msg, ControllerState):
            self.state(msg)
        elif isinstance(msg, ControllerTiming):
            self.timing(msg)
        elif isinstance(msg, GroundTruth):
            self.ground_truth(msg)
        elif isinstance(msg, PlantFault):
            self.plant_fault(msg)
        elif isinstance(msg, GripStatus):
            self.grip(msg)
        else:
            self._count(f"ignored:{row}")
