"""The three services as separate processes on loopback Zenoh (real time): malformed payloads on
every subscribed key are rejected and counted while control goes on; killing the controller
engages the plant's watchdog, which holds the arms; a vision service slow to come up (the
``--start-delay-s`` fault-injection knob) holds the start of physics until its first frame, or,
later than the controller's ``--start-timeout``, is a start-up fault naming the missing input.

Hermetic: ports and rig chosen here, multicast scouting off, waits on liveliness and on first
messages (bounded by generous deadlines that only fire on failure), every process stopped.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import queue
import sys
import threading
import time
from collections.abc import Iterator
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, session_args, tool_config, unique_rig

from services.controller.service import EXIT_START_FAULT
from services.vision.scene import SceneCheck
from shared import keys
from shared.arms import ARMS
from shared.config import DEFAULTS, PHYSICS_STEP_S
from shared.errors import MessageError
from shared.messages import (
    PROCESS_EPOCH,
    ControllerState,
    GripCommand,
    GroundTruth,
    JointState,
    PlantFault,
    SceneState,
    TipEstimate,
    TorqueCommand,
)
from shared.processes import CORE_SERVICES as SERVICES  # the services a run without --standby starts
from shared.rig import DEFAULT_PARAMS
from shared.service_io import AliveWatcher, Inbox, RejectCounter, query_status

pytestmark = pytest.mark.live

ENV = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
START_TIMEOUT_S = 90.0
"""Deadline for the services to come up (model building, EGL) on a loaded 2-core VM."""
EVENT_TIMEOUT_S = 30.0

# every key each service subscribes to (wiring table), per service
SUBSCRIBED = {
    "plant": [keys.key("torque_cmd", "{rig}", a) for a in ARMS] + [keys.key("grip_cmd", "{rig}", a) for a in ARMS],
    "vision": [keys.key("scene_state", "{rig}")],
    "controller": [keys.key("period_state", "{rig}")]
    + [keys.key("grip_status", "{rig}", a) for a in ARMS]
    + [keys.key("tip_estimate", "{rig}"), keys.key("plant_fault", "{rig}")],
}
GARBAGE = (
    b"\xc1 not msgpack",
    msgpack.packb([1, 2, 3]),
    msgpack.packb({"type": "JointState", "schema": 999}),
)


def _cmd(service: str, base: int, rig: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "handover.cli", service, *session_args(base, rig), *extra]


def _start_all(procs: ProcessGroup, base: int, rig: str) -> None:
    procs.start("plant", _cmd("plant", base, rig), ENV)
    procs.start("vision", _cmd("vision", base, rig), ENV)
    procs.start("controller", _cmd("controller", base, rig), ENV)


def _wait(q: queue.SimpleQueue, pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            msg = q.get(timeout=0.5)
        except queue.Empty:
            continue
        if pred(msg):
            return msg
    raise AssertionError(f"timed out waiting for {what}")


def _wait_status(session, service: str, rig: str, pred, timeout_s: float, what: str) -> dict:
    """Query the status until ``pred(status)`` holds (each query waits for its answer)."""
    deadline = time.monotonic() + timeout_s
    st: dict = {}
    while time.monotonic() < deadline:
        st = query_status(session, service, rig, timeout_s=2.0)
        if pred(st):
            return st
    raise AssertionError(f"timed out waiting for {what}; last status {st}")


def test_malformed_payloads_rejected_and_counted_while_controlling(tmp_path):
    base, rig = free_port_block(3), unique_rig()
    rejects = RejectCounter(logging.getLogger("test"))
    states: queue.SimpleQueue = queue.SimpleQueue()
    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        state_sub = Inbox(ControllerState, rejects, states).subscribe(session, keys.key("controller_state", rig))
        sniffed = _Sniffed(rejects)
        sniffers = [
            sniffed.tip.subscribe(session, keys.key("tip_estimate", rig)),
            session.declare_subscriber(keys.key("period_state", rig), sniffed.on_period),
        ]
        watcher = AliveWatcher(session, rig)
        _start_all(procs, base, rig)
        assert watcher.wait_alive(SERVICES, START_TIMEOUT_S), watcher.alive()
        before = _wait(states, lambda m: m.k > 30, START_TIMEOUT_S, "the controller controlling")
        for key_list in SUBSCRIBED.values():
            for key_expr in key_list:
                k = key_expr.replace("{rig}", rig)
                for payload in GARBAGE:
                    session.put(k, payload)
        for service, key_list in SUBSCRIBED.items():
            expected = {k.replace("{rig}", rig): len(GARBAGE) for k in key_list}
            st = _wait_status(
                session,
                service,
                rig,
                lambda s, expected=expected: all(s["rejected"].get(k, 0) >= n for k, n in expected.items()),
                EVENT_TIMEOUT_S,
                f"{service} to count the rejects",
            )
            for k, n in expected.items():
                assert st["rejected"][k] == n, (service, k, st["rejected"])
            assert st["rejected_total"] == sum(expected.values())
        # still controlling: the controller's period index advances after the garbage, the plant
        # keeps receiving torque commands
        plant_before = query_status(session, "plant", rig)["received"]["torque_cmd"]
        after = _wait(states, lambda m: m.k > before.k + 100, EVENT_TIMEOUT_S, "the controller to go on")
        assert after.k > before.k + 100
        plant_after = _wait_status(
            session,
            "plant",
            rig,
            lambda s: s["received"]["torque_cmd"] > plant_before + 20,
            EVENT_TIMEOUT_S,
            "the plant to keep receiving torques",
        )
        assert plant_after["rejected_total"] == 4 * len(GARBAGE)
        # a forged pair of the hostile tester (1e6 N m for period 2**62), and one far in the past:
        # refused and counted by the plant's window, never held; the real controller keeps control
        for forged_k in (2**62, 0):
            for arm in ARMS:
                session.put(
                    keys.key("torque_cmd", rig, arm),
                    TorqueCommand(seq=0, t_sim_s=0.0, arm=arm, k=forged_k, tau=np.full(6, 1e6)).encode(),
                )
        pairs_before = plant_after["torque_pairs_applied"]
        forged = _wait_status(
            session,
            "plant",
            rig,
            lambda s: s["rejected_window"] >= 4,
            EVENT_TIMEOUT_S,
            "the plant to refuse the forged commands",
        )
        assert forged["rejected_window"] == 4 and forged["rejected_epoch"] == 0
        _wait_status(
            session,
            "plant",
            rig,
            lambda s: s["torque_pairs_applied"] > pairs_before + 50,
            EVENT_TIMEOUT_S,
            "the real controller's pairs to go on switching in",
        )
        assert not query_status(session, "plant", rig)["watchdog_engaged"]
        # the hostile tester's release of arm 1, the hand that holds the base (issue 10): not of the
        # controller epoch the plant is bound to, so refused and counted, never executed
        session.put(
            keys.key("grip_cmd", rig, ARMS[0]),
            GripCommand(seq=0, t_sim_s=0.0, arm=ARMS[0], close=False, request_id=1).encode(),
        )
        refused = _wait_status(
            session,
            "plant",
            rig,
            lambda s: s["rejected_grip_epoch"] >= 1,
            EVENT_TIMEOUT_S,
            "the plant to refuse the forged release",
        )
        assert refused["rejected_grip_epoch"] == 1 and refused["grip_closed"][0] is True
        assert query_status(session, "controller", rig)["fault"] == ""
        _forge_tips_replay_a_period_and_send_a_short_scene(session, rig, sniffed)
        for name in SERVICES:
            assert procs.procs[name].running(), name
        state_sub.undeclare()
        watcher.undeclare()
        for sub in sniffers:
            sub.undeclare()
        for name in ("controller", "vision", "plant"):
            assert procs.stop(name) == 0, f"{name} did not exit cleanly on SIGTERM"


class _Sniffed:
    """What a hostile tester on the open rig overhears: the newest tip estimate (vision's run and
    sequence) and the raw period messages of the last second, by arrival time."""

    def __init__(self, rejects: RejectCounter) -> None:
        self.tip = Inbox(TipEstimate, rejects, check=self._not_ours)
        self.periods: collections.deque = collections.deque(maxlen=400)

    @staticmethod
    def _not_ours(msg: TipEstimate) -> None:
        """A session hears its own puts: the forger's are not vision's."""
        if msg.epoch == PROCESS_EPOCH:
            raise MessageError("the test's own forged tip estimate")

    def on_period(self, sample: zenoh.Sample) -> None:
        self.periods.append((time.monotonic(), sample.payload.to_bytes()))

    def period_sent_before(self, age_s: float) -> bytes:
        t_now = time.monotonic()
        return next(b for t, b in reversed(self.periods) if t_now - t >= age_s)


FORGED_OUTLIERS = 5
"""Tip estimates of vision's own run, 5 cm off, that the estimator's innovation gate must refuse."""
TILT_ERROR_BOUND_RAD = 0.01
"""Largest error of the controller's tilt estimate while the outliers are forged: 3e-3 rad measured
(2e-3 rad after the first second of ``handover simulate``); 7e-2 rad with the innovation gate off."""


class _TiltError:
    """The controller's tilt estimate (``ControllerState.theta_hat``) against the plant's ground
    truth (``GroundTruth.theta``), matched by control period, over what is heard while open."""

    def __init__(self, session, rig: str) -> None:
        self.hat: dict[int, np.ndarray] = {}
        self.truth: dict[int, np.ndarray] = {}
        self._subs = [
            session.declare_subscriber(keys.key("controller_state", rig), self._on_state),
            session.declare_subscriber(keys.key("ground_truth", rig), self._on_truth),
        ]

    @staticmethod
    def _k(t_sim_s: float) -> int:
        return round(t_sim_s / DEFAULTS.period_s)

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = ControllerState.decode(sample.payload.to_bytes())
        self.hat[self._k(msg.t_sim_s)] = msg.theta_hat

    def _on_truth(self, sample: zenoh.Sample) -> None:
        msg = GroundTruth.decode(sample.payload.to_bytes())
        self.truth[self._k(msg.t_sim_s)] = msg.theta

    def close(self) -> tuple[int, float]:
        """Stop listening; (periods matched, the largest error on either axis, rad)."""
        for sub in self._subs:
            sub.undeclare()
        both = self.hat.keys() & self.truth.keys()
        return len(both), max((float(np.abs(self.hat[k] - self.truth[k]).max()) for k in both), default=float("nan"))


def _next_real_tip(sniffed: _Sniffed, after_seq: int) -> TipEstimate:
    """The first tip estimate of vision heard with ``seq`` above ``after_seq``, polled every 0.5 ms
    (so found within that of its arrival; the next real one is a camera period, 17 ms, later)."""
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while time.monotonic() < deadline:
        msg, _ = sniffed.tip.latest()
        if msg is not None and msg.seq > after_seq:
            return msg
        time.sleep(0.0005)
    raise AssertionError(f"timed out waiting for a tip estimate after seq {after_seq}")


def _forge_outliers(session, rig: str, sniffed: _Sniffed, n: int) -> None:
    """``n`` tip estimates with vision's sniffed epoch, each put as soon as a real one (seq ``s``)
    is heard: seq ``s + 3``, captured 45 ms after it, 5 cm off. The real estimate of seq ``s + 3``
    (captured 50 ms after ``s``) is a camera period behind, so the TipGate takes the forgery (in
    order, in time, of the bound run) and the estimator's innovation gate is what must refuse it; one
    that lost the race to the real ``s + 3`` is refused by the order rule instead. A session hears
    its own puts: the next real one is the first heard above the forged seq. Returns once the real
    one after the last forgery is heard."""
    seq = sniffed.tip.latest()[0].seq
    for _ in range(n):
        real = _next_real_tip(sniffed, seq)
        seq = real.seq + 3
        session.put(
            keys.key("tip_estimate", rig),
            TipEstimate(
                seq=seq,
                t_sim_s=real.t_sim_s,
                epoch=real.epoch,
                p_W_tip_xy=real.p_W_tip_xy + np.array([0.05, 0.0]),
                t_capture_s=real.t_capture_s + 0.045,
                pixel=real.pixel,
                found=True,
                quality=1.0,
            ).encode(),
        )
    _next_real_tip(sniffed, seq)  # the last forgery has been the controller's newest for 4 camera periods


def _forge_tips_replay_a_period_and_send_a_short_scene(session, rig: str, sniffed: _Sniffed) -> None:
    """Issue 10's remaining hostile inputs on the live rig, each refused and counted, no fault:
    20 well-formed, plausible tip estimates of a run that is not vision's (the test's own epoch);
    :data:`FORGED_OUTLIERS` of vision's own run, in order, 5 cm off (:func:`_forge_outliers`: the
    estimator's innovation gate); a genuine period message re-sent 0.4 s late (dropped as stale, not a
    plant restart); a SceneState one qpos value short."""
    ctl0 = query_status(session, "controller", rig)
    real, _ = sniffed.tip.latest()
    assert real is not None and real.found
    for i in range(20):
        session.put(
            keys.key("tip_estimate", rig),
            TipEstimate(
                seq=real.seq + i,
                t_sim_s=real.t_sim_s,
                p_W_tip_xy=real.p_W_tip_xy,
                t_capture_s=real.t_capture_s,
                pixel=real.pixel,
                found=True,
                quality=1.0,
            ).encode(),
        )
    tilt = _TiltError(session, rig)
    _forge_outliers(session, rig, sniffed, FORGED_OUTLIERS)
    session.put(keys.key("period_state", rig), sniffed.period_sent_before(0.4))
    st = _wait_status(
        session,
        "controller",
        rig,
        # the outliers too: on a loaded host the status snapshot may come before the last forgery is judged
        lambda s: (
            s["rejected_tip_epoch"] >= 20
            and s["stale_period_messages"] > ctl0["stale_period_messages"]
            and s["tip_outliers"] - ctl0["tip_outliers"] >= FORGED_OUTLIERS - 1
        ),
        EVENT_TIMEOUT_S,
        "the controller to refuse the forged tips (epoch, innovation gate) and the replayed period",
    )
    assert st["rejected_tip_epoch"] == 20 and st["vision_restarts"] == 0, st
    # the innovation gate refused every forgery the TipGate took (all but at most one that lost its
    # race), and no real estimate; each one taken displaced at least the real one of its seq; the real
    # ones go on being applied, and the tilt estimate stays as good as without forgeries
    outliers = st["tip_outliers"] - ctl0["tip_outliers"]
    tips = {k: st[k] - ctl0[k] for k in ("tip_updates", "tip_outliers", "tip_rejected_stale", "rejected_tip_order")}
    matched, err_rad = tilt.close()
    assert FORGED_OUTLIERS - 1 <= outliers <= FORGED_OUTLIERS, (
        f"the innovation gate refused {outliers} of {FORGED_OUTLIERS} forged outliers; tip counts {tips}"
    )
    assert tips["rejected_tip_order"] >= outliers and tips["tip_updates"] > 0, tips
    assert matched > 20 and err_rad < TILT_ERROR_BOUND_RAD, (
        f"tilt estimate off by {err_rad:.3g} rad over {matched} periods"
    )
    assert st["fault"] == "" and st["safe_state_events"] == 0 and st["plant_epoch"] == ctl0["plant_epoch"], st
    vis0 = query_status(session, "vision", rig)
    nq = SceneCheck.of_rig(DEFAULT_PARAMS).nq
    session.put(keys.key("scene_state", rig), SceneState(seq=0, t_sim_s=0.0, qpos=np.zeros(nq - 1), qvel=None).encode())
    vis = _wait_status(
        session,
        "vision",
        rig,
        lambda s: s["rejected_total"] > vis0["rejected_total"] and s["frames"] > vis0["frames"] + 30,
        EVENT_TIMEOUT_S,
        "vision to refuse the short scene",
    )
    assert vis["rejected_total"] == vis0["rejected_total"] + 1 and vis["status_phase"] == "running", vis


def test_killing_the_controller_engages_the_plant_watchdog(tmp_path):
    base, rig = free_port_block(3), unique_rig()
    rejects = RejectCounter(logging.getLogger("test"))
    states: queue.SimpleQueue = queue.SimpleQueue()
    plant_faults: queue.SimpleQueue = queue.SimpleQueue()
    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        subs = [
            Inbox(ControllerState, rejects, states).subscribe(session, keys.key("controller_state", rig)),
            Inbox(PlantFault, rejects, plant_faults).subscribe(session, keys.key("plant_fault", rig)),
        ]
        watcher = AliveWatcher(session, rig)
        _start_all(procs, base, rig)
        assert watcher.wait_alive(SERVICES, START_TIMEOUT_S), watcher.alive()
        _wait(states, lambda m: m.k > 30, START_TIMEOUT_S, "the controller controlling")
        procs.procs["controller"].proc.kill()
        assert watcher.wait_gone("controller", EVENT_TIMEOUT_S)
        t_gone = time.monotonic_ns()
        engaged = _wait(
            plant_faults,
            lambda m: m.watchdog_engaged and m.t_mono_ns > t_gone,
            EVENT_TIMEOUT_S,
            "PlantFault with the watchdog engaged",
        )
        assert "no torque command" in engaged.reason
        st = query_status(session, "plant", rig)
        assert st["watchdog_engaged"] is True
        assert "no torque command" in st["fault"]
        assert st["watchdog_events"] >= 1
        # the arms hold: 100 periods after engagement, the free arm is within 0.02 rad of where it
        # was, the arm under the (now unstabilised) pendulum within 0.2 rad
        k0 = st["watchdog_k_engaged"]
        st = _wait_status(session, "plant", rig, lambda s: s["k"] > k0 + 100, EVENT_TIMEOUT_S, "100 held periods")
        assert st["watchdog_engaged"] is True
        drift_arm1, drift_arm2 = st["hold_drift_rad"]
        assert drift_arm2 < 0.02, st["hold_drift_rad"]
        assert drift_arm1 < 0.2, st["hold_drift_rad"]
        assert procs.procs["plant"].running()
        for s in subs:
            s.undeclare()
        watcher.undeclare()
        assert procs.stop("plant") == 0
        assert procs.stop("vision") == 0


def test_plant_publishes_every_step_at_1khz_and_each_period_start_on_the_period_key(tmp_path):
    """Every 1 ms physics step's readings (both arms, one message) on ``joint_state``, tagged with
    its period (in real time a period's three put together at its end); sim time follows the wall
    clock. ``period_state`` carries exactly the bytes of the ``joint_state`` message of each period's
    first step, one per period, none of the others."""
    base, rig = free_port_block(3), unique_rig()
    rejects = RejectCounter(logging.getLogger("test"))
    states: queue.SimpleQueue = queue.SimpleQueue()
    got: list = []
    every_step: dict[int, bytes] = {}
    periods: list[tuple[JointState, bytes]] = []

    def keep(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        msg = JointState.decode(data)
        every_step[msg.seq] = data
        got.append((msg.t_sim_s, msg.k, time.monotonic_ns()))

    def keep_period(sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        periods.append((JointState.decode(data), data))

    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        subs = [
            Inbox(ControllerState, rejects, states).subscribe(session, keys.key("controller_state", rig)),
            session.declare_subscriber(keys.key("joint_state", rig), keep),
            session.declare_subscriber(keys.key("period_state", rig), keep_period),
        ]
        watcher = AliveWatcher(session, rig)
        _start_all(procs, base, rig)
        assert watcher.wait_alive(SERVICES, START_TIMEOUT_S), watcher.alive()
        first = _wait(states, lambda m: m.k > 30, START_TIMEOUT_S, "the controller controlling")
        st0, wall0 = _timed_status(session, rig)
        _wait(states, lambda m: m.k > first.k + 700, EVENT_TIMEOUT_S, "2 s of control")
        st1, wall1 = _timed_status(session, rig)
        for s in subs:
            s.undeclare()
        watcher.undeclare()
        for name in ("controller", "vision", "plant"):
            procs.stop(name)
    assert rejects.total == 0
    running = [(m, data) for m, data in periods if m.t_sim_s >= first.t_sim_s and m.seq in every_step]
    assert len(running) > 500, len(running)
    for m, data in running:
        assert data == every_step[m.seq], m.seq  # the same encoded message, not a re-encoding
        assert round(m.t_sim_s / PHYSICS_STEP_S) == m.k * DEFAULTS.steps_per_period  # the reading of t_k
        assert m.q.shape == (2, 6) and m.qd.shape == (2, 6)
    ks = [m.k for m, _ in running]
    np.testing.assert_array_equal(np.diff(ks), 1)  # one per period, none lost or repeated
    a = np.array(got)
    a = a[a[:, 0] >= first.t_sim_s]  # the running part (before it, t_0 is re-published while waiting)
    assert a.shape[0] > 1500, a.shape
    steps = np.round(a[:, 0] / PHYSICS_STEP_S).astype(int)
    # every step, in order, none lost or repeated, 1 ms of sim time apart
    np.testing.assert_array_equal(np.diff(steps), 1)
    np.testing.assert_allclose(np.diff(a[:, 0]), PHYSICS_STEP_S, atol=1e-9)
    # period index: three samples per 3 ms period, the first at its start
    np.testing.assert_array_equal(a[:, 1].astype(int), steps // DEFAULTS.steps_per_period)
    # paced to the wall clock: never faster (a loaded host makes it slower, by slipped steps). Measured
    # between the least-delayed arrival of the first quarter and that of the last quarter of the
    # readings (a period's readings arrive together at its end, and this process, starved while the
    # services start, may take a backlog late): the readings that left closest to their sim time
    offset = a[:, 2] * 1e-9 - a[:, 0]
    quarter = a.shape[0] // 4
    i, j = int(np.argmin(offset[:quarter])), 3 * quarter + int(np.argmin(offset[3 * quarter :]))
    rtf = (a[j, 0] - a[i, 0]) / ((a[j, 2] - a[i, 2]) * 1e-9)
    assert 0.1 < rtf < 1.02, rtf
    # and every millisecond of wall time is accounted for: stepped, or counted as slipped (full-suite
    # runs on this VM measured real-time factors from 1.0 down to 0.46, the slips making up the rest).
    # Each status is the loop's snapshot at the end of a period, with that period's deadline on the
    # plant's monotonic clock (this host's): between two snapshots, sim time plus the slipped steps is
    # exactly the time between their deadlines, and each deadline lies before its query answered and
    # at most one snapshot interval (plus a host stall of up to 0.25 s) before it was sent
    d_sim = st1["t_sim_s"] - st0["t_sim_s"]
    d_slip = (st1["slipped_steps"] - st0["slipped_steps"]) * PHYSICS_STEP_S
    d_deadline = st1["t_deadline_mono_s"] - st0["t_deadline_mono_s"]
    assert d_sim + d_slip == pytest.approx(d_deadline, abs=1e-6), (d_sim, d_slip, d_deadline)
    for st, (t_asked, t_answered) in ((st0, wall0), (st1, wall1)):
        assert t_asked - st["status_interval_s"] - 0.25 <= st["t_deadline_mono_s"] <= t_answered, (st, t_asked)
    assert d_deadline > 1.5, d_deadline  # the 2 s of control between the two queries


def _timed_status(session, rig: str) -> tuple[dict, tuple[float, float]]:
    """The plant's first status snapshot taken at a period's end (it has that period's deadline,
    ``t_deadline_mono_s``) and the wall-time interval (monotonic s) of the query that fetched it."""
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while True:
        t0 = time.monotonic()
        st = query_status(session, "plant", rig)
        if st["t_deadline_mono_s"] is not None or time.monotonic() > deadline:
            return st, (t0, time.monotonic())


@pytest.mark.parametrize(
    "service,bad",
    [("plant", ["--scenario", "nowhere"]), ("controller", ["--switching", "x"]), ("vision", ["--seed", "-1"])],
)
def test_bad_options_exit_2(service, bad, tmp_path):
    with ProcessGroup(tmp_path) as procs:
        p = procs.start(service, _cmd(service, free_port_block(3), unique_rig(), *bad), ENV)
        assert p.proc.wait(60) == 2
        assert "error" in p.log()


TIP_MISSING = "tip estimate (vision)"
"""How the controller names the missing tip estimate (missing_start_inputs)."""


def _assert_plant_not_started(session, rig: str) -> dict:
    st = query_status(session, "plant", rig)
    assert st["status_phase"] == "waiting", st
    assert st["t_sim_s"] == 0.0 and st["k"] == 0, st
    assert st["received"]["torque_cmd"] == 0 and st["torque_pairs_applied"] == 0, st
    return st


def _vision_status_before_alive(session, rig: str, timeout_s: float) -> dict:
    """Vision's first status answer: once its scene subscriber (declared just before its status
    queryable) is matched by a publisher of ours, its session is up; no answer yet: ask again."""
    pub = session.declare_publisher(keys.key("scene_state", rig))
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        assert pub.matching_status.matching or matched.wait(timeout_s), "vision's scene subscriber never matched"
    finally:
        listener.undeclare()
        pub.undeclare()
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return query_status(session, "vision", rig)
        except MessageError:
            if time.monotonic() > deadline:
                raise


@contextlib.contextmanager
def _rig(tmp_path) -> Iterator[SimpleNamespace]:
    """Own ports and rig, a process group, and a session that queues the controller's states and
    watches liveliness; everything undeclared and stopped on exit."""
    base, rig = free_port_block(3), unique_rig()
    states: queue.SimpleQueue = queue.SimpleQueue()
    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        sub = Inbox(ControllerState, RejectCounter(logging.getLogger("test")), states).subscribe(
            session, keys.key("controller_state", rig)
        )
        watcher = AliveWatcher(session, rig)
        try:
            yield SimpleNamespace(base=base, rig=rig, procs=procs, session=session, states=states, watcher=watcher)
        finally:
            sub.undeclare()
            watcher.undeclare()


def test_slow_vision_holds_the_start_until_its_first_frame(tmp_path):
    """Plant and controller up, vision not yet: the controller waits for a found tip estimate, so no
    torques go out and the plant does not start physics; vision, started with a 2 s delay, answers
    its status ("starting") before it is alive; once alive, the hand-over runs from tip estimates."""
    with _rig(tmp_path) as r:
        r.procs.start("plant", _cmd("plant", r.base, r.rig), ENV)
        r.procs.start("controller", _cmd("controller", r.base, r.rig, "--start-timeout", str(START_TIMEOUT_S)), ENV)
        assert r.watcher.wait_alive(["plant", "controller"], START_TIMEOUT_S), r.watcher.alive()
        # everything but the tip estimate is in: the controller holds its first torques back
        _wait_status(
            r.session,
            "controller",
            r.rig,
            lambda s: s["waiting_for"] == [TIP_MISSING],
            START_TIMEOUT_S,
            "the controller waiting for the tip estimate only",
        )
        _assert_plant_not_started(r.session, r.rig)
        r.procs.start("vision", _cmd("vision", r.base, r.rig, "--start-delay-s", "2"), ENV)
        st = _vision_status_before_alive(r.session, r.rig, START_TIMEOUT_S)
        assert st["status_phase"] == "starting" and st["frames"] == 0, st  # answering, not yet alive
        assert "vision" not in r.watcher.alive()
        _assert_plant_not_started(r.session, r.rig)
        assert query_status(r.session, "controller", r.rig)["status_phase"] == "starting"
        assert r.watcher.wait_alive(["vision"], START_TIMEOUT_S), r.procs.procs["vision"].log()
        first = _wait(r.states, lambda m: True, EVENT_TIMEOUT_S, "the controller's first state")
        assert first.fault == "" and first.k < 30, first
        _wait(r.states, lambda m: m.k > 100, EVENT_TIMEOUT_S, "0.3 s of control")
        ctl = query_status(r.session, "controller", r.rig)
        assert ctl["waiting_for"] == [] and ctl["tip_updates"] > 0 and ctl["tip_rejected_stale"] == 0, ctl
        assert query_status(r.session, "plant", r.rig)["status_phase"] == "running"
        for name in ("controller", "vision", "plant"):
            assert r.procs.stop(name) == 0, f"{name} did not exit cleanly on SIGTERM"


def test_vision_later_than_the_start_timeout_is_a_start_up_fault(tmp_path):
    """Vision delayed beyond the controller's 3 s start timeout: the controller publishes a start-up
    fault naming the tip estimate and exits with EXIT_START_FAULT; the plant never started."""
    with _rig(tmp_path) as r:
        r.procs.start("plant", _cmd("plant", r.base, r.rig), ENV)
        assert r.watcher.wait_alive(["plant"], START_TIMEOUT_S), r.watcher.alive()
        r.procs.start("vision", _cmd("vision", r.base, r.rig, "--start-delay-s", "600"), ENV)
        controller = r.procs.start("controller", _cmd("controller", r.base, r.rig, "--start-timeout", "3"), ENV)
        failed = _wait(r.states, lambda m: m.phase == "failed", START_TIMEOUT_S, "the start-up fault")
        assert failed.fault.startswith("start-up fault: after 3 s still missing "), failed.fault
        assert failed.fault.endswith(TIP_MISSING), failed.fault  # the plant's inputs were all in
        assert controller.proc.wait(EVENT_TIMEOUT_S) == EXIT_START_FAULT
        assert failed.fault in controller.log()
        _assert_plant_not_started(r.session, r.rig)
        assert query_status(r.session, "vision", r.rig)["status_phase"] == "starting"
        assert "vision" not in r.watcher.alive()
        for name in ("vision", "plant"):
            assert r.procs.stop(name) == 0, f"{name} did not exit cleanly on SIGTERM"
