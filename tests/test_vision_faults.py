"""Vision against hostile or broken inputs, in-process (one Zenoh session per side, loopback, scouting
off): a scene state that does not fit the rig is rejected and counted while vision keeps rendering,
a rendering thread that dies takes the service down (status ``failed`` with the reason, an
error log line, token withdrawn, exit code 1), and a host too slow for the camera rate costs
frames (counted), not honest capture times."""

from __future__ import annotations

import itertools
import logging
import threading
import time

import numpy as np
import pytest
import zenoh
from helpers_zenoh import free_port_block, tool_config, unique_rig

from services.vision.scene import SceneCheck
from services.vision.service import VisionServiceConfig, main
from shared import keys, rig
from shared.errors import MessageError
from shared.messages import SceneState, TipEstimate
from shared.service_io import AliveWatcher, query_status
from shared.session import make_config

WAIT_S = 30.0
"""Upper bound of the waits; they return as soon as the event happens."""
SCENE_PERIOD_S = 0.008


def _rig_sizes() -> tuple[np.ndarray, int, int]:
    _, model = rig.build_rig(rig.DEFAULT_PARAMS)
    return rig.initial_state(rig.DEFAULT_PARAMS, model), model.nq, model.nv


@pytest.mark.unit
def test_scene_check_refuses_a_scene_that_does_not_fit_the_rig():
    qpos, nq, nv = _rig_sizes()
    check = SceneCheck.of_rig(rig.DEFAULT_PARAMS)
    assert (check.nq, check.nv) == (nq, nv)
    check(SceneState(seq=0, t_sim_s=0.0, qpos=qpos, qvel=np.zeros(nv)))
    check(SceneState(seq=0, t_sim_s=0.0, qpos=qpos, qvel=None))
    with pytest.raises(MessageError, match=f"SceneState.qpos: {nq - 1} values, the rig has nq = {nq}"):
        check(SceneState(seq=0, t_sim_s=0.0, qpos=qpos[:-1], qvel=None))
    with pytest.raises(MessageError, match=f"SceneState.qvel: {nv + 1} values, the rig has nv = {nv}"):
        check(SceneState(seq=0, t_sim_s=0.0, qpos=qpos, qvel=np.zeros(nv + 1)))


def _wait(pred, timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.live
def test_short_scene_is_rejected_vision_renders_on_and_a_dead_render_thread_ends_the_service(caplog):
    qpos, nq, nv = _rig_sizes()
    base, rig_name = free_port_block(3), unique_rig()
    fail_after = 40
    cfg = VisionServiceConfig(rig=rig_name, publish_frames=False, fail_after_frames=fail_after)
    stop, result = threading.Event(), {}
    caplog.set_level(logging.INFO, logger="handover.vision")
    vision = threading.Thread(
        target=lambda: result.setdefault("code", main(make_config("vision", port_base=base), cfg, stop))
    )
    with zenoh.open(tool_config(base)) as session, AliveWatcher(session, rig_name) as watcher:
        pub = session.declare_publisher(keys.key("scene_state", rig_name))
        seq = [0]

        def put(q: np.ndarray) -> None:
            pub.put(SceneState(seq=seq[0], t_sim_s=seq[0] * SCENE_PERIOD_S, qpos=q, qvel=np.zeros(nv)).encode())
            seq[0] += 1

        vision.start()
        try:
            while not watcher.wait_alive(["vision"], SCENE_PERIOD_S):  # alive after its first frame
                put(qpos)
                assert vision.is_alive(), "vision ended before its first frame"
            put(qpos[:-1])  # the hostile tester's scene: one value short
            frames_then = query_status(session, "vision", rig_name)["frames"]
            status: dict = {}

            def rendered_on() -> bool:
                put(qpos)
                time.sleep(SCENE_PERIOD_S)
                status.update(query_status(session, "vision", rig_name))
                return status["frames"] >= frames_then + 5 and status["rejected_total"] == 1

            assert _wait(rendered_on), status
            assert status["rejected"] == {keys.key("scene_state", rig_name): 1} and status["status_phase"] == "running"
            # the injected fault: the rendering thread raises after fail_after frames
            assert _wait(lambda: (put(qpos), not vision.is_alive())[1])
            assert watcher.wait_gone("vision", WAIT_S)
        finally:
            stop.set()
            vision.join(WAIT_S)
    assert result["code"] == 1
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any("rendering thread failed: RuntimeError: fault injection: fail_after_frames=40" in e for e in errors), (
        errors
    )
    rejected = [r.getMessage() for r in caplog.records if "rejected message" in r.getMessage()]
    assert len(rejected) == 1 and f"the rig has nq = {nq}" in rejected[0]


@pytest.mark.live
def test_a_host_too_slow_for_the_camera_rate_drops_frames_with_honest_capture_times():
    """Every frame 50 ms slower (3 camera periods at 60 Hz): vision drops the due frames it cannot
    render instead of falling behind (``frames_dropped`` >= one per frame rendered), every tip
    estimate is stamped with the sim time of a scene that was sent, in increasing order, and the
    status answers while the rendering thread is busy."""
    qpos, _, nv = _rig_sizes()
    base, rig_name = free_port_block(3), unique_rig()
    cfg = VisionServiceConfig(rig=rig_name, publish_frames=False, render_delay_s=0.05)
    stop, result = threading.Event(), {}
    vision = threading.Thread(
        target=lambda: result.setdefault("code", main(make_config("vision", port_base=base), cfg, stop))
    )
    sent_t: set[float] = set()
    captured: list[float] = []
    with zenoh.open(tool_config(base)) as session:
        pub = session.declare_publisher(keys.key("scene_state", rig_name))
        sub = session.declare_subscriber(
            keys.key("tip_estimate", rig_name),
            lambda sample: captured.append(TipEstimate.decode(sample.payload.to_bytes()).t_capture_s),
        )
        seq = [0]

        def put_and_check() -> bool:
            t_s = seq[0] * SCENE_PERIOD_S
            sent_t.add(t_s)
            pub.put(SceneState(seq=seq[0], t_sim_s=t_s, qpos=qpos, qvel=np.zeros(nv)).encode())
            seq[0] += 1
            time.sleep(SCENE_PERIOD_S)
            return len(captured) >= 12

        vision.start()
        try:
            assert _wait(put_and_check), captured
            status = query_status(session, "vision", rig_name)
        finally:
            stop.set()
            vision.join(WAIT_S)
            sub.undeclare()
    assert result["code"] == 0
    assert status["status_phase"] == "running" and status["frames"] >= 12
    assert status["frames_dropped"] >= status["frames"], status
    assert set(captured) <= sent_t
    assert all(a < b for a, b in itertools.pairwise(captured)), captured
