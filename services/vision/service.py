"""The vision service: the overhead camera and tip tracker (:class:`VisionPipeline`) on the rig's keys.

It subscribes to the plant's :class:`~shared.messages.SceneState` and publishes one
:class:`~shared.messages.CameraFrame` and one :class:`~shared.messages.TipEstimate`
per rendered frame, both stamped ``t_capture_s`` = the scene state's sim time. A frame is
rendered whole and published only while a subscriber matches the frame key (a recorder, a viewer);
otherwise only the tracker's window is rendered (the same tip measurement at 0.24x the CPU).
The pipeline and its EGL context live in the rendering thread alone; the Zenoh callbacks only store
the newest scene (real time) or queue every scene (lockstep), so the plant never waits on rendering.

* real time (default): a 60 Hz :class:`~shared.rt.DeadlineClock` renders the newest scene state;
  a host too slow for the camera rate costs frames, not lateness (``frames_dropped``,
  ``frames_late`` in the status);
* lockstep (``--lockstep``): every scene state, in order of arrival, so the frames are those of
  :func:`handover.sim.run`; publication starts once the controller's tip subscriber is matched.

Alive means producing: the liveliness token is declared once a first frame is rendered and tracked
(real time) or the pipeline is built (lockstep). A scene of the wrong size is rejected and counted
(:class:`~services.vision.scene.SceneCheck`); a rendering thread that dies sets ``failed``, withdraws
the token and exits 1. The status answers from a snapshot the loop replaces, never waiting on it.
The reasons: docs/architecture.md, "Notes on the service shells".
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from services.vision.scene import SceneCheck
from shared import keys
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.messages import CameraFrame, SceneState, TipEstimate
from shared.model_error import nominal_rig_params
from shared.rt import DeadlineClock, RealtimeReport, enter_realtime
from shared.service_io import Inbox, Ports, Presence, RejectCounter, has_subscribers

if TYPE_CHECKING:  # imported in the rendering thread, which picks the GL backend (module doc)
    from services.vision.pipeline import VisionPipeline

log = logging.getLogger("handover.vision")


@dataclass(frozen=True)
class VisionServiceConfig:
    """Typed configuration of the vision service: the run (:class:`~shared.config.RunConfig`: seed,
    camera rate, lockstep) and what only vision needs (camera imperfections: the CameraConfig defaults)."""

    run: RunConfig = DEFAULTS
    rig: str = keys.DEFAULT_RIG_NAME
    publish_frames: bool = True
    """Publish the raw camera frames (230 kB each at 320x240) besides the tip estimates, while a
    subscriber matches the frame key. Off, or with no subscriber, the pipeline renders only the
    tracker's window while it tracks the tip (the same estimates for 0.39x the CPU per frame, 1.7
    against 4.3 ms p50 in ``bench/bench_camera.py --against``:
    :class:`~services.vision.pipeline.VisionPipeline`)."""
    rt_priority: int = 60
    """SCHED_FIFO priority of the rendering thread and the Zenoh threads in real time, below the
    plant's (70) and the controller's (80): at normal priority, a busy host starved the camera (tip
    estimates 100-230 ms apart under a load average of 3-6) until the controller went safe."""
    start_delay_s: float = 0.0
    """Fault injection (tests only): sleep this long before building the pipeline, as a camera
    that is slow to come up would; 0 in every real run."""
    fail_after_frames: int | None = None
    """Fault injection (tests only): the rendering loop raises once this many frames are rendered
    (0: before the first); None in every real run."""
    render_delay_s: float = 0.0
    """Fault injection (tests only): every frame takes this much longer (s), as on a host too slow
    for the camera rate; 0 in every real run."""

    def __post_init__(self) -> None:
        if not self.start_delay_s >= 0.0:
            raise ConfigError(f"start_delay_s must be >= 0, got {self.start_delay_s}")
        if self.fail_after_frames is not None and self.fail_after_frames < 0:
            raise ConfigError(f"fail_after_frames must be >= 0 or None, got {self.fail_after_frames}")
        if not self.render_delay_s >= 0.0:
            raise ConfigError(f"render_delay_s must be >= 0, got {self.render_delay_s}")


LATE_OK_PERIODS = 0.5
"""A due frame less than this many camera periods late is rendered late; one further behind is dropped."""


class _VisionNode:
    def __init__(self, session: zenoh.Session, cfg: VisionServiceConfig) -> None:
        self.cfg = cfg
        self.rejects = RejectCounter(log)
        self.scenes: queue.SimpleQueue = queue.SimpleQueue()
        self.rt_report: RealtimeReport | None = None
        self.scene_check = SceneCheck.of_rig(nominal_rig_params(cfg.run))
        """The rig's sizes every scene must match (the model the pipeline renders is built from the same params)."""
        self.scene_inbox = Inbox(
            SceneState, self.rejects, self.scenes if cfg.run.lockstep else None, check=self.scene_check
        )
        self.ports = Ports(session, "vision", cfg.rig, lockstep=cfg.run.lockstep)
        self.ports.subscribe("scene_state", self.scene_inbox)
        self.pub_tip = self.ports.publisher("tip_estimate")
        self.pub_frame = self.ports.publisher("camera_frame")
        self.frames = 0
        self.frames_running = 0
        """Frames of a scene after ``t_0``: the plant stepping (while it waits, the scene of ``t_0`` is
        rendered at the camera's rate too: the camera's rate over the run counts these only)."""
        self.found = 0
        self.frames_dropped = 0
        self.frames_late = 0
        self.acquisitions = 0
        self.render_ms_last = float("nan")
        self.render_ms_max = 0.0
        self.status_phase = "starting"
        self.error = ""
        self.ready = threading.Event()
        """Set by the rendering thread once vision can do its job (see the module doc)."""
        self._last_xy = np.zeros(2)
        self._last_px = np.zeros(2)
        self._fixed = {
            "mode": cfg.run.clock,
            "run": cfg.run.as_dict(),
            "declared": self.ports.declared(),
            "rates_hz": {
                "camera_frame": keys.row("camera_frame").rate_hz(cfg.run),
                "tip_estimate": keys.row("tip_estimate").rate_hz(cfg.run),
            },
        }
        self._snapshot: dict = {}
        self.snapshot()

    def status(self) -> dict:
        """The newest snapshot (a dict no one changes after it is published): what the status
        queryable answers, without waiting on the rendering thread."""
        return self._snapshot

    def snapshot(self) -> None:
        """Publish the status as of now (called by the rendering thread; replacing the reference is atomic)."""
        self._snapshot = {
            **self._fixed,
            "status_phase": self.status_phase,
            "fault": self.error,
            "frames": self.frames,
            "frames_running": self.frames_running,
            "tips_found": self.found,
            "frames_dropped": self.frames_dropped,
            "frames_late": self.frames_late,
            "tracker_acquisitions": self.acquisitions,
            "realtime": self.rt_report.summary() if self.rt_report else "not requested",
            "received": {"scene_state": self.scene_inbox.received},
            "rejected": self.rejects.counts(),
            "rejected_total": self.rejects.total,
            "render_ms_last": self.render_ms_last,
            "render_ms_max": self.render_ms_max,
        }

    def render(self, pipeline: VisionPipeline, scene: SceneState) -> None:
        t0 = time.perf_counter()
        if self.cfg.render_delay_s > 0.0:
            time.sleep(self.cfg.render_delay_s)
        # whole frames only while a subscriber takes them (a window costs 0.24x, module doc)
        publish_frame = self.cfg.publish_frames and has_subscribers(self.pub_frame)
        result = pipeline.step(scene.qpos, full_frame=publish_frame)
        tip = result.tip
        if tip.found:
            self._last_xy = np.asarray(tip.p_W_tip_xy, dtype=float)
            self._last_px = np.asarray(tip.pixel, dtype=float)
            self.found += 1
        quality = float(min(max(tip.quality, 0.0), 1.0)) if tip.found else 0.0
        msg = TipEstimate(
            seq=self.frames,
            t_sim_s=scene.t_sim_s,
            p_W_tip_xy=self._last_xy,
            t_capture_s=scene.t_sim_s,
            pixel=self._last_px,
            found=bool(tip.found),
            quality=quality,
        )
        self.pub_tip.put(msg.encode())
        if publish_frame and result.frame is not None:  # publish_frame asked the pipeline for the whole frame
            frame = CameraFrame.from_image(
                result.frame, seq=self.frames, t_sim_s=scene.t_sim_s, t_capture_s=scene.t_sim_s
            )
            self.pub_frame.put(frame.encode())
        self.frames += 1
        self.frames_running += scene.t_sim_s > 0.0
        self.acquisitions = pipeline.tracker.acquisitions
        self.render_ms_last = (time.perf_counter() - t0) * 1e3
        self.render_ms_max = max(self.render_ms_max, self.render_ms_last)

    def run(self, stop: threading.Event) -> None:
        """The rendering thread: create the pipeline (GL context) here, then render until ``stop``;
        sets ``ready`` once vision can do its job (lockstep: pipeline built; real time: first frame)."""
        from services.vision.pipeline import VisionPipeline

        if self.cfg.start_delay_s > 0.0:
            log.warning("fault injection: camera start-up delayed by %.2f s (start_delay_s)", self.cfg.start_delay_s)
            if stop.wait(self.cfg.start_delay_s):
                return
        try:
            pipeline = VisionPipeline.of_run(self.cfg.run)
        except Exception as exc:  # no GL: report it as the service's fault instead of dying silently
            self.error = f"cannot create the camera: {type(exc).__name__}: {exc}"
            self.status_phase = "failed"
            self.snapshot()
            log.exception("cannot create the camera")
            stop.set()
            return
        try:
            if self.cfg.run.lockstep:
                self._run_lockstep(pipeline, stop)
            else:
                self._run_realtime(pipeline, stop)
        except Exception as exc:  # noqa: BLE001 - any death of the camera must take the service down
            self.fail(f"rendering thread failed: {type(exc).__name__}: {exc}", stop)
        finally:
            pipeline.close()

    def fail(self, reason: str, stop: threading.Event) -> None:
        """The rendering thread died: ``status_phase`` ``failed`` with ``reason`` (status), an error log line
        (the reason ``handover up`` reports), and ``stop`` so that the main thread withdraws the
        token and the process exits 1."""
        self.error = reason
        self.status_phase = "failed"
        self.snapshot()
        log.exception("%s; vision stops", reason)
        stop.set()

    def _inject_fault(self) -> None:
        """Fault injection (``fail_after_frames``): raise once that many frames are rendered."""
        n = self.cfg.fail_after_frames
        if n is not None and self.frames >= n:
            raise RuntimeError(f"fault injection: fail_after_frames={n} reached")

    def _run_lockstep(self, pipeline: VisionPipeline, stop: threading.Event) -> None:
        self.status_phase = "waiting"
        self.snapshot()
        self.ready.set()  # the first scene comes only when period 0 starts: see the module doc
        while not stop.is_set() and not has_subscribers(self.pub_tip):
            stop.wait(0.01)
        self.status_phase = "running"
        while not stop.is_set():
            self.snapshot()
            self._inject_fault()
            try:
                scene = self.scenes.get(timeout=0.1)
            except queue.Empty:
                continue
            self.render(pipeline, scene)

    def _run_realtime(self, pipeline: VisionPipeline, stop: threading.Event) -> None:
        self.status_phase = "waiting"  # for a first scene: the plant re-publishes that of t_0 while it waits
        if self.cfg.run.realtime:
            self.rt_report = enter_realtime(self.cfg.rt_priority, log)
        period_s = self.cfg.run.camera_period_s
        clock = DeadlineClock(period_s, late_ok_s=LATE_OK_PERIODS * period_s)
        clock.start()
        last_seq = -1
        while not stop.is_set():
            self.snapshot()
            self._inject_fault()
            self._wait_due(clock)
            scene, _ = self.scene_inbox.latest()
            if scene is None or scene.seq == last_seq:
                continue
            last_seq = scene.seq
            self.render(pipeline, scene)
            if not self.ready.is_set():
                if not self.found:
                    log.warning("first frame (t=%.3f s): the tracker did not find the tip", scene.t_sim_s)
                self.status_phase = "running"
                self.ready.set()

    def _wait_due(self, clock: DeadlineClock) -> None:
        """Wait for the next due frame time; count the due frames dropped (skipped by the clock)
        and served late (overran by less than LATE_OK_PERIODS)."""
        overruns, skipped = clock.overruns, clock.skipped
        clock.wait()
        self.frames_dropped += clock.skipped - skipped
        self.frames_late += clock.overruns > overruns and clock.skipped == skipped

    def undeclare(self) -> None:
        self.ports.undeclare()


