"""Session options, the wiring table, and a hermetic two-process exchange over loopback."""

from __future__ import annotations

import argparse
import json
import logging
import queue
import sys
from pathlib import Path

import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, tool_config, unique_rig

from shared import keys
from shared.arms import Arm
from shared.errors import ConfigError
from shared.messages import SCHEMA_VERSION, JointState
from shared.service_io import AliveWatcher, Inbox, Presence, RejectCounter, query_status
from shared.session import (
    DEFAULT_PORT_BASE,
    add_session_arguments,
    config_from_args,
    config_summary,
    default_endpoints,
    make_config,
)

HELPER = Path(__file__).with_name("helpers_zenoh.py")
WAIT_S = 30.0
"""Upper bound for waits on liveliness / first message; they return as soon as the event happens."""


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_session_arguments(parser)
    return parser.parse_args(argv)


# ------------------------------------------------------------------ session options


@pytest.mark.unit
@pytest.mark.parametrize(
    "service, argv, key_exprs",
    [
        ("vision", ["--lowlatency"], ()),
        ("vision", ["--cfg", "transport/unicast/lowlatency:true", "--cfg", "transport/unicast/qos/enabled:false"], ()),
        (None, ["--lowlatency"], ("handover/rig0/**",)),
        (None, ["--lowlatency"], ("handover/*/vision/camera/frame",)),
    ],
)
def test_lowlatency_is_refused_where_camera_frames_travel(service, argv, key_exprs):
    """The low-latency transport drops messages above one batch (a frame is 230 kB): a process
    that publishes or subscribes frames may not ask for it, by any route."""
    with pytest.raises(ConfigError, match="camera frames.*--no-lowlatency"):
        config_from_args(_parse(argv), service, key_exprs)


@pytest.mark.unit
@pytest.mark.parametrize(
    "service, argv, key_exprs",
    [
        ("plant", [], ()),
        ("controller", [], ()),
        ("vision", [], ()),  # the embedded defaults
        ("plant", ["--lowlatency"], ()),
        (None, ["--lowlatency"], ("handover/rig0/plant/**", "handover/rig0/controller/*/torque_cmd")),
        (None, [], ("handover/rig0/**",)),
    ],
)
def test_lowlatency_is_allowed_where_no_frame_travels(service, argv, key_exprs):
    conf = config_from_args(_parse(argv), service, key_exprs)
    assert config_summary(conf)["lowlatency"] == ("--lowlatency" in argv)
    assert config_summary(conf)["qos"] == ("--lowlatency" not in argv)


@pytest.mark.unit
@pytest.mark.parametrize("service", ["plant", "vision", "controller", "standby", None])
def test_every_embedded_default_keeps_qos_on_and_low_latency_off(service):
    """Zenoh's QoS on in every process of the rig and every tool: without it a link stops its droppable
    samples for good after one congestion drop (tests/test_session_qos.py shows the stream coming back)."""
    s = config_summary(make_config(service, port_base=30000))
    assert (s["qos"], s["lowlatency"]) == (True, False)


@pytest.mark.unit
@pytest.mark.parametrize("service", ["plant", "vision", "controller", None])
def test_a_droppable_put_never_waits_for_a_full_queue_in_the_embedded_default(service):
    """Zenoh waits up to 1 ms (50 ms for a fragmented message) for a full queue before it drops; the
    rig's processes wait 0: a slow observer's link costs it samples, never the publisher time."""
    drop = json.loads(make_config(service, port_base=30000).get_json("transport/link/tx/queue/congestion_control/drop"))
    assert drop == {"wait_before_drop": 0, "max_wait_before_drop_fragments": 0}


