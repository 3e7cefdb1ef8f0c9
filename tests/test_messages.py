"""Round trip of every message type and rejection of malformed payloads with MessageError."""

from __future__ import annotations

import dataclasses
import logging
import queue

import msgpack
import numpy as np
import pytest

from shared import keys
from shared import messages as m
from shared.arms import ARMS, Arm
from shared.errors import MessageError
from shared.service_io import Inbox, RejectCounter

pytestmark = pytest.mark.unit

RNG = np.random.default_rng(7)


def _v(*shape: int) -> np.ndarray:
    return RNG.normal(size=shape)


def samples() -> dict[str, m.Message]:
    """One representative instance of every message type."""
    h = dict(seq=42, t_sim_s=1.234, t_mono_ns=987654321)
    img = RNG.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    quat = _v(4)
    return {
        "JointState": m.JointState(**h, k=411, q=_v(2, 6), qd=_v(2, 6)),
        "TorqueCommand": m.TorqueCommand(**h, arm=Arm.ARM2, k=411, tau=_v(6), t_recv_ns=987000000, share=0.25),
        "GripCommand": m.GripCommand(**h, arm=Arm.ARM2, close=True, request_id=3),
        "GripStatus": m.GripStatus(
            **h, arm=Arm.ARM1, closed=False, accepted=False, reason="base not in reach", request_id=-1
        ),
        "SceneState": m.SceneState(**h, qpos=_v(23), qvel=_v(20)),
        "CameraFrame": m.CameraFrame.from_image(img, **h, t_capture_s=1.230),
        "TipEstimate": m.TipEstimate(
            **h, p_W_tip_xy=_v(2), t_capture_s=1.2, pixel=np.array([160.5, 99.25]), found=True, quality=0.75
        ),
        "ControllerTiming": m.ControllerTiming(
            **h,
            tick=np.arange(100, 130),
            lateness_us=_v(30),
            compute_us=_v(30),
            joint_age_ms=_v(30),
            tip_age_ms=np.full(30, -1.0),
            overrun=RNG.random(30) > 0.9,
        ),
        "ControllerState": m.ControllerState(
            **h,
            k=411,
            phase="handover",
            rho=np.array([0.3, 0.7]),
            f_W_hand=_v(2, 3),
            theta_hat=_v(2),
            p_W_base_hat=_v(3),
            fault="",
        ),
        "GroundTruth": m.GroundTruth(
            **h,
            p_W_base=_v(3),
            quat_W_base=quat / np.linalg.norm(quat),
            theta=_v(2),
            theta_dot=_v(2),
            p_W_tip=_v(3),
            f_W_hand=_v(2, 3),
            tau_W_hand=_v(2, 3),
        ),
        "PlantFault": m.PlantFault(**h, watchdog_engaged=True, lockstep=False, reason="torque_cmd arm1 stale"),
        "Authority": m.Authority(
            **h,
            k=2000,
            active="controller",
            active_epoch=2**63 + 5,
            standby="standby",
            standby_epoch=17,
            swap_k0=2002,
            swap_to="standby",
            omega=0.02,
            event="swap",
            reason="asked by the operator",
            events=2,
            request_id=7,
        ),
        "SwapRequest": m.SwapRequest(**h, to="standby", omega=0.02, request_id=7),
    }


def assert_same(a: m.Message, b: m.Message) -> None:
    assert type(a) is type(b)
    for name, *_ in type(a)._codecs:
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray):
            assert isinstance(vb, np.ndarray), name
            assert vb.shape == va.shape, name
            np.testing.assert_array_equal(vb, va, err_msg=name)  # float64 on the wire: bit-exact
        else:
            assert vb == va, name


def test_every_message_type_has_a_sample():
    assert set(samples()) == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_round_trip(name):
    msg = samples()[name]
    data = msg.encode()
    assert isinstance(data, bytes)
    back = type(msg).decode(data)
    assert_same(msg, back)
    assert_same(msg, m.decode_any(data))


def test_decoded_arrays_are_read_only_float64():
    back = m.JointState.decode(samples()["JointState"].encode())
    assert back.q.dtype == np.float64 and back.q.shape == (2, 6) and back.qd.shape == (2, 6)
    with pytest.raises(ValueError):
        back.q[0, 0] = 1.0


