"""``handover view`` and the Foxglove channels of recordings.

Without a browser or a viewer: the geometry against MuJoCo's own forward kinematics, the Foxglove
channels decoded with the schema the file itself carries (Foxglove's definitions from
``foxglove-schemas-protobuf``), the camera channel against Foxglove's ``RawImage``, the live feed's
decimation and mailbox. With the ``[view]`` extra and Chromium (skipped with the reason otherwise):
``handover up --view`` opened in headless Chromium, and a recording replayed into the view.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import mujoco
import numpy as np
import pytest
from builders import decode_with_file_schema
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from google.protobuf import json_format
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from handover.tools.foxglove import SCENE_TOPIC, TF_TOPIC, add_primitives
from handover.tools.mcap.reader import iter_recorded
from handover.tools.mcap.recorder import McapRecorder
from handover.view.live import PROCESS, STREAMS, Stream, _Mailbox
from shared import keys, security
from shared.geoms import BodyPoser, GeomShape, frame_name, geom_shapes, posed_bodies, rig_model
from shared.messages import CameraFrame, ControllerState, ControllerTiming, SceneState, TipEstimate, encoding_of
from shared.processes import TOOLS

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "handover.cli"]


def _random_qpos(model: mujoco.MjModel, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(model)
    q = data.qpos.copy()
    q[:12] += rng.uniform(-0.8, 0.8, 12)  # both arms' joints
    q[12:15] += rng.uniform(-0.2, 0.2, 3)  # the base's position
    quat = rng.normal(size=4)
    q[15:19] = quat / np.linalg.norm(quat)
    q[19:] += rng.uniform(-0.3, 0.3, model.nq - 19)
    return q


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


@pytest.mark.unit
def test_shapes_posed_by_bodies_match_mujoco():
    """Each geom placed as a viewer places it (body pose, then the geom's pose in the body) lands where
    MuJoCo's own forward kinematics puts it, position and orientation, at a random state."""
    model = rig_model()
    shapes = geom_shapes(model)
    assert len(shapes) == model.ngeom  # every geom of the rig is drawable and visible
    poser = BodyPoser(model, posed_bodies(shapes))
    q = _random_qpos(model)
    p_B, q_B = poser(q)
    data = mujoco.MjData(model)
    data.qpos[:] = q
    mujoco.mj_forward(model, data)
    index = {b: i for i, b in enumerate(poser.bodies)}
    for g, s in enumerate(shapes):
        i = index[s.body]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, q_B[i])
        assert_allclose(p_B[i] + R.reshape(3, 3) @ s.pos_B, data.geom_xpos[g], atol=1e-9)
        mujoco.mju_quat2Mat(R, _quat_mul(q_B[i], s.quat_B))
        assert_allclose(R.reshape(3, 3), data.geom_xmat[g].reshape(3, 3), atol=1e-9)
    with pytest.raises(ValueError, match="nq"):
        poser(q[:-1])


@pytest.mark.unit
def test_recorded_scene_is_foxglove_scene_update_and_transforms(tmp_path):
    """A recorded SceneState adds foxglove.SceneUpdate (every geom, frame-locked to its body) and
    foxglove.FrameTransforms (world -> every moving body, at the plant's qpos), readable with the
    schema the file carries; the JSON channel of the scene is still there, the reader skips the
    protobuf channels' payloads."""
    model = rig_model()
    q = _random_qpos(model)
    path = tmp_path / "scene.mcap"
    with McapRecorder(path, "rig0") as rec:
        for i in range(3):
            rec.write(keys.topic("scene_state"), SceneState(seq=i, t_sim_s=0.5 * i, qpos=q, qvel=None), 10**9 + i)
    updates = decode_with_file_schema(path, SCENE_TOPIC)
    tfs = decode_with_file_schema(path, TF_TOPIC)
    assert [name for name, _ in updates] == ["foxglove.SceneUpdate"] * 2  # t = 0 and t = 1 s (once a second)
    assert [name for name, _ in tfs] == ["foxglove.FrameTransforms"] * 3
    shapes = geom_shapes(model)
    update = updates[0][1]
    assert {e.id for e in update.entities} == {frame_name(s.body) for s in shapes}
    assert all(e.frame_locked and e.frame_id == e.id for e in update.entities)
    n_caps = sum(s.kind == "capsule" for s in shapes)
    n_prims = sum(len(e.cubes) + len(e.spheres) + len(e.cylinders) + len(e.triangles) for e in update.entities)
    assert n_prims == len(shapes) + 2 * n_caps
    poser = BodyPoser(model, tuple(b for b in posed_bodies(shapes) if b != "world"))
    p_W, q_W = poser(q)
    tf = tfs[2][1]
    assert [t.child_frame_id for t in tf.transforms] == [frame_name(b) for b in poser.bodies]
    assert all(t.parent_frame_id == "world" for t in tf.transforms)
    assert tf.transforms[0].timestamp.ToNanoseconds() == 10**9
    got_p = np.array([[t.translation.x, t.translation.y, t.translation.z] for t in tf.transforms])
    got_q = np.array([[t.rotation.w, t.rotation.x, t.rotation.y, t.rotation.z] for t in tf.transforms])
    assert_allclose(got_p, p_W, atol=1e-12)
    assert_allclose(got_q, q_W, atol=1e-12)
    topics = [r.topic for r in iter_recorded(path)]
    assert topics.count(keys.topic("scene_state")) == 3 and topics.count(TF_TOPIC) == 3