@pytest.mark.unit
@pytest.mark.parametrize("service", ["plant", "vision", "controller", "standby", None])
def test_a_link_queue_holds_16_batches_per_priority_in_the_embedded_default(service):
    """With puts that never wait, a burst of express puts (one batch each) beyond the queue's batches is
    dropped whenever the transmit thread has not run between them: zenoh's 2 per priority cost the
    rig's third put of a period (arm 2's grip status on one CPU, every time; bench/bench_burst.py)."""
    size = json.loads(make_config(service, port_base=30000).get_json("transport/link/tx/queue/size"))
    assert set(size) == {
        "control",
        "real_time",
        "interactive_high",
        "interactive_low",
        "data_high",
        "data",
        "data_low",
        "background",
    }
    assert set(size.values()) == {16}


@pytest.mark.unit
def test_a_session_with_qos_off_is_warned_about(caplog):
    """Asked for (``--lowlatency``, or QoS off by ``--cfg``), it is allowed but logged with the hazard."""
    with caplog.at_level("WARNING", logger="handover.session"):
        config_from_args(_parse(["--lowlatency"]), "plant")
        config_from_args(_parse(["--cfg", "transport/unicast/qos/enabled:false"]), "controller")
        config_from_args(_parse([]), "controller")
    warned = [r.getMessage() for r in caplog.records]
    assert len(warned) == 2 and warned[0].startswith("plant: ") and warned[1].startswith("controller: ")
    assert all("stops every droppable sample for good after its first congestion drop" in w for w in warned)


@pytest.mark.unit
def test_embedded_default_is_loopback_without_multicast():
    conf = config_from_args(_parse([]), "controller")
    s = config_summary(conf)
    assert s["mode"] == "peer"
    assert s["multicast_scouting"] is False
    assert s["listen"] == [f"tcp/127.0.0.1:{DEFAULT_PORT_BASE + 2}"]
    assert sorted(s["connect"]) == [f"tcp/127.0.0.1:{DEFAULT_PORT_BASE}", f"tcp/127.0.0.1:{DEFAULT_PORT_BASE + 1}"]
    assert s["lowlatency"] is False and s["qos"] is True
    assert _parse([]).rig == "rig0" and _parse(["--rig", "r7"]).rig == "r7"
    assert config_summary(config_from_args(_parse([]), "vision"))["lowlatency"] is False


@pytest.mark.unit
def test_tool_listens_on_ephemeral_port_and_connects_to_all_services():
    ends = default_endpoints(None, 30000)
    assert ends.listen == ("tcp/127.0.0.1:0",)
    assert set(ends.connect) == {"tcp/127.0.0.1:30000", "tcp/127.0.0.1:30001", "tcp/127.0.0.1:30002"}


@pytest.mark.unit
def test_explicit_flags_override_defaults():
    args = _parse(
        [
            "--mode",
            "client",
            "--connect",
            "tcp/127.0.0.1:9000",
            "--connect",
            "tcp/127.0.0.1:9001",
            "--listen",
            "tcp/127.0.0.1:9100",
            "--multicast-scouting",
            "--no-lowlatency",
            "--cfg",
            "transport/unicast/max_links:2",
        ]
    )
    conf = config_from_args(args, "plant")
    s = config_summary(conf)
    assert s["mode"] == "client"
    assert s["connect"] == ["tcp/127.0.0.1:9000", "tcp/127.0.0.1:9001"]
    assert s["listen"] == ["tcp/127.0.0.1:9100"]
    assert s["multicast_scouting"] is True
    assert s["lowlatency"] is False
    assert json.loads(conf.get_json("transport/unicast/max_links")) == 2


@pytest.mark.unit
def test_config_file_is_used(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9200"] }, // comment\n }')
    s = config_summary(config_from_args(_parse(["--config", str(f)]), "plant"))
    assert s["listen"] == ["tcp/127.0.0.1:9200"]
    assert s["multicast_scouting"] is False


@pytest.mark.unit
@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--config", "/nonexistent/z.json5"], "no such file"),
        (["--cfg", "no-colon-here"], "expected KEY:JSON5"),
        (["--cfg", "mode:"], "expected KEY:JSON5"),
        (["--cfg", "no/such/key:1"], "cannot set 'no/such/key'"),
        (["--cfg", "mode:{bad"], "cannot set 'mode'"),
        (["--port-base", "70000"], "out of range"),
    ],
)
def test_bad_options_raise_config_error(argv, fragment):
    with pytest.raises(ConfigError, match=fragment):
        config_from_args(_parse(argv), "plant")


