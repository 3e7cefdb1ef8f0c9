"""Start-up ordering, the in-process parts: what the controller's first tick waits for, a presence
that announces itself only when ready, and the reason ``handover up`` gives for a service that exited.

The multi-process behaviour (a slow vision holds the start of physics; later than the controller's
start timeout it is a start-up fault) is in tests/test_services.py.
"""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest
import zenoh
from helpers_zenoh import free_port_block, tool_config, unique_rig

from handover.live.harness import BaseEnvelope, Harness
from handover.live.supervisor import ChildExited, Supervisor
from services.controller.guard import missing_start_inputs
from shared.arms import ARMS
from shared.config import DEFAULTS
from shared.messages import GripStatus, JointState, TipEstimate
from shared.service_io import AliveWatcher, Presence, query_status
from shared.session import make_config

WAIT_S = 30.0
"""Upper bound for waits on liveliness; they return as soon as the event happens."""
TAU_OK = True


def _js(k: int) -> JointState:
    return JointState(seq=0, t_sim_s=k * DEFAULTS.period_s, k=k, q=np.zeros((2, 6)), qd=np.zeros((2, 6)))


def _gs(arm: str) -> GripStatus:
    return GripStatus(seq=0, t_sim_s=0.0, arm=arm, closed=arm == ARMS[0], accepted=True, reason="", request_id=-1)


def _tip(found: bool) -> TipEstimate:
    return TipEstimate(
        seq=0,
        t_sim_s=0.0,
        p_W_tip_xy=np.zeros(2),
        t_capture_s=0.0,
        pixel=np.zeros(2),
        found=found,
        quality=1.0 if found else 0.0,
    )


JS = _js(0)
GS = [_gs(a) for a in ARMS]


@pytest.mark.unit
def test_first_tick_in_real_time_needs_a_found_tip_estimate():
    assert missing_start_inputs(JS, GS, _tip(True), TAU_OK, need_tip=True) == []
    assert missing_start_inputs(JS, GS, None, TAU_OK, need_tip=True) == ["tip estimate (vision)"]
    (missing,) = missing_start_inputs(JS, GS, _tip(False), TAU_OK, need_tip=True)
    assert missing.startswith("tip estimate with the tip found (vision:"), missing


@pytest.mark.unit
def test_first_tick_in_lockstep_does_not_wait_for_the_camera():
    # the lockstep plant publishes the first scene only when period 0 starts: waiting would deadlock
    assert missing_start_inputs(JS, GS, None, TAU_OK, need_tip=False) == []


@pytest.mark.unit
def test_every_missing_plant_input_is_named():
    assert missing_start_inputs(None, [None, None], None, False, need_tip=True) == [
        "joint states of every arm (plant, period_state)",
        "grip status of arm1 (plant)",
        "grip status of arm2 (plant)",
        "a subscriber of the torque commands (plant)",
        "tip estimate (vision)",
    ]
    assert missing_start_inputs(None, GS, _tip(True), TAU_OK, need_tip=True) == [
        "joint states of every arm (plant, period_state)"
    ]


@pytest.mark.live
def test_presence_answers_its_status_before_it_announces_itself():
    base, rig = free_port_block(3), unique_rig()
    with zenoh.open(tool_config(base)) as a, zenoh.open(make_config("vision", port_base=base)) as b:
        with AliveWatcher(a, rig) as watcher:
            presence = Presence(b, "vision", rig, lambda: {"status_phase": "starting"}, announce=False)
            try:
                # a second, announced presence on b: once it is alive, the two sessions are connected
                with Presence(b, "plant", rig, dict):
                    assert watcher.wait_alive(["plant"], WAIT_S)
                assert query_status(a, "vision", rig)["status_phase"] == "starting"
                assert not presence.announced and "vision" not in watcher.alive()
                presence.announce()
                presence.announce()  # idempotent: one token
                assert watcher.wait_alive(["vision"], WAIT_S)
            finally:
                presence.undeclare()
            assert watcher.wait_gone("vision", WAIT_S)


@pytest.mark.live
def test_up_names_the_reason_a_service_exited(tmp_path):
    """The reason is the service's last error line (Zenoh's own error lines skipped), then the log's tail."""
    fault = "start-up fault: after 3 s still missing tip estimate (vision)"
    script = textwrap.dedent(f"""
        import sys
        from shared.service_io import setup_logging
        setup_logging("controller").error({fault!r})
        print("2026-01-01T00:00:00Z \\x1b[31mERROR\\x1b[0m net-0 zenoh_transport: link closed", file=sys.stderr)
        sys.exit(1)
    """)
    procs = Supervisor(tmp_path)
    try:
        proc = procs.start("controller", [sys.executable, "-c", script])
        assert proc.proc.wait(WAIT_S) == 1
        with zenoh.open(tool_config(free_port_block(3))) as session:
            harness = Harness(
                session, unique_rig(), DEFAULTS.period_s, BaseEnvelope.for_scenario(DEFAULTS.scenario_spec)
            )
            try:
                with pytest.raises(ChildExited) as exc:
                    procs.check(harness.published_fault)
            finally:
                harness.undeclare()
    finally:
        procs.stop_all()
    assert exc.value.reason == f"controller exited with code 1: {fault}"
    assert "zenoh_transport: link closed" in str(exc.value)  # the tail follows the reason
