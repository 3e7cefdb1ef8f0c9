"""MCAP record/replay and the live inspection commands (keys, echo, hz, status, record).

The recording tests read files back with the ``mcap`` library itself. The live tests run
``handover replay --loop`` as a separate process on a loopback port chosen here (multicast
scouting off, no other connections), wait for its liveliness token, and run the commands
in-process against it.
"""

from __future__ import annotations

import json
import re
import shutil
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, peer_config, tool_config, unique_rig
from mcap.reader import make_reader
from numpy.testing import assert_allclose

from handover.cli import main
from handover.tools.mcap.reader import iter_recorded, read_run_config, topic_counts
from handover.tools.mcap.recorder import McapRecorder
from handover.tools.mcap.schemas import (
    COMPRESSED_IMAGE,
    RAW_IMAGE,
    frame_to_image_json,
    image_json_to_frame,
    message_schema,
    message_to_json,
)
from handover.tools.mcap.writer import write_sim_mcap
from shared import keys
from shared.arms import ARMS, Arm
from shared.config import DEFAULTS, RunConfig
from shared.errors import ConfigError
from shared.messages import (
    MESSAGE_TYPES,
    CameraFrame,
    ControllerState,
    ControllerTiming,
    GripStatus,
    JointState,
    TipEstimate,
    TorqueCommand,
)
from shared.service_io import AliveWatcher, query_status

# ---------------------------------------------------------------------------------------------
# a small JSON Schema checker (the subset the generated schemas use), so a test can fail on it
# ---------------------------------------------------------------------------------------------

_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}


def schema_errors(obj, schema, where="$") -> list[str]:
    if "oneOf" in schema:
        ok = [s for s in schema["oneOf"] if not schema_errors(obj, s, where)]
        return [] if len(ok) == 1 else [f"{where}: matches {len(ok)} of oneOf"]
    errs = []
    t = schema.get("type")
    if t == "number":
        if not (isinstance(obj, (int, float)) and not isinstance(obj, bool)):
            return [f"{where}: not a number"]
    elif t == "integer":
        if not (isinstance(obj, int) and not isinstance(obj, bool)):
            return [f"{where}: not an integer"]
    elif t is not None and not isinstance(obj, _TYPES[t]):
        return [f"{where}: not {t}"]
    if "enum" in schema and obj not in schema["enum"]:
        errs.append(f"{where}: {obj!r} not in enum")
    if "minimum" in schema and obj < schema["minimum"]:
        errs.append(f"{where}: below minimum")
    if "maximum" in schema and obj > schema["maximum"]:
        errs.append(f"{where}: above maximum")
    if isinstance(obj, list):
        if len(obj) < schema.get("minItems", 0) or len(obj) > schema.get("maxItems", 1 << 60):
            errs.append(f"{where}: {len(obj)} items")
        for i, x in enumerate(obj):
            errs += schema_errors(x, schema.get("items", {}), f"{where}[{i}]")
    if isinstance(obj, dict):
        errs += [f"{where}.{r}: missing" for r in schema.get("required", []) if r not in obj]
        for k, v in obj.items():
            sub = schema.get("properties", {}).get(k)
            if sub is None and isinstance(schema.get("additionalProperties"), dict):
                sub = schema["additionalProperties"]
            if sub is not None:
                errs += schema_errors(v, sub, f"{where}.{k}")
    return errs


