"""A recording survives its writer: cut anywhere, it reads back to its last whole chunk with every
tool, and a file that is not a recording is a one-line error.

The unit tests cut a recorder's file at every kind of place (inside the header, inside a chunk,
after the metadata) and read it back. The live test is the issue's case: ``handover record`` of a
real-time ``handover up`` killed with SIGKILL 6 s into the run (by sim time, read off the rig's own
joint states), then ``report timing``, ``report handover``, ``replay`` and the view's replay on the
file it left.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from helpers_zenoh import ProcessGroup, free_port_block, session_args, tool_config, unique_rig

from handover.cli import main
from handover.tools.mcap.reader import (
    check_recording,
    iter_recorded,
    read_metadata,
    read_run_config,
    recovery_note,
)
from handover.tools.mcap.recorder import McapRecorder
from handover.tools.mcap.schemas import DEFAULT_FLUSH_INTERVAL_S
from shared import keys
from shared.config import RunConfig
from shared.errors import ConfigError
from shared.messages import MESSAGE_TYPES, JointState

FLUSHED = 50
"""The messages written before the recorder's one flush in :func:`_recording`; 30 more follow unflushed."""


def _recording(path: Path, run: RunConfig) -> None:
    """80 joint states with the run configuration; a flush after the 50th (fake clock); not closed."""
    now = [0.0]
    rec = McapRecorder(path, "r", flush_interval_s=1.0, clock_s=lambda: now[0], run=run)
    for i in range(80):
        if i == FLUSHED - 1:
            now[0] = 1.0
        rec.write(
            "/plant/joint_state", JointState(seq=i, t_sim_s=i * 1e-3, k=i, q=np.zeros((2, 6)), qd=np.zeros((2, 6))), i
        )
    shutil.copy(path, path.with_name("cut.mcap"))  # as a SIGKILL leaves it: the flushed part, no footer
    rec.close()


@pytest.mark.unit
def test_a_recording_cut_anywhere_reads_back_to_its_last_whole_chunk(tmp_path):
    run = RunConfig(seed=7, max_duration_s=3.0)
    whole = tmp_path / "whole.mcap"
    _recording(whole, run)
    cut = tmp_path / "cut.mcap"
    assert check_recording(whole) is True and check_recording(cut) is False
    assert recovery_note(whole) == ""
    note = recovery_note(cut)
    assert f"recovered {FLUSHED} messages" in note and "cut short" in note and str(cut) in note
    assert [r.obj["seq"] for r in iter_recorded(cut)] == list(range(FLUSHED))
    assert read_run_config(cut) == run and read_metadata(cut)["rig"] == "r"
    data = cut.read_bytes()
    # cut once more at every 97th byte: the messages read back are always a prefix, never an exception
    got_lengths = []
    for n in range(9, len(data), 97):
        part = tmp_path / "part.mcap"
        part.write_bytes(data[:n])
        seqs = [r.obj["seq"] for r in iter_recorded(part)]
        assert seqs == list(range(len(seqs)))
        got_lengths.append(len(seqs))
    assert got_lengths[0] == 0 and got_lengths[-1] == FLUSHED  # nothing before the chunk, all of it after


