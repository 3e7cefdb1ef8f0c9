"""The live rig in Foxglove: ``handover foxglove`` serves the Foxglove WebSocket protocol, and a client
cannot disturb the rig.

The unit test checks the shipped layout against the server's channels. The live test is one
real-time ``handover up`` with ``handover foxglove`` attached (its own process), two headless clients
connected with the ``foxglove.sdk.v1`` subprotocol (websocket-client; foxglove-sdk 0.30 speaks the
Foxglove WebSocket protocol under that name only: a client that offers only its first name,
``foxglove.websocket.v1``, is refused at the handshake, which the test shows too): one subscribes to
every channel and counts messages per channel, one subscribes to everything and never reads. The hand-over is what it is
without them (docs/testing.md): complete, no safe state, no plant watchdog, the camera at >= 57 fps.
"""

from __future__ import annotations

import json
import struct
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("foxglove", reason="the [foxglove] extra is not installed (pip install -e '.[foxglove]')")

import websocket
from helpers_zenoh import ProcessGroup, free_port_block, session_args, unique_rig

from handover.tools.foxglove import SCENE_TOPIC, TF_TOPIC
from handover.view.foxglove_server import EVENTS, PLOTS, URL_PREFIX
from handover.view.launch import free_port
from shared import keys
from shared.config import RunConfig

SUBPROTOCOL = "foxglove.sdk.v1"
"""The name foxglove-sdk's server accepts; the protocol is the one first named ``foxglove.websocket.v1``."""
OLD_SUBPROTOCOL = "foxglove.websocket.v1"
STATUS_ERROR = 2
"""The level of an error status message."""
MESSAGE_DATA = 0x01
"""The opcode of a binary message-data frame (then: subscription id u32, log time u64, payload)."""
CAMERA_FPS_MIN = 57.0
LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove_layout.json"