def test_joint_state_rows_are_the_arms_in_order():
    q = np.arange(12.0).reshape(2, 6)
    back = m.JointState.decode(m.JointState(seq=0, t_sim_s=0.0, k=0, q=q, qd=-q).encode())
    np.testing.assert_array_equal(back.q[0], q[0])  # row 0: ARMS[0] (arm1)
    np.testing.assert_array_equal(back.qd[1], -q[1])


@pytest.mark.parametrize("field", ["q", "qd"])
@pytest.mark.parametrize("shape", [(6,), (2, 5), (1, 6), (5, 6)])
def test_joint_state_of_one_arm_or_wrong_width_rejected(field, shape):
    """A per-arm (6,) payload (schema 1's), a (2, 5) one or more arms than a rig has (5) is refused, on
    decode and on encode."""
    d = _raw("JointState")
    d[field] = np.zeros(shape).ravel().tolist()
    _reject(m.JointState, _pack(d), f"JointState.{field}", "expected 2 to 4 arms")
    good = samples()["JointState"]
    kwargs = {"q": good.q, "qd": good.qd, field: np.zeros(shape)}
    with pytest.raises(MessageError, match=f"JointState.{field}: expected shape"):
        m.JointState(seq=0, t_sim_s=0.0, k=0, **kwargs).encode()


@pytest.mark.parametrize("n", [3, 4])
def test_per_arm_rows_of_the_relay_round_trip(n):
    """The relay's rig (3 or 4 arms): its readings, telemetry and truth carry a row per arm."""
    q = np.arange(6.0 * n).reshape(n, 6)
    back = m.JointState.decode(m.JointState(seq=0, t_sim_s=0.0, k=0, q=q, qd=-q).encode())
    np.testing.assert_array_equal(back.q, q)
    assert back.qd.shape == (n, 6)
    st = samples()["ControllerState"]
    kw = {f.name: getattr(st, f.name) for f in dataclasses.fields(st)}
    kw.update(rho=np.full(n, 1.0 / n), f_W_hand=np.ones((n, 3)))
    assert m.ControllerState.decode(m.ControllerState(**kw).encode()).f_W_hand.shape == (n, 3)


@pytest.mark.parametrize(
    "cls, a, b",
    [("JointState", "q", "qd"), ("ControllerState", "rho", "f_W_hand"), ("GroundTruth", "f_W_hand", "tau_W_hand")],
)
def test_per_arm_fields_of_different_arm_counts_rejected(cls, a, b):
    """Two per-arm fields of one message that disagree on the arms (2 rows and 3) are refused on decode."""
    d = _raw(cls)
    width = len(d[a]) // 2
    d[a] = d[a] + d[a][:width]  # a third arm's row in one field only
    _reject(getattr(m, cls), _pack(d), f"{cls}: per-arm fields of different arm counts")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_joint_state_non_finite_reading_rejected(bad):
    d = _raw("JointState")
    d["qd"][11] = bad  # arm 2's last joint
    _reject(m.JointState, _pack(d), "JointState.qd", "non-finite")


def test_joint_state_nested_rows_and_arm_field_rejected():
    d = _raw("JointState")
    d["q"] = [d["q"][:6], d["q"][6:]]  # rows as nested lists: not the flat row-major wire form
    _reject(m.JointState, _pack(d), "JointState.q", "expected 2 to 4 arms")
    d = _raw("JointState")
    d["q"] = [[x] for x in d["q"]]
    _reject(m.JointState, _pack(d), "JointState.q", "non-numeric")
    d = _raw("JointState")
    d["arm"] = "arm1"  # schema 1's per-arm field
    _reject(m.JointState, _pack(d), "JointState", "unexpected", "arm")


def test_camera_frame_image_view():
    msg = samples()["CameraFrame"]
    back = m.CameraFrame.decode(msg.encode())
    assert back.image().shape == (240, 320, 3)
    np.testing.assert_array_equal(back.image(), msg.image())


def test_scene_state_without_qvel():
    msg = m.SceneState(seq=0, t_sim_s=0.0, qpos=np.zeros(9), qvel=None)
    back = m.SceneState.decode(msg.encode())
    assert back.qvel is None and back.qpos.shape == (9,)


