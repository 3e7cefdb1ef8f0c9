"""The real rig with the controller's CLOCK_MONOTONIC offset by +-100 s (issue 11), as another host
(or a time namespace: ``unshare --time --monotonic 100``) would have it; plant and vision on the
host's clock. What the issue saw: +100 s made every tick a deadline miss, -100 s gave 0 misses
and negative joint ages that the report dropped (its joint-age check NaN, read as OK). Here:

* the controller's deadline misses and input ages are sane either way (its own clock only);
* the plant's NTP-style estimate of the offset finds the namespace's 100 s within its bound;
* on the same running rig: every key a generic subscriber hears declares its encoding
  (``application/msgpack;handover.<Type>/<schema>``) and a z_sub-like subscriber that goes by the
  encoding decodes every sample without an exception; camera frames (230 kB) arrive with the
  default session settings (QoS on, no low-latency link).

One short run per offset (stopped once ~1,200 ticks are in: no hand-over needed). The generic
subscriber listens to everything (frames and the 1 kHz stream included) only until it has heard
every periodic key and some frames: observing everything costs the rig CPU (vision, on two loaded
cores, then starves and the controller goes safe), as ``handover record`` of every key does. The offset runs
need root and util-linux's ``unshare`` with time namespaces; without them the clock test is
skipped (with the reason) and the others run on one clock.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, session_args, tool_config, unique_rig

from handover.tools.reports import timing_summary
from shared import keys
from shared.arms import ARMS
from shared.errors import MessageError
from shared.messages import SCHEMA_VERSION, CameraFrame, ControllerTiming
from shared.processes import CORE_SERVICES as SERVICES
from shared.service_io import AliveWatcher, query_status

pytestmark = pytest.mark.live

ENV = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
START_TIMEOUT_S = 90.0
"""Deadline for the services to come up and control (model building, EGL) on a loaded 2-core VM."""
TIMING_BATCHES = 40
"""ControllerTiming batches to collect (30 ticks each: ~1,200 ticks, 3.6 s of control)."""
FRAMES = 15
"""Camera frames the generic subscriber waits for (60 Hz nominal; ~0.3 s)."""
OFFSETS_S = (100, -100)


def _time_namespaces() -> str:
    """'' when ``unshare --time --monotonic`` works here, else why not."""
    if os.geteuid() != 0:
        return "time namespaces need root (unshare --time)"
    if shutil.which("unshare") is None:
        return "util-linux unshare not installed"
    r = subprocess.run(["unshare", "--time", "--monotonic", "1", "true"], capture_output=True, text=True)
    return "" if r.returncode == 0 else f"unshare --time refused: {r.stderr.strip()}"


NO_TIME_NS = _time_namespaces()


class _Generic:
    """A subscriber to ``handover/<rig>/**`` that knows nothing of the rig but what the encoding
    says: per key the encodings seen; like stock ``z_sub`` it renders every payload (text as text,
    by ``to_string``; a declared msgpack payload unpacked with plain ``msgpack``), counting any
    exception. Stock z_sub calls ``to_string()`` on everything, which raises on any binary payload
    whatever its encoding: that is why it needs the encoding to know better."""

    def __init__(self, expected: set[str]) -> None:
        self.lock = threading.Lock()
        self.expected = expected
        self.encodings: dict[str, set[str]] = {}
        self.errors: list[str] = []
        self.frames = 0
        self.all_seen = threading.Event()
        """Set once every expected key and :data:`FRAMES` frames were heard."""

    def __call__(self, sample: zenoh.Sample) -> None:
        k, enc = str(sample.key_expr), str(sample.encoding)
        try:
            mime, _, schema = enc.partition(";")
            if mime.startswith("text/") or mime == "application/json":
                sample.payload.to_string()
            elif mime == "application/msgpack":
                d = msgpack.unpackb(sample.payload.to_bytes())
                name, _, version = schema.removeprefix("handover.").partition("/")
                if d.get("type") != name or d.get("schema") != int(version):
                    raise MessageError(f"{k}: payload says {d.get('type')}/{d.get('schema')}, encoding {enc}")
                if name == "CameraFrame":
                    frame = CameraFrame.decode(sample.payload.to_bytes())
                    assert frame.width * frame.height * 3 == len(frame.data) > 64 * 1024
                    self.frames += 1
            else:
                sample.payload.to_bytes()
        except Exception as exc:  # what would have been a traceback in z_sub
            with self.lock:
                self.errors.append(f"{k} ({enc}): {type(exc).__name__}: {exc}")
        with self.lock:
            self.encodings.setdefault(k, set()).add(enc)
            if self.frames >= FRAMES and self.expected <= set(self.encodings):
                self.all_seen.set()


def _periodic_keys(rig: str) -> dict[str, str]:
    """Every periodic key a service publishes, with the encoding its row declares (event keys, grip
    commands, may not occur in a short run)."""
    out = {}
    for row in keys.WIRING:
        if row.kind != "pub" or row.publisher not in SERVICES or row.rate is None:
            continue
        for arm in ARMS if row.per_arm else (None,):
            out[keys.key(row.name, rig, arm=arm)] = f"application/msgpack;handover.{row.message}/{SCHEMA_VERSION}"
    return out


def _cmd(service: str, base: int, rig: str, offset_s: int | None = None) -> list[str]:
    wrap = ["unshare", "--time", "--monotonic", str(offset_s)] if offset_s else []
    return [*wrap, sys.executable, "-m", "handover.cli", service, *session_args(base, rig)]


@pytest.fixture(scope="module", params=OFFSETS_S, ids=lambda s: f"controller{s:+d}s")
def rig_run(request, tmp_path_factory):
    """The three services, the controller's clock offset by the param (if time namespaces work),
    until ~1,200 ticks are in; the generic subscriber's findings and both statuses."""
    offset_s = request.param if not NO_TIME_NS else None
    tmp = tmp_path_factory.mktemp(f"clocks{request.param:+d}")
    base, rig = free_port_block(3), unique_rig("clk")
    generic = _Generic(set(_periodic_keys(rig)))
    timing: list[ControllerTiming] = []
    enough = threading.Event()

    def on_timing(sample: zenoh.Sample) -> None:
        timing.append(ControllerTiming.decode(sample.payload.to_bytes()))
        if len(timing) >= TIMING_BATCHES:
            enough.set()

    with ProcessGroup(tmp) as procs, zenoh.open(tool_config(base)) as session:
        sub_timing = session.declare_subscriber(keys.key("controller_timing", rig), on_timing)
        sub = session.declare_subscriber(keys.everything(rig), generic)
        watcher = AliveWatcher(session, rig)
        procs.start("plant", _cmd("plant", base, rig), ENV)
        procs.start("vision", _cmd("vision", base, rig), ENV)
        procs.start("controller", _cmd("controller", base, rig, offset_s), ENV)
        assert watcher.wait_alive(SERVICES, START_TIMEOUT_S), watcher.alive()
        assert generic.all_seen.wait(START_TIMEOUT_S), (generic.frames, generic.expected - set(generic.encodings))
        sub.undeclare()
        assert enough.wait(START_TIMEOUT_S), f"{len(timing)} timing batches"
        statuses = {s: query_status(session, s, rig, timeout_s=5.0) for s in ("plant", "controller")}
        sub_timing.undeclare()
        watcher.undeclare()
    yield {"offset_s": offset_s, "rig": rig, "generic": generic, "timing": timing, **statuses}


def test_timing_is_sane_with_the_controller_clock_100_s_off(rig_run):
    if rig_run["offset_s"] is None:
        pytest.skip(NO_TIME_NS)
    ctl, plant = rig_run["controller"], rig_run["plant"]
    timing = ctl["timing"]
    assert timing["ticks"] >= TIMING_BATCHES * keys.TIMING_BATCH_TICKS
    # +100 s made every tick a miss: the controller's own deadline is missed rarely if at all
    assert ctl["overruns"] < 0.05 * timing["ticks"], ctl["overruns"]
    # -100 s gave negative joint ages (dropped: NaN): ages since arrival are never negative
    t = {
        n: np.concatenate([getattr(b, n) for b in rig_run["timing"]])
        for n in ("tick", "lateness_us", "compute_us", "joint_age_ms", "tip_age_ms", "overrun")
    }
    assert (t["joint_age_ms"] >= 0.0).all() and np.percentile(t["joint_age_ms"], 99) < 50.0
    assert 0.0 <= timing["joint_age_ms"]["p50"] <= timing["joint_age_ms"]["p99"] < 50.0
    # the timing report of what the controller published: every check has data, misses are rare
    s = timing_summary(t)
    assert all(np.isfinite(c["value"]) and c["level"] != "NO DATA" for c in s["checks"]), s["checks"]
    assert s["deadline_misses"] < 0.05 * s["ticks"]
    # the plant finds the namespace's offset from round trips, within the bound it states
    loop = plant["loop_timing"]
    assert loop["round_trips"] > 500 and loop["round_trips_refused"] == 0
    err_us = abs(loop["clock_offset_ms"] - rig_run["offset_s"] * 1e3) * 1e3
    assert err_us <= loop["clock_offset_bound_us"] + 1.0, (loop["clock_offset_ms"], loop["clock_offset_bound_us"])
    assert loop["clock_offset_bound_us"] < 2000.0
    for leg in ("uplink_us", "downlink_us"):
        assert 0.0 < loop[leg]["p50"] < 3000.0, (leg, loop[leg])
    assert 0.0 < loop["residence_us"]["p50"] < loop["rtt_us"]["p50"] < 3000.0
    assert loop["pairs_in_time"] > loop["pairs_late"], loop


def test_every_key_declares_its_encoding_and_a_generic_subscriber_never_raises(rig_run):
    gen, rig = rig_run["generic"], rig_run["rig"]
    assert gen.errors == []
    expected = _periodic_keys(rig)
    missing = set(expected) - set(gen.encodings)
    assert not missing, missing
    for k, encs in gen.encodings.items():
        row_enc = expected.get(k)
        assert encs == {row_enc} if row_enc else all(e.startswith("application/msgpack;handover.") for e in encs), (
            k,
            encs,
        )


def test_camera_frames_arrive_with_the_default_transport(rig_run):
    """Vision's links are normal transports by default (low-latency would drop every 230 kB frame):
    a subscriber of the frames gets them at the camera's rate, give or take a loaded host."""
    assert rig_run["generic"].frames >= FRAMES  # the fixture waited for them; none lost to a low-latency link