@pytest.mark.unit
def test_bad_json5_file_raises_config_error(tmp_path):
    f = tmp_path / "bad.json5"
    f.write_text("{ mode: ")
    with pytest.raises(ConfigError, match="invalid JSON5"):
        config_from_args(_parse(["--config", str(f)]), "plant")


# ------------------------------------------------------------------ wiring table


@pytest.mark.unit
def test_keys_are_built_from_the_table():
    assert keys.key("joint_state", "rigA") == "handover/rigA/plant/joint_state"
    assert keys.key("period_state", "rigA") == "handover/rigA/plant/period_state"
    assert keys.key("torque_cmd", "rigA", arm=Arm.ARM2) == "handover/rigA/controller/arm2/torque_cmd"
    assert keys.key_all_arms("torque_cmd") == "handover/rig0/controller/*/torque_cmd"
    assert keys.key("ground_truth", "rigA") == "handover/rigA/eval/ground_truth"
    assert keys.status_key("vision", "rigA") == "handover/rigA/vision/status"
    assert keys.alive_key_all("rigA") == "handover/rigA/*/alive"
    assert keys.arm_of("handover/rigA/controller/arm2/torque_cmd") is Arm.ARM2
    assert len({r.pattern for r in keys.WIRING}) == len(keys.WIRING)


@pytest.mark.unit
@pytest.mark.parametrize(
    "call",
    [
        lambda: keys.key("torque_cmd", "rig0"),
        lambda: keys.key("torque_cmd", "rig0", arm="arm5"),
        lambda: keys.key("joint_state", "rig0", arm=Arm.ARM1),
        lambda: keys.key("scene_state", "rig0", arm=Arm.ARM1),
        lambda: keys.key("scene_state", "bad/rig"),
        lambda: keys.key("no_such_key"),
        lambda: keys.key("status", "rig0"),
    ],
)
def test_bad_key_requests_raise(call):
    with pytest.raises(ConfigError):
        call()


@pytest.mark.unit
def test_controller_never_reads_evaluation_keys():
    for r in keys.subscriptions_of("controller"):
        assert not keys.is_eval_key(r.pattern.format(rig="rig0", arm="arm1", service="x"))
    assert "controller" not in keys.row("ground_truth").subscribers


@pytest.mark.unit
def test_every_pub_row_names_a_message_class():
    from shared.messages import MESSAGE_TYPES

    for r in keys.WIRING:
        if r.kind == "pub":
            assert r.message in MESSAGE_TYPES, r.name


@pytest.mark.unit
def test_wiring_markdown_has_one_line_per_row():
    md = keys.wiring_markdown()
    lines = md.splitlines()
    assert len(lines) == 2 + len(keys.WIRING)
    assert "`handover/<rig>/plant/joint_state` | JointState | plant | recorder |" in md
    assert "`handover/<rig>/plant/period_state` | JointState | plant | controller, standby, recorder |" in md


# ------------------------------------------------------------------ reject counter


@pytest.mark.unit
def test_reject_counter_rate_limits_logging(caplog):
    now = [100.0]
    rc = RejectCounter(logging.getLogger("test.rejects"), interval_s=5.0, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="test.rejects"):
        for _ in range(10):
            rc.reject("k/a", ValueError("bad"))
        rc.reject("k/b", ValueError("bad"))
        now[0] += 5.0
        rc.reject("k/a", ValueError("bad again"))
    assert rc.counts() == {"k/a": 11, "k/b": 1}
    assert rc.log_lines == 3
    assert len(caplog.records) == 3
    assert "9 not logged" in caplog.records[-1].getMessage()