def _raw(name: str) -> dict:
    return msgpack.unpackb(samples()[name].encode())


def _pack(d: dict) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def _reject(cls: type, data: bytes, *fragments: str) -> None:
    with pytest.raises(MessageError) as info:
        cls.decode(data)
    for frag in fragments:
        assert frag in str(info.value), f"{frag!r} not in {info.value!r}"


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x00\x01\x02garbage", bytes(range(256)), b"\x92\x01\x02"])
def test_garbage_bytes_rejected(payload):
    _reject(m.JointState, payload, "JointState")


def test_wrong_type_tag_rejected():
    data = samples()["TorqueCommand"].encode()
    _reject(m.JointState, data, "JointState.type", "'TorqueCommand'")
    d = _raw("JointState")
    d["type"] = "NoSuchMessage"
    with pytest.raises(MessageError, match="unknown message type"):
        m.decode_any(_pack(d))


def test_wrong_schema_version_rejected():
    d = _raw("JointState")
    d["schema"] = m.SCHEMA_VERSION + 1
    _reject(m.JointState, _pack(d), "JointState.schema", str(m.SCHEMA_VERSION + 1))


@pytest.mark.parametrize(
    "name, field",
    [("JointState", "q"), ("TipEstimate", "pixel"), ("GroundTruth", "f_W_hand"), ("TorqueCommand", "tau")],
)
def test_wrong_shape_rejected(name, field):
    d = _raw(name)
    d[field] = d[field][:-1]
    _reject(m.MESSAGE_TYPES[name], _pack(d), f"{name}.{field}", "expected")


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_array_element_rejected(bad):
    d = _raw("TorqueCommand")
    d["tau"][3] = bad
    _reject(m.TorqueCommand, _pack(d), "TorqueCommand.tau", "non-finite")


def test_non_finite_scalar_rejected():
    d = _raw("JointState")
    d["t_sim_s"] = float("nan")
    _reject(m.JointState, _pack(d), "JointState.t_sim_s", "non-finite")


def test_large_finite_values_whose_sum_overflows_are_accepted():
    d = _raw("JointState")
    d["q"] = [1e308] * 12
    back = m.JointState.decode(_pack(d))
    assert np.isfinite(back.q).all()


@pytest.mark.parametrize("name", sorted(m.MESSAGE_TYPES))
def test_missing_field_rejected(name):
    d = _raw(name)
    field = type(samples()[name])._codecs[-1][0]
    del d[field]
    _reject(m.MESSAGE_TYPES[name], _pack(d), f"{name}.{field}", "missing")


def test_unexpected_field_rejected():
    d = _raw("GripCommand")
    d["force_N"] = 3.0
    _reject(m.GripCommand, _pack(d), "unexpected", "force_N")


@pytest.mark.parametrize(
    "field, value, fragment",
    [
        ("seq", -1, ">= 0"),
        ("seq", 1.5, "expected int"),
        ("epoch", -1, ">= 0"),
        ("epoch", 0.5, "expected int"),
        ("k", True, "expected int"),
        ("q", "abcdef", "expected a list"),
        ("q", ["a"] + [1] * 11, "non-numeric"),
        ("qd", b"\x00" * 96, "expected a list"),
    ],
)
def test_wrong_field_types_rejected(field, value, fragment):
    d = _raw("JointState")
    d[field] = value
    _reject(m.JointState, _pack(d), f"JointState.{field}", fragment)


@pytest.mark.parametrize("value, fragment", [("arm5", "expected one of"), (1, "expected str")])
def test_wrong_arm_rejected(value, fragment):
    d = _raw("TorqueCommand")
    d["arm"] = value
    _reject(m.TorqueCommand, _pack(d), "TorqueCommand.arm", fragment)


def test_camera_frame_size_mismatch_rejected():
    d = _raw("CameraFrame")
    d["data"] = d["data"][:-3]
    _reject(m.CameraFrame, _pack(d), "CameraFrame.data", "expected 230400")


def test_camera_frame_unknown_encoding_rejected():
    d = _raw("CameraFrame")
    d["encoding"] = "yuv422"
    _reject(m.CameraFrame, _pack(d), "CameraFrame.encoding")