def main(conf: zenoh.Config, cfg: VisionServiceConfig, stop: threading.Event | None = None) -> int:
    """Run the vision service until ``stop`` is set; returns the exit code (1 if the camera failed).

    The status queryable is declared at once, the liveliness token when the rendering thread is
    ready (module doc): "alive" means producing tip estimates."""
    stop = stop or threading.Event()
    with zenoh.open(conf) as session:
        node = _VisionNode(session, cfg)
        presence = Presence(session, "vision", cfg.rig, node.status, log, announce=False)
        renderer = threading.Thread(target=node.run, args=(stop,), name="vision-render", daemon=True)
        try:
            log.info(
                "vision starting (%s, seed %d, rig %s)",
                cfg.run.clock,
                cfg.run.seed,
                cfg.rig,
            )
            t0 = time.monotonic()
            renderer.start()
            while not stop.is_set():
                if presence.announced:
                    stop.wait(0.2)
                elif node.ready.wait(0.02):
                    presence.announce()
                    log.info(
                        "vision alive after %.2f s (%d frames rendered, %d with the tip found)",
                        time.monotonic() - t0,
                        node.frames,
                        node.found,
                    )
        finally:
            stop.set()
            renderer.join(5.0)
            presence.undeclare()
            node.undeclare()
    log.info("vision stopped after %d frames", node.frames)
    return 1 if node.status_phase == "failed" else 0