def _summary_of(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


# ---------------------------------------------------------------------------------------------
# recordings
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """A short in-process run (0.4 s of sim time) and its MCAP."""
    from handover.sim import SimConfig, run

    out = tmp_path_factory.mktemp("sim")
    config = SimConfig(replace(DEFAULTS, max_duration_s=0.4))
    result = run(config)
    arrays, summary = result.arrays, result.summary
    counts = write_sim_mcap(out / "run.mcap", arrays, summary, config.run)
    return out / "run.mcap", arrays, summary, counts


@pytest.mark.inprocess
def test_a_recording_carries_its_run_configuration(sim_run, tmp_path):
    """The ``run_config`` metadata record holds every RunConfig field as JSON text and loads back equal;
    a recorder stores one run configuration; a file without one reads as None."""
    path = sim_run[0]
    assert read_run_config(path) == replace(DEFAULTS, max_duration_s=0.4)
    with open(path, "rb") as f:
        (meta,) = [m.metadata for m in make_reader(f).iter_metadata() if m.name == "run_config"]
    assert meta["period_s"] == "0.003" and meta["initial_theta_rad"] == "[0.02, 0.0]"
    six = RunConfig(period_s=0.006, design="redesign", seed=7, initial_theta_rad=(0.01, -0.03))
    with McapRecorder(tmp_path / "late.mcap", "r") as rec:
        rec.write(keys.topic("joint_state"), _samples()[0], 1)
        rec.write_run_config(six)  # at any time before the close (a live recorder learns it late)
        with pytest.raises(ConfigError, match="stored already"):
            rec.write_run_config(DEFAULTS)
    assert read_run_config(tmp_path / "late.mcap") == six
    with McapRecorder(tmp_path / "none.mcap", "r"):
        pass
    assert read_run_config(tmp_path / "none.mcap") is None


@pytest.mark.inprocess
def test_simulate_out_records_the_run_configuration_it_ran(tmp_path, capsys):
    """``handover simulate --out``: run.mcap carries the run's configuration, a 6 ms one included."""
    out = tmp_path / "six"
    main(
        [
            "simulate",
            "--out",
            str(out),
            "--json",
            "--quiet",
            "--period-s",
            "0.006",
            "--design",
            "redesign",
            "--max-duration-s",
            "0.3",
            "--seed",
            "2",
        ]
    )
    capsys.readouterr()
    assert read_run_config(out / "run.mcap") == RunConfig(period_s=0.006, design="redesign", max_duration_s=0.3, seed=2)


@pytest.mark.inprocess
def test_sim_mcap_channels_schemas_and_counts(sim_run):
    path, arrays, summary, counts = sim_run
    n = arrays["t_s"].size
    assert n == summary["ticks"] > 100
    # the Foxglove scene (tests/test_view.py): the geometry once (0.4 s < 1 s), the poses every 3rd tick
    assert counts == {
        "/controller/state": n,
        "/eval/ground_truth": n,
        "/summary": 1,
        "/foxglove/scene": 1,
        "/foxglove/tf": -(-n // 3),
    }
    assert topic_counts(path) == counts
    s = _summary_of(path)
    by_topic = {c.topic: c for c in s.channels.values()}
    foxglove = {"/foxglove/scene", "/foxglove/tf"}
    assert {c.message_encoding for t, c in by_topic.items() if t not in foxglove} == {"json"}
    assert {c.message_encoding for t, c in by_topic.items() if t in foxglove} == {"protobuf"}
    assert {sc.encoding for sc in s.schemas.values()} == {"jsonschema", "protobuf"}
    assert s.schemas[by_topic["/controller/state"].schema_id].name == "handover.ControllerState"
    assert by_topic["/controller/state"].metadata == {
        "key_expr": "handover/rig0/controller/state",
        "message_type": "ControllerState",
    }
    schemas = {sc.id: json.loads(sc.data) for sc in s.schemas.values() if sc.encoding == "jsonschema"}
    recs = [r for r in iter_recorded(path) if r.topic not in foxglove]
    assert len(recs) == 2 * n + 1
    for r in recs[:: max(1, n // 50)]:
        schema = schemas[by_topic[r.topic].schema_id]
        assert schema_errors(r.obj, schema) == [], r.topic
    states = [r for r in recs if r.topic == "/controller/state"]
    assert_allclose([st.obj["rho"] for st in states], arrays["rho"], atol=0.0)
    assert [st.obj["phase"] for st in states] == list(arrays["phase"])
    assert [st.log_time_ns for st in states] == [round(t * 1e9) for t in arrays["t_s"]]
    gt = [r.obj for r in recs if r.topic == "/eval/ground_truth"]
    assert_allclose([g["f_W_hand"] for g in gt], arrays["f_meas_N"], atol=0.0)
    assert_allclose([g["tau"] for g in gt], arrays["tau"], atol=0.0)
    msg = states[-1].message()
    assert isinstance(msg, ControllerState) and msg.k == n - 1
    (summ,) = [r.obj for r in recs if r.topic == "/summary"]
    assert summ["ticks"] == summary["ticks"] and summ["max_abs_theta_rad"] == summary["max_abs_theta_rad"]


def _samples() -> list:
    return [
        JointState(seq=3, t_sim_s=0.01, k=3, q=np.arange(12.0).reshape(2, 6), qd=-np.arange(12.0).reshape(2, 6)),
        ControllerTiming(
            seq=0,
            t_sim_s=0.1,
            tick=[1, 2],
            lateness_us=[1.0, 2.0],
            compute_us=[3.0, 4.0],
            joint_age_ms=[0.5, -1.0],
            tip_age_ms=[-1.0, 20.0],
            overrun=[False, True],
        ),
        ControllerState(
            seq=1,
            t_sim_s=0.2,
            k=5,
            phase="switch",
            rho=[0.3, 0.7],
            f_W_hand=np.ones((2, 3)),
            theta_hat=[0.01, -0.02],
            p_W_base_hat=[0.0, 0.1, 0.5],
            fault="",
        ),
        TipEstimate(
            seq=2, t_sim_s=0.3, p_W_tip_xy=[0.1, 0.2], t_capture_s=0.28, pixel=[10.0, 20.0], found=True, quality=0.9
        ),
        GripStatus(seq=0, t_sim_s=0.0, arm=Arm.ARM1, closed=True, accepted=True, reason="", request_id=-1),
    ]


@pytest.mark.unit
def test_schemas_are_generated_from_the_dataclasses():
    for name, cls in MESSAGE_TYPES.items():
        sch = message_schema(cls)
        assert sch["title"] == f"handover.{name}"
        assert sch["required"] == [n for n, *_ in cls._codecs]
    js = message_schema(JointState)["properties"]
    assert (js["q"]["minItems"], js["q"]["maxItems"]) == (2, 4) and js["q"]["items"]["minItems"] == 6  # 2-4 arms
    assert "arm" not in js
    fh = message_schema(ControllerState)["properties"]["f_W_hand"]
    assert (fh["minItems"], fh["items"]["minItems"]) == (2, 3)
    q = message_schema(TipEstimate)["properties"]["quality"]
    assert (q["minimum"], q["maximum"]) == (0.0, 1.0)
    assert message_schema(GripStatus)["properties"]["request_id"]["minimum"] == -1
    for msg in _samples():
        obj = message_to_json(msg)
        assert schema_errors(obj, message_schema(type(msg))) == []
    bad = message_to_json(_samples()[0])
    bad["q"] = bad["q"][:1]
    assert schema_errors(bad, message_schema(JointState)) == ["$.q: 1 items"]


@pytest.mark.unit
def test_messages_survive_the_json_round_trip(tmp_path):
    path = tmp_path / "m.mcap"
    sent = _samples()
    with McapRecorder(path, "rigA") as rec:
        for i, msg in enumerate(sent):
            rec.write(f"/t{i}", msg, 1000 + i)
    back = [r.message() for r in iter_recorded(path)]
    assert len(back) == len(sent)
    for a, b in zip(sent, back):
        assert type(a) is type(b)
        assert a.encode() == b.encode()


@pytest.mark.unit
@pytest.mark.parametrize(
    "fmt,schema,tol", [("raw", RAW_IMAGE, 0), ("png", COMPRESSED_IMAGE, 0), ("jpeg", COMPRESSED_IMAGE, 6)]
)
def test_camera_frames_as_foxglove_images(fmt, schema, tol):
    rng = np.random.default_rng(0)
    img = (np.add.outer(np.arange(48), np.arange(64))[:, :, None] * np.array([1, 2, 3]) % 256).astype(np.uint8)
    img = np.clip(img.astype(int) + rng.integers(-2, 3, img.shape), 0, 255).astype(np.uint8)
    frame = CameraFrame.from_image(img, seq=4, t_sim_s=1.5, t_capture_s=1.49)
    name, obj = frame_to_image_json(frame, fmt)
    assert name == schema
    if fmt == "raw":
        assert (obj["width"], obj["height"], obj["encoding"], obj["step"]) == (64, 48, "rgb8", 192)
    else:
        assert obj["format"] == fmt
    assert obj["timestamp"] == {"sec": 1, "nsec": 490_000_000}
    back = image_json_to_frame(name, obj)
    assert (back.seq, back.t_capture_s, back.encoding) == (4, 1.49, "rgb8")
    assert np.abs(back.image().astype(int) - img.astype(int)).mean() <= tol


@pytest.mark.unit
def test_a_crash_loses_at_most_the_unflushed_chunk(tmp_path):
    now = [0.0]
    path = tmp_path / "crash.mcap"
    rec = McapRecorder(path, "r", flush_interval_s=1.0, clock_s=lambda: now[0])
    for i in range(80):
        if i == 49:
            now[0] = 1.0  # the 50th write is the first one a full interval after the start: flush
        rec.write(
            "/plant/joint_state",
            JointState(seq=i, t_sim_s=i * 1e-3, k=i // 3, q=np.zeros((2, 6)), qd=np.zeros((2, 6))),
            i,
        )
    crashed = tmp_path / "crashed.mcap"
    shutil.copy(path, crashed)  # the file as a killed recorder leaves it: no summary, no footer
    got = [r.obj["seq"] for r in iter_recorded(crashed)]
    assert got == list(range(50))
    rec.close()
    assert [r.obj["seq"] for r in iter_recorded(path)] == list(range(80))


@pytest.mark.unit
def test_rate_stats_of_known_arrivals():
    from handover.tools.inspect import rate_stats

    t_ns = (np.arange(101) * 5e6).astype(np.int64)  # 200 Hz
    t_ns[50:] += 20_000_000  # one 25 ms gap
    t_ns[10] += 1_000_000  # one sample 1 ms late: periods 6 and 4 ms
    seqs = np.delete(np.arange(104), [30, 31, 70])  # three messages lost
    s = rate_stats("k", t_ns, seqs, nominal_hz=1000.0)
    assert s.n == 101 and s.gaps == 1 and s.seq_lost == 3
    assert_allclose(s.rate_hz, 100 / 0.52, rtol=1e-12)
    assert_allclose([s.period_p50_ms, s.longest_gap_ms, s.period_max_ms], [5.0, 25.0, 25.0], rtol=1e-9)
    assert_allclose(s.jitter_p50_ms, 0.0, atol=1e-9)
    assert_allclose(s.jitter_max_ms, 20.0, rtol=1e-9)
    assert s.jitter_p99_ms > 1.0 - 1e-9


@pytest.mark.unit
def test_topics_and_keys():
    assert keys.topic_for_key("handover/rx/plant/joint_state", "rx") == "/plant/joint_state"
    from shared.errors import ConfigError

    with pytest.raises(ConfigError, match="not under handover/rx/"):
        keys.topic_for_key("handover/other/plant/joint_state", "rx")


# ---------------------------------------------------------------------------------------------
# live: handover replay in its own process, commands in-process against it
# ---------------------------------------------------------------------------------------------

JS_HZ = 200.0
CAM_HZ = 20.0
DURATION_S = 2.0
CAM_W, CAM_H, CAM_VALUE = 64, 48, 77


def _source_recording(path: Path) -> dict[int, JointState]:
    """2 s of synthetic rig traffic: joint states 200 Hz, camera 20 Hz, timing 10 Hz, one /summary."""
    joints = {}
    with McapRecorder(path, "src") as rec:
        for i in range(int(DURATION_S * JS_HZ)):
            t = i / JS_HZ
            js = JointState(
                seq=i, t_sim_s=t, k=i, q=np.linspace(0, 1, 12).reshape(2, 6) + i * 1e-3, qd=np.full((2, 6), i)
            )
            joints[i] = js
            rec.write("/plant/joint_state", js, int(t * 1e9))
            if i % int(JS_HZ / CAM_HZ) == 0:
                img = np.full((CAM_H, CAM_W, 3), CAM_VALUE, dtype=np.uint8)
                rec.write(
                    "/vision/camera/frame", CameraFrame.from_image(img, seq=i, t_sim_s=t, t_capture_s=t), int(t * 1e9)
                )
            if i % 20 == 0:
                rec.write(
                    "/controller/timing",
                    ControllerTiming(
                        seq=i // 20,
                        t_sim_s=t,
                        tick=[i],
                        lateness_us=[10.0],
                        compute_us=[50.0],
                        joint_age_ms=[0.2],
                        tip_age_ms=[-1.0],
                        overrun=[False],
                    ),
                    int(t * 1e9),
                )
        rec.write_json("/summary", "handover.RunSummary", {"type": "object"}, {"ticks": 1}, int(DURATION_S * 1e9))
    return joints


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    src = tmp / "src.mcap"
    joints = _source_recording(src)
    port = free_port_block(1)
    rig = unique_rig("tools")
    endpoint = f"tcp/127.0.0.1:{port}"
    with ProcessGroup(tmp) as procs:
        procs.start(
            "replay",
            [
                sys.executable,
                "-m",
                "handover.cli",
                "replay",
                str(src),
                "--loop",
                "--rig",
                rig,
                "--listen",
                endpoint,
                "--cfg",
                "connect/endpoints:[]",
            ],
        )
        with zenoh.open(peer_config(["tcp/127.0.0.1:0"], [endpoint])) as session:
            with AliveWatcher(session, rig) as watcher:
                assert watcher.wait_alive(["replay"], 60.0), procs.procs["replay"].log()
            cli_args = ["--rig", rig, "--listen", "tcp/127.0.0.1:0", "--connect", endpoint]
            yield {
                "session": session,
                "rig": rig,
                "joints": joints,
                "args": cli_args,
                "src": src,
                "tmp": tmp,
                "endpoint": endpoint,
            }


@pytest.mark.live
def test_replay_republishes_on_the_original_keys(live):
    session, rig, joints = live["session"], live["rig"], live["joints"]
    got: dict[int, JointState] = {}
    frames: list[CameraFrame] = []
    all_seen = threading.Event()

    def on_joint(sample):
        msg = JointState.decode(sample.payload.to_bytes())
        got[msg.seq] = msg
        if len(got) == len(joints) and frames:
            all_seen.set()

    sub_j = session.declare_subscriber(keys.key("joint_state", rig), on_joint)
    sub_c = session.declare_subscriber(
        keys.key("camera_frame", rig), lambda s: frames.append(CameraFrame.decode(s.payload.to_bytes()))
    )
    try:
        assert all_seen.wait(60.0), f"{len(got)} of {len(joints)} joint states, {len(frames)} frames"
    finally:
        sub_j.undeclare()
        sub_c.undeclare()
    for seq, msg in joints.items():
        assert got[seq].encode() == msg.encode()
    f = frames[0]
    assert (f.width, f.height) == (CAM_W, CAM_H) and (f.image() == CAM_VALUE).all()
    status = query_status(session, "replay", rig)
    assert status["skipped_topics"]["/summary"] >= 1  # not a rig message: never published
    assert status["published"][keys.key("joint_state", rig)] >= len(joints)


@pytest.mark.live
def test_keys_lists_live_keys_with_type_publisher_and_rate(live, capsys):
    rig = live["rig"]
    assert main(["keys", "--json", "--window", "1.5", *live["args"]]) == 0
    out = json.loads(capsys.readouterr().out)
    by_key = {k["key_expr"]: k for k in out["keys"]}
    js = by_key[keys.key("joint_state", rig)]
    assert (js["message_type"], js["publisher"], js["nominal_hz"]) == (
        "JointState",
        "plant",
        keys.row("joint_state").rate_hz(),
    )
    assert_allclose(js["rate_hz"], JS_HZ, rtol=0.3)
    cam = by_key[keys.key("camera_frame", rig)]
    assert (cam["message_type"], cam["publisher"]) == ("CameraFrame", "vision")
    assert_allclose(cam["rate_hz"], CAM_HZ, rtol=0.35)
    assert_allclose(cam["bytes_per_s"], CAM_HZ * CAM_W * CAM_H * 3, rtol=0.4)
    assert keys.key("controller_timing", rig) in by_key
    assert "replay" in out["alive"] and keys.status_key("replay", rig) in out["queryables"]
    # the admin space shows the transports of this session; one goes to the replay's endpoint
    # (gossip may add one to the test's own session)
    to_replay = [p for p in out["peers"] if any(link.endswith(live["endpoint"]) for link in p["links"])]
    assert len(to_replay) == 1 and to_replay[0]["whatami"] == "peer"
    assert main(["keys", "--window", "0.5", *live["args"]]) == 0
    text = capsys.readouterr().out
    assert "alive replay" in text and keys.key("joint_state", rig) in text


@pytest.mark.live
def test_echo_prints_decoded_messages(live, capsys):
    assert main(["echo", "plant/joint_state", "--count", "3", "--json", *live["args"]]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 3
    for d in lines:
        assert d["type"] == "JointState" and d["key"] == keys.key("joint_state", live["rig"])
        assert_allclose(d["q"], live["joints"][d["seq"]].q, atol=1e-6)
    assert main(["echo", "vision/camera/frame", "--count", "1", *live["args"]]) == 0
    text = capsys.readouterr().out
    assert "CameraFrame" in text and f'"bytes": {CAM_W * CAM_H * 3}' in text and f'"mean": {CAM_VALUE}.0' in text
    assert len(text) < 2000  # summarised, not dumped


@pytest.mark.live
def test_hz_measures_rate_and_jitter(live, capsys):
    assert main(["hz", "plant/joint_state", "--window", "1.5", "--json", *live["args"]]) == 0
    (s,) = json.loads(capsys.readouterr().out)["keys"]
    assert_allclose(s["rate_hz"], JS_HZ, rtol=0.3)
    assert_allclose(s["period_p50_ms"], 1e3 / JS_HZ, rtol=0.3)
    assert 0.0 <= s["jitter_p50_ms"] <= s["jitter_p99_ms"] <= s["jitter_max_ms"]
    assert s["seq_lost"] == 0  # reliable transport: the only seq jump is the loop's reset to 0
    # how many periods are gaps depends on the host's load (the gap rule itself is checked on known
    # arrivals in test_rate_stats_of_known_arrivals); what holds on any host: the figures agree
    assert 0 <= s["gaps"] < s["n"]
    assert (s["gaps"] > 0) == (s["longest_gap_ms"] > 0.0)
    assert s["longest_gap_ms"] <= s["period_max_ms"] + 1e-9
    if s["gaps"]:
        assert s["longest_gap_ms"] > 2.0 * s["period_p50_ms"]
    assert s["n"] > 0.5 * 1.5 * JS_HZ


@pytest.mark.live
def test_status_shows_every_service_side_by_side(live, capsys):
    assert main(["status", "--json", "--timeout", "0.5", *live["args"]]) == 1  # no plant/vision/controller
    st = json.loads(capsys.readouterr().out)
    assert set(st) == {"plant", "vision", "controller", "replay"}
    assert "no reply" in st["plant"]["error"]
    assert st["replay"]["rig"] == live["rig"] and st["replay"]["total"] > 0
    main(["status", "--timeout", "0.5", *live["args"]])
    header = capsys.readouterr().out.splitlines()[0].split()
    assert header == ["field", "plant", "vision", "controller", "replay"]


@pytest.mark.live
def test_record_a_live_rig(live, capsys):
    out = live["tmp"] / "rec.mcap"
    assert main(["record", str(out), "plant/**", "--count", "60", *live["args"]]) == 0
    printed = capsys.readouterr().out
    assert "recorded 60 messages" in printed
    # a replayed rig has no service to say its run configuration: the recording says so
    assert "no run configuration stored" in printed and read_run_config(out) is None
    rig = live["rig"]
    assert topic_counts(out) == {"/plant/joint_state": 60}
    s = _summary_of(out)
    (ch,) = s.channels.values()
    assert ch.metadata["key_expr"] == keys.key("joint_state", rig)
    assert s.schemas[ch.schema_id].name == "handover.JointState"
    for r in iter_recorded(out):
        msg = r.message()
        assert msg.encode() == live["joints"][msg.seq].encode()
        assert r.publish_time_ns == round(msg.t_sim_s * 1e9)
        assert abs(r.log_time_ns - time.time_ns()) < 600e9  # receive wall clock, not sim time


@pytest.mark.live
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_recorder_stopped_by_a_signal_finishes_its_file(live, sig):
    """``handover record`` in its own process, stopped by SIGTERM or SIGINT once it has recorded: the file
    has its summary and footer (read through its index, not recovered) and its statistics count what
    the recorder says it recorded. SIGINT also when the recorder inherited it ignored, as a command put
    in the background of a script does (no KeyboardInterrupt then)."""
    from handover.tools.mcap.reader import check_recording

    out = live["tmp"] / f"signal_{sig}.mcap"
    cmd = [sys.executable, "-m", "handover.cli", "record", str(out), *live["args"]]
    if sig == "SIGINT":
        cmd = ["bash", "-c", 'trap "" INT; exec "$@"', "record", *cmd]
    with ProcessGroup(live["tmp"]) as procs:
        rec = procs.start(f"record_{sig}", cmd)
        deadline = time.monotonic() + 30.0
        while not re.search(r"[1-9]\d* messages", rec.log()) and time.monotonic() < deadline:
            assert rec.running(), rec.log()
            time.sleep(0.1)
        rec.proc.send_signal(getattr(signal, sig))
        assert rec.proc.wait(20.0) == 0, rec.log()
        said = int(re.search(r"recorded (\d+) messages", rec.log()).group(1))
    assert check_recording(out) is True
    assert sum(topic_counts(out).values()) == said > 0


@pytest.mark.live
def test_tools_against_the_real_plant_service(tmp_path, capsys):
    """``handover plant`` waiting for its controller: status answers, joint states of both arms; a
    recording of it carries the run configuration the plant runs with (a 6 ms one, asked of its status)."""
    base = free_port_block(3)
    rig = unique_rig("plant")
    args = ["--port-base", str(base), "--rig", rig]
    six = RunConfig(period_s=0.006, design="redesign", seed=5)
    run_config = six.write(tmp_path / "six.json")
    with ProcessGroup(tmp_path) as procs:
        procs.start(
            "plant",
            [sys.executable, "-m", "handover.cli", "plant", *args, "--run-config", str(run_config)],
            env={"MUJOCO_GL": "egl"},
        )
        with zenoh.open(tool_config(base)) as session, AliveWatcher(session, rig) as watcher:
            assert watcher.wait_alive(["plant"], 60.0), procs.procs["plant"].log()
        assert main(["status", "--json", "--timeout", "1", *args]) == 1  # vision and controller are not up
        st = json.loads(capsys.readouterr().out)
        assert st["plant"]["service"] == "plant" and st["plant"]["rig"] == rig and "error" not in st["plant"]
        assert "no reply" in st["controller"]["error"]
        for name in ("joint_state", "period_state"):  # t_0 re-published on both while the plant waits
            assert main(["echo", f"plant/{name}", "--count", "2", "--json", *args]) == 0
            echoed = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
            assert [d["key"] for d in echoed] == [keys.key(name, rig)] * 2
            assert all(np.shape(d["q"]) == (len(ARMS), 6) and d["k"] == 0 for d in echoed)
        assert main(["keys", "--json", "--window", "0.5", *args]) == 0
        out = json.loads(capsys.readouterr().out)
        by_key = {k["key_expr"]: k for k in out["keys"]}
        for name in ("joint_state", "period_state"):
            k = by_key[keys.key(name, rig)]
            assert (k["message_type"], k["publisher"]) == ("JointState", "plant")
        assert out["alive"] == ["plant"]
        rec = tmp_path / "plant.mcap"
        assert main(["record", str(rec), "plant/joint_state", "--count", "3", *args]) == 0
        assert "no run configuration" not in capsys.readouterr().out
        assert read_run_config(rec) == six and topic_counts(rec) == {"/plant/joint_state": 3}


@pytest.mark.unit
def test_echo_and_traffic_go_by_the_declared_encoding():
    """The tools decode by the publisher's declared encoding and name an unknown one, instead of
    guessing from the payload: a rig payload under a foreign encoding is reported, not decoded."""
    from handover.tools.inspect import declared_type, decode_for_echo
    from shared.messages import encoding_of

    msg = JointState(seq=5, t_sim_s=0.01, k=3, q=np.zeros((2, 6)), qd=np.ones((2, 6)))
    d = decode_for_echo(msg.encode(), encoding_of("JointState"))
    assert d["type"] == "JointState" and d["seq"] == 5 and d["qd"] == np.ones((2, 6)).tolist()
    for enc in ("zenoh/bytes", "application/json", encoding_of("TorqueCommand")):
        d = decode_for_echo(msg.encode(), enc)
        assert d["type"] == "?" and d["encoding"] == enc and d["bytes"] == len(msg.encode()), d
    assert declared_type(encoding_of("CameraFrame")) == "CameraFrame"
    assert declared_type("zenoh/bytes") == "?(zenoh/bytes)"
    # an arm is echoed by its wire name (it is an int too: json would print 0)
    cmd = TorqueCommand(seq=1, t_sim_s=0.0, arm=Arm.ARM2, k=0, tau=np.zeros(6))
    d = decode_for_echo(cmd.encode(), encoding_of("TorqueCommand"))
    assert d["arm"] == "arm2" and json.loads(json.dumps(d))["arm"] == "arm2", d