@pytest.mark.unit
@pytest.mark.parametrize(
    "content, says",
    [
        (None, "no such recording"),
        (b"", "an empty file"),
        (b"step,t_s\n0,0.0\n", "not an MCAP recording"),
        (b"\x89MCAP0\r\n\x01\x10", "cut short before its first whole chunk"),
    ],
    ids=["missing", "empty", "foreign", "header only"],
)
def test_a_file_that_is_no_recording_is_a_one_line_error_for_every_tool(tmp_path, capsys, content, says):
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError, match=says):
        recovery_note(path)
    for argv in (["report", "timing", str(path), "--out", str(tmp_path / "t")], ["replay", str(path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err and str(path) in err and "Traceback" not in err, err


# ----- live: a recorder of a real-time run killed with SIGKILL --------------------------------------------

KILL_AT_SIM_S = 6.0
WRITE_GAP_S = 0.25
"""Beyond the flush interval: the time from the kill back to the recorder's last write before it (a
flush follows the first write an interval after the last flush)."""


def _kill_when(session: zenoh.Session, rig: str, pid: int, killed: list[int]) -> zenoh.Subscriber:
    """SIGKILL ``pid`` at the first joint state of sim time >= :data:`KILL_AT_SIM_S`; its wall time
    (ns, the clock of the recorder's log times) into ``killed``."""

    def on_joint(sample: zenoh.Sample) -> None:
        if not killed and JointState.decode(sample.payload.to_bytes()).t_sim_s >= KILL_AT_SIM_S:
            killed.append(time.time_ns())
            os.kill(pid, signal.SIGKILL)

    return session.declare_subscriber(keys.key("joint_state", rig), on_joint)


@pytest.fixture(scope="module")
def killed_recorder(tmp_path_factory) -> dict:
    """One real-time ``handover up --out`` with ``handover record`` of everything attached, the
    recorder killed with SIGKILL at sim time :data:`KILL_AT_SIM_S`: the summary, the recorder's file
    and the run's own ``run.mcap``."""
    from handover.live import up

    tmp = tmp_path_factory.mktemp("killed")
    port_base = free_port_block(4)
    rig = unique_rig("cut")
    path = tmp / "killed.mcap"
    killed: list[int] = []
    with ProcessGroup(tmp) as procs:
        recorder = procs.start(
            "record", [sys.executable, "-m", "handover.cli", "record", str(path), *session_args(port_base, rig)]
        )
        deadline = time.monotonic() + 30.0
        while "messages" not in recorder.log() and time.monotonic() < deadline:  # its first progress line
            assert recorder.running(), recorder.log()
            time.sleep(0.1)
        with zenoh.open(tool_config(port_base)) as session:
            sub = _kill_when(session, rig, recorder.proc.pid, killed)
            got = up.run_up(up.UpConfig(RunConfig(), port_base=port_base, rig=rig, out_dir=tmp / "run"))
            sub.undeclare()
        assert killed and recorder.proc.wait(5.0) == -signal.SIGKILL, recorder.log()
    return {"summary": got, "killed": path, "kill_ns": killed[0], "run_mcap": tmp / "run" / "run.mcap", "tmp": tmp}


@pytest.mark.live
def test_a_recorder_killed_mid_run_leaves_a_file_every_tool_reads(killed_recorder, capsys):
    got, path, tmp = killed_recorder["summary"], killed_recorder["killed"], killed_recorder["tmp"]
    assert got["completed"] is True, got["end"]
    note = recovery_note(path)
    recovered = int(re.search(r"recovered (\d+) messages", note).group(1))
    records = list(iter_recorded(path))
    rig_messages = [r for r in records if r.message_type in MESSAGE_TYPES]
    lost_s = (killed_recorder["kill_ns"] - max(r.log_time_ns for r in records)) * 1e-9
    behind_s = KILL_AT_SIM_S - max(r.publish_time_ns for r in rig_messages) * 1e-9
    with capsys.disabled():
        print({"file_MB": round(path.stat().st_size / 1e6, 1), "recovered": recovered, "lost_s": round(lost_s, 3)})
        print({"recorder_behind_the_rig_s": round(behind_s, 2)})  # its queue: not the file's loss
    assert recovered == len(records)
    assert lost_s <= DEFAULT_FLUSH_INTERVAL_S + WRITE_GAP_S  # at most the flush interval of its writes lost
    assert read_run_config(path) is not None  # asked of the rig and stored within its first second

    capsys.readouterr()
    assert main(["report", "timing", str(path), "--out", str(tmp / "timing")]) in (0, 1)  # 1: a bad verdict
    err = capsys.readouterr().err
    assert "cut short" in err and "Traceback" not in err
    timing = json.loads((tmp / "timing" / "timing_summary.json").read_text())
    batches = [r.obj["tick"] for r in rig_messages if r.message_type == "ControllerTiming"]
    assert timing["ticks"] == sum(len(b) for b in batches) > 0, timing  # every tick the file holds

    assert main(["report", "handover", str(path), "--out", str(tmp / "handover")]) == 0
    (numbers,) = json.loads((tmp / "handover" / "handover_summary.json").read_text())["runs"]
    assert numbers["run_config"] is not None, numbers

    assert main(["replay", str(path), "--rate", "0", *session_args(free_port_block(4), unique_rig("rp"))]) == 0
    published = int(re.search(r"replayed (\d+) messages", capsys.readouterr().out).group(1))
    assert published == len(rig_messages)

    import rerun as rr

    from handover.view.draw import Drawer
    from handover.view.replay import replay

    stream = rr.RecordingStream("handover_test_cut")
    stream.memory_recording()
    drawer = Drawer(stream, RunConfig().period_s)
    drawer.setup()
    drawn = replay(path, drawer)
    assert drawn.get(keys.topic("scene_state"), 0) > 0 and drawn.get(keys.topic("camera_frame"), 0) > 0, drawn


@pytest.mark.live
def test_the_live_runs_own_recording_carries_the_foxglove_scene(killed_recorder):
    """``handover up --out``: run.mcap holds the 3D scene as simulate's does, from the plant's own state
    of each period (its evaluation record), a SceneUpdate and the FrameTransforms of every 3rd tick."""
    from handover.tools.foxglove import SCENE_TOPIC, TF_TOPIC
    from handover.tools.mcap.reader import topic_counts

    path = killed_recorder["run_mcap"]
    assert check_recording(path) is True
    counts = topic_counts(path)
    ticks = counts[keys.topic("controller_state")]
    assert ticks > 4000 and counts[SCENE_TOPIC] >= 1, counts
    assert abs(counts[TF_TOPIC] - ticks / 3) <= 0.01 * ticks, counts
    schemas = {r.topic: r.schema_name for r in iter_recorded(path, [SCENE_TOPIC, TF_TOPIC])}
    assert schemas == {SCENE_TOPIC: "foxglove.SceneUpdate", TF_TOPIC: "foxglove.FrameTransforms"}