def _primitives(kind: str, size, pos=(1.0, 2.0, 3.0), quat=(1.0, 0.0, 0.0, 0.0)) -> SceneEntity:
    """The SceneEntity primitives of one hand-made geom (MuJoCo sizes, pose in its body, quat w x y z)."""
    entity = SceneEntity()
    shape = GeomShape(kind, "b", kind, np.array(size), np.array(pos), np.array(quat), np.array([0.1, 0.2, 0.3, 1.0]))
    add_primitives(entity, shape)
    return entity


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


@pytest.mark.unit
def test_scene_primitives_have_foxglove_sizes_orientations_and_capsule_caps():
    """Foxglove sizes are full extents where MuJoCo's are half sizes and radii; its quaternions are
    x, y, z, w where MuJoCo's are w, x, y, z; a capsule is a cylinder of its half length plus a sphere of
    its radius at each end of its own z axis."""
    # 60 deg about (1, 2, 2) / 3: w = cos 30 deg, (x, y, z) = sin 30 deg (1, 2, 2) / 3
    quat = (np.cos(np.pi / 6), 1 / 6, 1 / 3, 1 / 3)
    box = _primitives("box", (0.1, 0.2, 0.3), quat=quat).cubes[0]
    assert_allclose(_xyz(box.size), [0.2, 0.4, 0.6], atol=1e-15)
    assert_allclose(_xyz(box.pose.position), [1.0, 2.0, 3.0], atol=1e-15)
    o = box.pose.orientation
    assert_allclose([o.x, o.y, o.z, o.w], [1 / 6, 1 / 3, 1 / 3, 0.8660254037844386], atol=1e-15)
    assert_allclose([box.color.r, box.color.g, box.color.b, box.color.a], [0.1, 0.2, 0.3, 1.0], atol=1e-7)
    assert_allclose(_xyz(_primitives("plane", (0.5, 0.7, 0.0)).cubes[0].size), [1.0, 1.4, 0.002], atol=1e-15)
    assert_allclose(_xyz(_primitives("sphere", (0.03, 0.0, 0.0)).spheres[0].size), [0.06] * 3, atol=1e-15)
    ellipsoid = _primitives("ellipsoid", (0.01, 0.02, 0.03)).spheres[0]
    assert_allclose(_xyz(ellipsoid.size), [0.02, 0.04, 0.06], atol=1e-15)
    cylinder = _primitives("cylinder", (0.05, 0.2, 0.0))
    assert len(cylinder.cylinders) == 1 and len(cylinder.spheres) == 0
    assert_allclose(_xyz(cylinder.cylinders[0].size), [0.1, 0.1, 0.4], atol=1e-15)
    # a capsule of radius 5 cm and half length 20 cm at (0, 0, 1), turned 90 deg about x: its z along -y
    c = np.sqrt(0.5)
    capsule = _primitives("capsule", (0.05, 0.2, 0.0), pos=(0.0, 0.0, 1.0), quat=(c, c, 0.0, 0.0))
    assert len(capsule.cylinders) == 1 and len(capsule.spheres) == 2
    assert_allclose(_xyz(capsule.cylinders[0].size), [0.1, 0.1, 0.4], atol=1e-15)
    caps = sorted(_xyz(s.pose.position) for s in capsule.spheres)
    assert_allclose(caps, [[0.0, -0.2, 1.0], [0.0, 0.2, 1.0]], atol=1e-15)
    for cap in capsule.spheres:
        assert_allclose(_xyz(cap.size), [0.1] * 3, atol=1e-15)
    # turned the box's 60 deg about (1, 2, 2) / 3 instead: its z is (0.6885, -0.0664, 0.7222) (scipy's
    # rotation, not the code's), so the caps sit 0.2 m either way along it, and not along the inverse turn
    z = Rotation.from_rotvec(np.pi / 3 * np.array([1.0, 2.0, 2.0]) / 3).apply([0.0, 0.0, 1.0])
    assert_allclose(z, [0.68846, -0.06645, 0.72222], atol=1e-5)
    tilted = _primitives("capsule", (0.05, 0.2, 0.0), pos=(0.0, 0.0, 1.0), quat=quat)
    caps = sorted(_xyz(s.pose.position) for s in tilted.spheres)
    assert_allclose(caps, [[-0.137692, 0.013291, 0.855556], [0.137692, -0.013291, 1.144444]], atol=1e-6)