# ------------------------------------------------------------------ two processes on loopback


@pytest.mark.live
def test_two_processes_exchange_exactly_n_messages(tmp_path):
    n, n_garbage = 300, 3
    base = free_port_block(3)
    rig = unique_rig()
    key_expr = keys.key("joint_state", rig)
    rejects = RejectCounter(logging.getLogger("test.two_process"))
    received: queue.SimpleQueue = queue.SimpleQueue()
    inbox = Inbox(JointState, rejects, received)
    cmd = [
        sys.executable,
        str(HELPER),
        "publish",
        "--service",
        "plant",
        "--port-base",
        str(base),
        "--rig",
        rig,
        "--n",
        str(n),
        "--garbage",
        str(n_garbage),
    ]
    with ProcessGroup(tmp_path) as procs, zenoh.open(tool_config(base)) as session:
        sub = inbox.subscribe(session, key_expr)
        with AliveWatcher(session, rig) as watcher:
            procs.start("publisher", cmd)
            assert watcher.wait_alive(["plant"], WAIT_S), "publisher never became alive"
            seqs = [received.get(timeout=WAIT_S).seq for _ in range(n + 1)]
            assert seqs == list(range(n + 1))  # n messages in order, then the end marker (seq n)
            status = query_status(session, "plant", rig, timeout_s=WAIT_S)
            assert status["published"] == n + 1 and status["garbage"] == n_garbage
            assert status["service"] == "plant" and status["rig"] == rig
            assert received.empty()
            assert inbox.received == n + 1
            assert rejects.counts() == {key_expr: n_garbage}
            last, t_recv_ns = inbox.latest()
            assert last.seq == n and t_recv_ns >= last.t_mono_ns
            assert procs.stop("publisher") == 0
            assert watcher.wait_gone("plant", WAIT_S), "liveliness token not withdrawn"
        sub.undeclare()


@pytest.mark.live
def test_status_queryable_answers_in_process():
    base = free_port_block(3)
    rig = unique_rig()
    counter = {"ticks": 0}
    with (
        zenoh.open(tool_config(base)) as a,
        zenoh.open(config_from_args(_parse(["--port-base", str(base)]), "controller")) as b,
    ):
        with AliveWatcher(a, rig) as watcher:
            with Presence(b, "controller", rig, lambda: {"status_phase": "hold", "ticks": counter["ticks"]}):
                assert watcher.wait_alive(["controller"], WAIT_S)
                counter["ticks"] = 17
                status = query_status(a, "controller", rig)
                assert status["status_phase"] == "hold" and status["ticks"] == 17
                assert status["schema"] == SCHEMA_VERSION and status["rig"] == rig
            assert watcher.wait_gone("controller", WAIT_S)


@pytest.mark.unit
def test_the_docs_show_the_wiring_table_of_the_code():
    """docs/architecture.md's wiring table is ``keys.wiring_markdown()`` verbatim (when a row changes, paste
    ``python -c 'from shared import keys; print(keys.wiring_markdown())'`` over it)."""
    page = (Path(__file__).resolve().parents[1] / "docs" / "architecture.md").read_text()
    assert keys.wiring_markdown().strip() in page


@pytest.mark.unit
def test_free_port_blocks_lie_below_the_ephemeral_range():
    """A listening port inside the ephemeral range can be taken by a TCP self-connection of a peer that
    dials it first (seen in CI): blocks are chosen below the kernel's ephemeral range."""
    from shared.session import LOWEST_CHOSEN_PORT, _ephemeral_low

    low = _ephemeral_low()
    for _ in range(50):
        base = free_port_block(3)
        assert base >= LOWEST_CHOSEN_PORT and base + 2 < low, (base, low)