def test_timing_batch_length_mismatch_rejected():
    d = _raw("ControllerTiming")
    d["compute_us"] = d["compute_us"][:10]
    _reject(m.ControllerTiming, _pack(d), "ControllerTiming.compute_us", "length 10")
    d = _raw("ControllerTiming")
    d["overrun"][0] = 1
    _reject(m.ControllerTiming, _pack(d), "ControllerTiming.overrun", "bool")


def test_quality_out_of_range_rejected():
    d = _raw("TipEstimate")
    d["quality"] = 1.5
    _reject(m.TipEstimate, _pack(d), "TipEstimate.quality")


def test_ground_truth_non_unit_quaternion_rejected():
    d = _raw("GroundTruth")
    d["quat_W_base"] = [2.0, 0.0, 0.0, 0.0]
    _reject(m.GroundTruth, _pack(d), "GroundTruth.quat_W_base", "unit quaternion")


def test_encode_rejects_wrong_shape():
    bad = m.TorqueCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, k=0, tau=np.zeros(5))
    with pytest.raises(MessageError, match="TorqueCommand.tau"):
        bad.encode()


def test_header_defaults_to_sender_monotonic_clock():
    import time

    before = time.monotonic_ns()
    msg = m.GripCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, close=False, request_id=0)
    after = time.monotonic_ns()
    assert before <= msg.t_mono_ns <= after


def test_the_epoch_is_the_senders_run_by_default_and_round_trips():
    """Every message carries its sender's epoch (a random 64-bit id per process) unless given."""
    msg = m.TorqueCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, k=0, tau=np.zeros(6))
    assert msg.epoch == m.PROCESS_EPOCH and 0 <= m.PROCESS_EPOCH <= m.EPOCH_MAX
    for epoch in (0, m.EPOCH_MAX):
        js = m.JointState(seq=1, t_sim_s=0.0, k=0, q=np.zeros((2, 6)), qd=np.zeros((2, 6)), epoch=epoch)
        assert m.JointState.decode(js.encode()).epoch == epoch
    d = _raw("JointState")
    del d["epoch"]
    _reject(m.JointState, _pack(d), "JointState.epoch", "missing field")


@pytest.mark.parametrize("name", list(samples()))
def test_declared_encoding_names_type_and_schema_and_decodes(name):
    """Every type's encoding (what its publishers declare) says msgpack, the type and the schema
    version, and decoding by the encoding gives the message back."""
    msg = samples()[name]
    enc = m.encoding_of(name)
    assert enc == f"application/msgpack;handover.{name}/{m.SCHEMA_VERSION}"
    assert m.parse_encoding(enc) == (name, m.SCHEMA_VERSION)
    assert_same(m.decode_declared(msg.encode(), enc), msg)


@pytest.mark.parametrize(
    "encoding, fragment",
    [
        ("zenoh/bytes", "not a rig message encoding"),
        ("application/json", "not a rig message encoding"),
        ("application/msgpack", "not a rig message encoding"),
        ("application/msgpack;other.JointState/4", "not a rig message encoding"),
        ("application/msgpack;handover.Foo/4", "unknown message type 'Foo'"),
        (f"application/msgpack;handover.JointState/{m.SCHEMA_VERSION - 1}", "this build reads"),
    ],
)
def test_unknown_or_foreign_encodings_are_reported(encoding, fragment):
    payload = samples()["JointState"].encode()
    with pytest.raises(MessageError, match=fragment):
        m.decode_declared(payload, encoding)


def test_a_payload_that_is_not_its_declared_type_is_refused():
    with pytest.raises(MessageError, match="TorqueCommand.type"):
        m.decode_declared(samples()["JointState"].encode(), m.encoding_of("TorqueCommand"))


def test_torque_command_receive_time_defaults_to_not_given():
    """``t_recv_ns`` (the controller's receive time of the readings, its clock) is 0 when not given."""
    msg = m.TorqueCommand(seq=0, t_sim_s=0.0, arm=Arm.ARM1, k=0, tau=np.zeros(6))
    assert msg.t_recv_ns == 0 and m.TorqueCommand.decode(msg.encode()).t_recv_ns == 0