@pytest.mark.unit
def test_camera_channel_is_foxglove_raw_image(tmp_path):
    """The camera's JSON channel parses as Foxglove's own RawImage (its field names and types, ``data``
    base64 bytes of height x step), the rig's header fields being the only extras."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    img = np.arange(24 * 32 * 3, dtype=np.uint8).reshape(24, 32, 3)
    frame = CameraFrame.from_image(img, seq=4, t_sim_s=1.25, t_capture_s=1.2)
    path = tmp_path / "cam.mcap"
    with McapRecorder(path, "rig0") as rec:
        rec.write(keys.topic("camera_frame"), frame, 1)
    (r,) = list(iter_recorded(path))
    assert r.schema_name == "foxglove.RawImage"
    obj = dict(r.obj)
    extras = {k: obj.pop(k) for k in ("seq", "t_sim_s", "t_capture_s", "t_mono_ns")}
    ts = obj.pop("timestamp")
    msg = json_format.ParseDict(obj, RawImage())  # unknown fields or wrong types raise
    msg.timestamp.FromNanoseconds(ts["sec"] * 10**9 + ts["nsec"])
    assert (msg.width, msg.height, msg.encoding, msg.step) == (32, 24, "rgb8", 96)
    assert msg.data == img.tobytes() and msg.timestamp.ToNanoseconds() == 1_200_000_000
    assert extras["seq"] == 4


@pytest.mark.unit
def test_mailbox_decimates_and_drops_the_oldest():
    """A decimated stream keeps one sample per interval (by receive time) and a full mailbox drops its
    oldest; both counted. Undecodable payloads are counted as rejected, never drawn."""
    now = [0.0]
    box = _Mailbox(Stream("scene_state", 0.1, 2), clock_s=lambda: now[0])
    scene = SceneState(seq=0, t_sim_s=0.0, qpos=np.zeros(3), qvel=None)
    sample = SimpleNamespace(payload=SimpleNamespace(to_bytes=scene.encode), encoding=encoding_of("SceneState"))
    for i in range(10):  # 10 samples in 0.45 s: kept at 0, 0.1, 0.2, 0.3, 0.4 (every other one)
        now[0] = 0.05 * i
        box.offer(sample)
    assert box.counts["received"] == 10 and box.counts["decimated"] == 5
    assert box.counts["overflowed"] == 3 and len(box.items) == 2
    box.items.append((b"garbage", encoding_of("SceneState")))
    got = box.take()
    assert len(got) == 1 and box.counts["rejected"] == 1  # maxlen 2: one good one left, the garbage refused


@pytest.mark.unit
def test_view_subscribes_to_its_rows_of_the_wiring_table():
    """The view's streams are the rows the wiring table lists ``viewer`` among the subscribers of (so
    the table, the README and the secured rig's ACL know it), one stream per row; it never reads the
    1 kHz joint_state; and ``viewer`` is a tool (the ``tool`` identity: its presence keys allowed)."""
    rows = [s.row for s in STREAMS]
    assert len(rows) == len(set(rows))
    assert set(rows) == {r.name for r in keys.subscriptions_of(PROCESS)}
    assert "joint_state" not in rows
    assert PROCESS in TOOLS and security.identity_of(PROCESS) == "tool"
    rights = security.presence_rights("rig0")["tool"]
    assert keys.alive_key(PROCESS, "rig0") in rights["token"] and keys.status_key(PROCESS, "rig0") in rights["status"]


# --------------------------------------------------------------------------------------------------
# with the viewer and a browser
# --------------------------------------------------------------------------------------------------


def _need_view_and_browser() -> str:
    try:
        import rerun  # noqa: F401
    except ImportError:
        pytest.skip("the [view] extra is not installed (pip install -e '.[view]'): no rerun-sdk")
    from handover.view.browser import find_chromium

    chromium, why = find_chromium()
    if chromium is None:
        pytest.skip(why)
    return chromium


def _read_until(stream, prefix: str, proc: subprocess.Popen, timeout_s: float = 120.0) -> str:
    t_end = time.monotonic() + timeout_s  # a bound so a broken start fails instead of hanging
    seen = []
    while time.monotonic() < t_end:
        line = stream.readline()
        if not line:
            break
        seen.append(line)
        if prefix in line:
            return line.split(prefix, 1)[1].strip()
    proc.kill()
    raise AssertionError(f"no {prefix!r} line; got:\n{''.join(seen)}")


def _start(cli_args: list[str], stderr: int) -> subprocess.Popen:
    """``handover CLI_ARGS`` from the repository, stdout piped (text), MuJoCo rendering headless."""
    return subprocess.Popen(
        [*CLI, *cli_args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=stderr,
        text=True,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )


def _stats(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _wait_for(page, cond, what: str, timeout_s: float = 180.0, last=lambda: "") -> None:
    """Pump the page until ``cond()``; AssertionError after ``timeout_s``, with ``last()`` (what was seen)."""
    t_end = time.monotonic() + timeout_s  # a bound so a dead page fails instead of hanging
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"the page never showed {what}: {last()}")
        page.pump(1.0)


def _has_content(path: Path) -> bool:
    """The screenshot's 3D-scene and camera panels hold drawn pixels, not a flat empty panel."""
    import cv2

    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == (1000, 1600)
    h, w = img.shape[:2]
    camera = img[int(0.62 * h) : int(0.95 * h), int(0.05 * w) : int(0.55 * w)]
    scene = img[int(0.1 * h) : int(0.55 * h), int(0.05 * w) : int(0.55 * w)]
    return bool(camera.std() > 20.0 and scene.std() > 20.0)


