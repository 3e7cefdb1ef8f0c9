"""The wiring table drives the code: what each running service declares is what shared/keys.py says.

Two independent checks on the three services running as processes (real time, loopback,
scouting off): each service's own report of the keys it declared (its status answer, filled by
:class:`shared.service_io.Ports`) equals its rows of the table; and, through Zenoh itself, a tool's
publisher on each key of the table matches a subscriber exactly when the table names a running
service among its subscribers. The second check sees a subscription declared behind the table's
back (``session.declare_subscriber`` on the ground truth in the controller would fail it).
"""

from __future__ import annotations

import os
import sys
import time

import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, session_args, tool_config, unique_rig

from shared import keys
from shared.arms import ARMS
from shared.errors import ConfigError
from shared.processes import CONTROLLERS, CORE_SERVICES, SERVICES
from shared.service_io import AliveWatcher, Ports, query_status

ENV = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
START_TIMEOUT_S = 90.0
SETTLE_S = 1.0
"""How long a key without a subscriber is watched before it is taken as having none."""


def _keys_of(row: keys.KeyRow, rig: str) -> list[str]:
    return [keys.key(row.name, rig, arm=a) for a in ARMS] if row.per_arm else [keys.key(row.name, rig)]


def _has_subscriber(pub: zenoh.Publisher) -> bool:
    """True as soon as ``pub`` matches a subscriber; False if it has not within SETTLE_S. The services
    declare their subscribers before their liveliness token, so a match arrives within milliseconds."""
    deadline = time.monotonic() + SETTLE_S
    while time.monotonic() < deadline:
        if pub.matching_status.matching:
            return True
        time.sleep(0.01)
    return False


@pytest.mark.live
def test_running_services_declare_exactly_their_rows(tmp_path):
    base, rig = free_port_block(3), unique_rig()
    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        watcher = AliveWatcher(session, rig)
        for service in CORE_SERVICES:
            procs.start(service, [sys.executable, "-m", "handover.cli", service, *session_args(base, rig)], ENV)
        assert watcher.wait_alive(CORE_SERVICES, START_TIMEOUT_S), watcher.alive()
        # 1. each service's own account of what it declared
        for service in CORE_SERVICES:
            declared = query_status(session, service, rig)["declared"]
            assert declared["subscribes"] == sorted(r.name for r in keys.subscriptions_of(service)), service
            assert declared["publishes"] == sorted(r.name for r in keys.publications_of(service)), service
        # 2. Zenoh's account: a key has a subscriber iff the table names a running service for it
        for row in keys.WIRING:
            if row.kind != "pub":
                continue
            want = any(s in CORE_SERVICES for s in row.subscribers)
            for key_expr in _keys_of(row, rig):
                pub = session.declare_publisher(key_expr)
                try:
                    assert _has_subscriber(pub) == want, (
                        f"{key_expr}: expected {'a' if want else 'no'} subscriber among "
                        f"the services (table: {row.subscriber_text})"
                    )
                finally:
                    pub.undeclare()
        watcher.undeclare()


@pytest.mark.live
def test_ports_refuse_a_key_the_table_does_not_give_the_process(tmp_path):
    base, rig = free_port_block(3), unique_rig()
    with zenoh.open(tool_config(base)) as session:
        ports = Ports(session, "controller", rig)
        with pytest.raises(ConfigError, match="not a subscriber of 'ground_truth'"):
            ports.subscribe("ground_truth", lambda sample: None)
        with pytest.raises(ConfigError, match="not a publisher of 'joint_state'"):
            ports.publisher("joint_state")
        # the controller reads the period key only, not the 1 kHz stream (issue 12: the decode cost)
        with pytest.raises(ConfigError, match="not a subscriber of 'joint_state'"):
            ports.subscribe("joint_state", lambda sample: None)
        assert ports.declared() == {"publishes": [], "subscribes": []}
        ports.subscribe("tip_estimate", lambda sample: None)
        assert ports.declared() == {"publishes": [], "subscribes": ["tip_estimate"]}
        ports.undeclare()


@pytest.mark.unit
def test_every_key_of_the_table_parses_back_to_its_row_and_chunks():
    """row_of / arm_of / service_of / controller_of invert key(): every row, both arms, every service,
    both controllers, two rigs."""
    for row in keys.WIRING:
        for arm in ARMS if row.per_arm else (None,):
            for service in SERVICES if row.per_service else (None,):
                for controller in CONTROLLERS if row.per_controller else (None,):
                    key_expr = keys.key(row.name, "rigA", arm=arm, service=service, controller=controller)
                    assert keys.row_of(key_expr) is row, key_expr
                    assert keys.row_of(key_expr, "rigA") is row and keys.row_of(key_expr, "rigB") is None
                    if arm is not None:
                        assert keys.arm_of(key_expr) == arm
                    if service is not None:
                        assert keys.service_of(key_expr) == service
                    if controller is not None:
                        assert keys.controller_of(key_expr) == controller
    assert keys.row_of("handover/rigA/plant/fault").name == "plant_fault"
    assert keys.row_of("handover/rigA/controller/arm5/torque_cmd") is None  # no such arm
    assert keys.row_of("handover/rigA/plant/nothing") is None


@pytest.mark.unit
@pytest.mark.parametrize(
    "key_expr, parse",
    [
        ("handover/rigA/controller/arm5/torque_cmd", keys.arm_of),  # no such arm
        ("handover/rigA/plant/joint_state", keys.arm_of),  # not per arm
        ("handover/rigA/plant/joint_state", keys.service_of),  # not per service
        ("handover/rigA/plant/alive/extra", keys.service_of),
        ("elsewhere/rigA/plant/alive", keys.service_of),
    ],
)
def test_a_key_without_the_chunk_is_refused(key_expr, parse):
    with pytest.raises(ConfigError, match="wiring table"):
        parse(key_expr)


@pytest.mark.unit
def test_admin_transport_keys_parse_to_the_peer_and_its_links():
    assert keys.admin_transports("abc") == "@/abc/session/transport/unicast/**"
    assert keys.transport_of("@/abc/session/transport/unicast/def") == ("def", False)
    assert keys.transport_of("@/abc/session/transport/unicast/def/link/7") == ("def", True)
    assert keys.transport_of("@/abc/session/transport/unicast/def/other/7") is None
    assert keys.transport_of("handover/rig0/plant/alive") is None
