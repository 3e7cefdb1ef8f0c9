"""A status query never times out because the service is busy (issue 16: ``error reply Timeout`` from
starved services left the summary's ``camera_fps`` and ``plant_slipped_steps`` None): the status
queryable answers from a snapshot (shared/service_io.py's Presence)."""

from __future__ import annotations

import threading

import pytest
import zenoh
from helpers_zenoh import free_port_block, peer_config, unique_rig

from shared.service_io import STATUS_FRESH_WAIT_S, AliveWatcher, Presence, query_status

pytestmark = pytest.mark.live

WAIT_S = 30.0


def test_a_busy_status_is_answered_with_the_last_snapshot_and_its_age():
    """The status callback blocks (as under a starved host's GIL) for longer than the querier waits:
    the query is answered with the snapshot before it, ``status_age_s`` saying how old; once the
    callback is quick again, a fresh one (taken after the query came) answers."""
    base = free_port_block(2)
    a_end, b_end = f"tcp/127.0.0.1:{base}", f"tcp/127.0.0.1:{base + 1}"
    rig = unique_rig()
    ticks = {"n": 1}
    busy = threading.Event()
    release = threading.Event()

    def status() -> dict:
        if busy.is_set():
            release.wait(WAIT_S)
        return {"ticks": ticks["n"]}

    with zenoh.open(peer_config([a_end], [b_end])) as a, zenoh.open(peer_config([b_end], [a_end])) as b:
        with AliveWatcher(a, rig) as watcher, Presence(b, "plant", rig, status) as presence:
            assert watcher.wait_alive(["plant"], WAIT_S)
            first = query_status(a, "plant", rig, timeout_s=WAIT_S)
            assert first["ticks"] == 1 and first["status_age_s"] < STATUS_FRESH_WAIT_S
            ticks["n"] = 2
            busy.set()
            late = query_status(a, "plant", rig, timeout_s=WAIT_S / 3)  # the callback blocks WAIT_S
            assert late["ticks"] == 1 and late["status_age_s"] >= STATUS_FRESH_WAIT_S, late
            assert presence.late_answers == 1
            busy.clear()
            release.set()
            fresh = query_status(a, "plant", rig, timeout_s=WAIT_S)
            assert fresh["ticks"] == 2 and presence.late_answers == 1