def _screenshot_when_drawn(page, path: Path, timeout_s: float = 240.0) -> Path:
    """Screenshots every few seconds until the panels are drawn (the page has decoded the data)."""
    t_end = time.monotonic() + timeout_s  # a bound so a page that never draws fails instead of hanging
    while not _has_content(page.screenshot(path)):
        if time.monotonic() > t_end:
            raise AssertionError(f"the page never drew the scene and the camera (last screenshot {path})")
        page.pump(3.0)
    return path


@pytest.mark.live
def test_up_view_in_headless_chromium(tmp_path):
    """``handover up --view PORT`` prints the page's URL; headless Chromium opens it and the page's own
    connection to the viewer's gRPC server streams data while the view draws the scene, the camera,
    the plots and the events; the view runs at normal priority; the screenshot has drawn panels.
    The run is cut short (SIGTERM) once that is seen."""
    from handover.view.browser import Page
    from handover.view.launch import free_port
    from shared.session import free_port_block

    chromium = _need_view_and_browser()
    out = tmp_path / "run"
    web = free_port()
    up_args = ["--view", str(web), "--port-base", str(free_port_block()), "--out", str(out), "--view-hold", "600"]
    proc = _start(["up", *up_args, "--json", "--quiet"], stderr=subprocess.PIPE)
    try:
        url = _read_until(proc.stderr, "view at ", proc)
        assert url.startswith(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp")
        stats_path = out / "view_stats.json"
        with Page(chromium, free_port()) as page:
            page.call("Page.navigate", url=url + "&renderer=webgl")

            seen: dict = {}

            def shown() -> bool:
                logged = _stats(stats_path).get("logged", {})
                page_bytes = page.bytes_from("MessageProxyService/ReadMessages")
                seen.update(logged, page_bytes=page_bytes)
                return (
                    page_bytes > 200_000
                    and logged.get("frame", 0) >= 5
                    and logged.get("scene", 0) >= 30
                    and logged.get("state", 0) >= 100
                    and logged.get("timing", 0) >= 5
                    and logged.get("event", 0) >= 1
                )

            _wait_for(page, shown, "the rig's data", last=lambda: f"{seen} (view stats {stats_path})")
            _screenshot_when_drawn(page, tmp_path / "view_live.png")
        stats = _stats(stats_path)
        assert os.sched_getscheduler(stats["pid"]) == os.SCHED_OTHER  # normal priority
        # declared through the wiring table (Ports): exactly the rows that list the viewer
        assert stats["declared"]["subscribes"] == sorted(r.name for r in keys.subscriptions_of(PROCESS))
        assert all(s["rejected"] == 0 for s in stats["streams"].values())
        assert stats["streams"]["camera_frame"]["decimated"] > 0  # decimated, not every frame drawn
    finally:
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=180)
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["end"]  # the run ended and summarised after the view was stopped