class FoxgloveClient:
    """A headless client: subscribes to every channel the server advertises; with ``read`` a thread
    counts the messages per topic and keeps the JSON ones of ``keep`` topics; without, it never reads."""

    def __init__(self, url: str, read: bool = True, keep: tuple[str, ...] = ()) -> None:
        self.ws = websocket.create_connection(url, subprotocols=[SUBPROTOCOL], timeout=10.0)
        self.read = read
        self.keep = keep
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, str] = {}
        self.counts: dict[str, int] = {}
        self.span: dict[str, list[float]] = {}
        """Per topic, the client's monotonic clock (s) at its first and at its latest message."""
        self.kept: dict[str, list] = {t: [] for t in keep}
        self.server_info: dict = {}
        self.first_advertised: set[str] = set()
        """The topics of the server's first advertisement (the channels it had when this client came)."""
        self.errors: list[str] = []
        """The server's error statuses to this client (an unknown channel subscribed, ...)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _advertised(self, channels: list[dict]) -> None:
        subs = []
        for ch in channels:
            sub_id = len(self.subs) + 1
            self.channels[ch["id"]] = ch
            self.subs[sub_id] = ch["topic"]
            subs.append({"id": sub_id, "channelId": ch["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                op, data = self.ws.recv_data()
            except (websocket.WebSocketTimeoutException, websocket.WebSocketConnectionClosedException, OSError):
                if self._stop.is_set():
                    return
                continue
            if op == websocket.ABNF.OPCODE_TEXT:
                msg = json.loads(data)
                if msg.get("op") == "serverInfo":
                    self.server_info = msg
                elif msg.get("op") == "advertise":
                    if not self.channels:
                        self.first_advertised = {ch["topic"] for ch in msg["channels"]}
                    self._advertised(msg["channels"])
                elif msg.get("op") == "status" and msg.get("level") == STATUS_ERROR:
                    self.errors.append(msg.get("message", ""))
                    if not self.read:  # subscribed to everything advertised so far; now it never reads
                        self._stop.wait()
                        return
            elif op == websocket.ABNF.OPCODE_BINARY and data[0] == MESSAGE_DATA:
                sub_id, _log_time = struct.unpack_from("<IQ", data, 1)
                topic = self.subs.get(sub_id, "?")
                self.counts[topic] = self.counts.get(topic, 0) + 1
                self.span.setdefault(topic, [time.monotonic(), 0.0])[1] = time.monotonic()
                if topic in self.kept:
                    self.kept[topic].append(json.loads(bytes(data[13:])))

    def schemas(self) -> dict[str, str]:
        return {ch["topic"]: ch["schemaName"] for ch in self.channels.values()}

    def close(self) -> None:
        self._stop.set()
        self.ws.close()
        self._thread.join(5.0)


@pytest.mark.unit
def test_the_layout_opens_the_servers_channels():
    """docs/foxglove_layout.json (for recordings and the live server alike): every panel of its layout
    tree is configured; the 3D panel, the camera and the event log are on the server's topics, and the
    force plot has the live measured internal force of :data:`PLOTS`."""
    layout = json.loads(LAYOUT.read_text())

    def panels(node):
        return [node] if isinstance(node, str) else panels(node["first"]) + panels(node["second"])

    config = layout["configById"]
    assert sorted(panels(layout["layout"])) == sorted(config)
    assert config["Image!camera"]["imageMode"]["imageTopic"] == keys.topic("camera_frame")
    assert config["RosOut!events"]["topicToRender"] == EVENTS
    assert SCENE_TOPIC in config["3D!rig"]["topics"]
    assert f"{PLOTS}.f_int_N" in {p["value"] for p in config["Plot!force"]["paths"]}
    state_paths = {p["value"].split(".")[0] for k, c in config.items() if k.startswith("Plot!") for p in c["paths"]}
    assert state_paths <= {
        keys.topic("controller_state"),
        keys.topic("controller_timing"),
        keys.topic("ground_truth"),
        PLOTS,
    }


@pytest.mark.unit
def test_the_bridge_declares_every_channel_before_the_rig_runs_and_the_messages_make_none():
    """Every channel is made by ``declare`` (so a client that connects first gets them all in one
    advertisement; docs/viewing.md): 12 of them for the view's streams, the scene's two, the camera,
    six JSON rows, two grippers, the plots and the events; a camera frame drawn after it lands on the
    declared channel with the declared schema, and makes no new one."""
    from handover.view.foxglove_server import IMAGE_SCHEMA, FoxgloveBridge
    from handover.view.live import STREAMS
    from shared.messages import CameraFrame

    bridge = FoxgloveBridge()
    bridge.declare(s.row for s in STREAMS)
    assert sorted(bridge.counts) == sorted(
        [SCENE_TOPIC, TF_TOPIC, "/vision/camera/frame", "/vision/tip_estimate", "/controller/state",
         "/controller/timing", "/eval/ground_truth", "/plant/fault", "/plant/arm1/grip_status",
         "/plant/arm2/grip_status", PLOTS, EVENTS]
    )  # fmt: skip
    assert IMAGE_SCHEMA == "foxglove.CompressedImage"
    frame = CameraFrame(seq=1, t_sim_s=0.5, width=4, height=2, encoding="rgb8", data=bytes(24), t_capture_s=0.5)
    bridge.draw("camera_frame", frame)
    assert len(bridge.counts) == 12 and bridge.counts["/vision/camera/frame"] == 1


def _wait_for_url(proc, timeout_s: float = 60.0) -> str:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        for line in proc.log().splitlines():
            if line.startswith(URL_PREFIX):
                return line[len(URL_PREFIX) :].strip()
        assert proc.running(), proc.log()
        time.sleep(0.1)
    raise AssertionError(f"no URL within {timeout_s} s:\n{proc.log()}")


@pytest.mark.live
def test_a_foxglove_client_on_every_channel_and_one_that_reads_nothing_leave_the_handover_unchanged(tmp_path):
    from handover.live import up

    port_base = free_port_block(4)
    rig = unique_rig("fox")
    port = free_port()
    state_topic = keys.topic("controller_state")
    with ProcessGroup(tmp_path) as procs:
        server = procs.start(
            "foxglove",
            [sys.executable, "-m", "handover.cli", "foxglove", "--port", str(port), *session_args(port_base, rig)],
        )
        url = _wait_for_url(server)
        with pytest.raises(websocket.WebSocketBadStatusException, match="400"):
            websocket.create_connection(url, subprotocols=[OLD_SUBPROTOCOL], timeout=10.0)
        reader = FoxgloveClient(url, keep=(PLOTS, EVENTS))
        lazy = FoxgloveClient(url, read=False)
        try:
            got = up.run_up(up.UpConfig(RunConfig(), port_base=port_base, rig=rig, out_dir=tmp_path / "run"))
        finally:
            reader.close()
            lazy.close()
        procs.stop("foxglove")
    counts = reader.counts
    print({"camera_fps": got["camera_fps"], "counts": counts, "errors": reader.errors})
    # every channel was in the first advertisement, before the rig ran, and no subscription was refused
    assert len(reader.first_advertised) == 12 and reader.first_advertised == set(reader.schemas()), reader.channels
    assert reader.errors == []
    assert got["completed"] is True, got["end"]
    assert got["safe_state_events"] == 0 and got["plant_watchdog_events"] == 0
    assert got["camera_fps"] >= CAMERA_FPS_MIN
    schemas = reader.schemas()
    assert schemas[SCENE_TOPIC] == "foxglove.SceneUpdate" and schemas[TF_TOPIC] == "foxglove.FrameTransforms"
    assert schemas[keys.topic("camera_frame")] == "foxglove.CompressedImage"
    assert schemas[EVENTS] == "foxglove.Log" and schemas[state_topic] == "handover.ControllerState"
    # a stream all through the run of about 14 s (from the first message to the last >= 10 s, at least
    # one a second), of what the feed keeps (the scene at most 30 Hz, the camera at most 10 Hz, every
    # state) less what the server drops for a client that falls behind and what the bridge, at normal
    # priority, did not get to: quiet, 224-307 transforms and 112-134 frames; beside two busy loops
    # 24-144 transforms and 10-89 frames (docs/viewing.md)
    for topic in (SCENE_TOPIC, TF_TOPIC, keys.topic("camera_frame"), state_topic):
        first, last = reader.span[topic]
        assert last - first >= 10.0, (topic, last - first)
    assert counts[SCENE_TOPIC] >= 5 and counts[TF_TOPIC] >= 14 and counts[keys.topic("camera_frame")] >= 10
    assert counts[state_topic] >= 1000
    plots = reader.kept[PLOTS]
    assert any("rho1" in p for p in plots) and any("f_int_N" in p for p in plots)
    assert max(p["rho2"] for p in plots if "rho2" in p) > 0.99  # the hand-over, as the client saw it
    events = [e["message"] for e in reader.kept[EVENTS]]
    assert any("gripper closed" in e for e in events) and any("phase" in e for e in events), events