# ------------------------------------------------------------------------------------------------
# the holes a forgery run found: a float or bool schema, an arm that contradicts its key, clocks
# without bounds; each refused with MessageError and counted as a reject by a service's inbox


@pytest.mark.parametrize("schema", [float(m.SCHEMA_VERSION), True, str(m.SCHEMA_VERSION), None])
def test_schema_must_be_the_int_version(schema):
    d = _raw("TorqueCommand")
    d["schema"] = schema
    _reject(m.TorqueCommand, _pack(d), "TorqueCommand.schema", f"expected schema version {m.SCHEMA_VERSION}")
    d["schema"] = m.SCHEMA_VERSION
    assert m.TorqueCommand.decode(_pack(d)).k == 411  # the same payload with the int version passes


@pytest.mark.parametrize(
    "field, value, fragment",
    [
        ("t_mono_ns", -1, ">= 0"),
        ("t_mono_ns", m.MONO_NS_MAX + 1, f"<= {m.MONO_NS_MAX}"),
        ("t_mono_ns", 2**64 - 1, f"<= {m.MONO_NS_MAX}"),
        ("t_mono_ns", 1e18, "expected int"),
        ("t_recv_ns", -1, ">= 0"),
        ("t_recv_ns", m.MONO_NS_MAX + 1, f"<= {m.MONO_NS_MAX}"),
        ("t_recv_ns", True, "expected int"),
    ],
)
def test_nanosecond_clocks_are_bounded(field, value, fragment):
    d = _raw("TorqueCommand")
    d[field] = value
    _reject(m.TorqueCommand, _pack(d), f"TorqueCommand.{field}", fragment)
    d[field] = m.MONO_NS_MAX  # the bound itself is a clock reading
    assert getattr(m.TorqueCommand.decode(_pack(d)), field) == m.MONO_NS_MAX


def test_an_arm_field_must_be_the_arm_of_its_key():
    rig = "r0"
    for name in ("TorqueCommand", "GripCommand", "GripStatus"):
        msg = samples()[name]  # arm2 or arm1
        row = {"TorqueCommand": "torque_cmd", "GripCommand": "grip_cmd", "GripStatus": "grip_status"}[name]
        m.check_key(msg, keys.key(row, rig, arm=msg.arm))
        other = next(a for a in ARMS if a != msg.arm)
        with pytest.raises(MessageError, match=rf"{name}\.arm: '{msg.arm.key}' contradicts the key it came on"):
            m.check_key(msg, keys.key(row, rig, arm=other))
        with pytest.raises(MessageError, match="no per-arm key"):
            m.check_key(msg, keys.key("plant_fault", rig))
    m.check_key(samples()["JointState"], keys.key("period_state", rig))  # no arm field: nothing to check


class _Sample:
    """What an inbox reads of a zenoh.Sample: ``key_expr`` and ``payload.to_bytes()``."""

    def __init__(self, key_expr: str, data: bytes) -> None:
        self.key_expr = key_expr
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


def test_a_service_inbox_counts_each_forgery_as_a_reject_and_keeps_the_genuine():
    rig = "r0"
    rejects = RejectCounter(logging.getLogger("test"))
    got: queue.SimpleQueue = queue.SimpleQueue()
    inbox = Inbox(m.TorqueCommand, rejects, got)
    arm1, arm2 = keys.key("torque_cmd", rig, arm=Arm.ARM1), keys.key("torque_cmd", rig, arm=Arm.ARM2)
    genuine = samples()["TorqueCommand"]  # arm2
    float_schema, huge_clock = _raw("TorqueCommand"), _raw("TorqueCommand")
    float_schema["schema"] = float(m.SCHEMA_VERSION)
    huge_clock["t_mono_ns"] = 2**64 - 1
    inbox(_Sample(arm2, genuine.encode()))
    inbox(_Sample(arm1, genuine.encode()))  # arm2's command on arm1's key
    inbox(_Sample(arm2, _pack(float_schema)))
    inbox(_Sample(arm2, _pack(huge_clock)))
    assert rejects.counts() == {arm1: 1, arm2: 2}
    assert inbox.received == 1 and got.qsize() == 1 and inbox.latest()[0].arm is Arm.ARM2