def _small_recording(path: Path) -> None:
    """Two seconds of a made-up but well-formed run: the scene moving, frames, tips, states, timing."""
    model = rig_model()
    q0 = mujoco.MjData(model).qpos.copy()
    with McapRecorder(path, "rig0", image_format="jpeg") as rec:
        for k in range(0, 667, 3):
            t = k * 3e-3
            q = q0.copy()
            q[:12] += 0.3 * np.sin(2 * t)
            rec.write(keys.topic("scene_state"), SceneState(seq=k, t_sim_s=t, qpos=q, qvel=None), int(t * 1e9))
            rho = np.array([1 - t / 2, t / 2])
            rec.write(
                keys.topic("controller_state"),
                ControllerState(
                    seq=k,
                    t_sim_s=t,
                    k=k,
                    phase="switch" if t > 1 else "track_2",
                    rho=rho,
                    f_W_hand=np.ones((2, 3)),
                    theta_hat=np.array([0.01, -0.01]),
                    p_W_base_hat=np.zeros(3),
                    fault="",
                ),
                int(t * 1e9),
            )
            if k % 6 == 0:
                img = np.zeros((240, 320, 3), dtype=np.uint8)
                img[:, :, 0] = np.arange(320) * 255 // 320  # a gradient, moving right frame by frame
                img[:, :, 1] = (np.arange(240) * 255 // 240)[:, None]
                img[:, :, 2] = (k * 3) % 255
                rec.write(
                    keys.topic("camera_frame"),
                    CameraFrame.from_image(img, seq=k, t_sim_s=t, t_capture_s=t),
                    int(t * 1e9),
                )
                rec.write(
                    keys.topic("tip_estimate"),
                    TipEstimate(
                        seq=k,
                        t_sim_s=t,
                        p_W_tip_xy=np.zeros(2),
                        t_capture_s=t,
                        pixel=np.array([160.0 + k / 10, 120.0]),
                        found=True,
                        quality=1.0,
                    ),
                    int(t * 1e9),
                )
            if k % 90 == 0:
                ticks = np.arange(k, k + 30)
                rec.write(
                    keys.topic("controller_timing"),
                    ControllerTiming(
                        seq=k,
                        t_sim_s=t,
                        tick=ticks,
                        lateness_us=np.full(30, 50.0),
                        compute_us=np.full(30, 300.0),
                        joint_age_ms=np.zeros(30),
                        tip_age_ms=np.full(30, 8.0),
                        overrun=np.zeros(30, bool),
                    ),
                    int(t * 1e9),
                )


@pytest.mark.live
def test_replay_into_the_view_in_headless_chromium(tmp_path):
    """``handover view FILE.mcap`` draws a recording's scene, frames, tips, states and timing; the page
    receives them on its gRPC connection."""
    from handover.view.browser import Page
    from handover.view.launch import free_port

    chromium = _need_view_and_browser()
    rec = tmp_path / "small.mcap"
    _small_recording(rec)
    stats_path = tmp_path / "stats.json"
    ports = ["--web-port", str(free_port()), "--grpc-port", str(free_port())]
    proc = _start(["view", str(rec), *ports, "--stats", str(stats_path)], stderr=subprocess.DEVNULL)
    try:
        url = _read_until(proc.stdout, "handover view: ", proc)
        with Page(chromium, free_port()) as page:
            page.call("Page.navigate", url=url + "&renderer=webgl")
            _wait_for(
                page, lambda: stats_path.exists() and page.bytes_from("ReadMessages") > 100_000, "the recording's data"
            )
            _screenshot_when_drawn(page, tmp_path / "view_replay.png")
        drawn = _stats(stats_path)["drawn_by_topic"]
        # decimated as live: scenes at <= 30 Hz of sim time, frames at <= 10 Hz; the rest whole
        assert 55 <= drawn[keys.topic("scene_state")] <= 61 and 19 <= drawn[keys.topic("camera_frame")] <= 21
        assert drawn[keys.topic("controller_state")] == 223 and drawn[keys.topic("tip_estimate")] == 112
        assert drawn[keys.topic("controller_timing")] == 8  # batches read (ticks < 30 not plotted)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=60)
