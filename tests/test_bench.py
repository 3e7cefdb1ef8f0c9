"""The pure helpers of the benchmark scripts (bench/bench_speed.py, bench/bench_zenoh.py) and the
process-tree stopping of bench_zenoh's ``handover up`` children. The benchmarks themselves print
figures; nothing here times anything."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import bench_speed as bs  # bench/ is on pythonpath (pyproject.toml), as the scripts see each other
import bench_zenoh as bz
import numpy as np
import pytest

# ------------------------------------------------------------------------------ bench_speed


@pytest.mark.unit
def test_stats_us_are_numpy_percentiles_in_us():
    rng = np.random.default_rng(3)
    ns = rng.integers(1_000, 900_000, size=1001).tolist()
    s = bs.stats_us(ns)
    assert s["n"] == 1001
    for key, q in (("median", 50), ("p90", 90), ("p99", 99)):
        assert s[key] == pytest.approx(np.percentile(ns, q) * 1e-3, rel=1e-12)
    assert bs.stats_us([]) is None
    assert bs.stats_us([5000]) == {"median": 5.0, "p90": 5.0, "p99": 5.0, "n": 1}


@pytest.mark.unit
def test_ratio_and_median():
    assert bs.ratio(3.0, 2.0) == 1.5
    assert bs.ratio(None, 2.0) is None and bs.ratio(1.0, None) is None and bs.ratio(1.0, 0.0) is None
    assert bs.median([3.0, None, 1.0, 2.0]) == 2.0
    assert bs.median([4.0, 1.0, 2.0, 3.0]) == 2.5
    assert bs.median([None]) is None


@pytest.mark.unit
def test_abab_order_alternates_old_first():
    assert bs.abab_order(2) == ["old", "new", "old", "new"]
    assert bs.abab_order(1) == ["old", "new"]


@pytest.mark.unit
def test_agreement_within_and_beyond_the_tolerance():
    old = {
        "completed": True,
        "max_internal_force_N": 1.57,
        "rms_internal_force_N": 0.17,
        "max_abs_theta_rad": 0.038,
        "tip_updates": 785,
    }
    assert all(r["agree"] for r in bs.agreement(old, dict(old)).values())
    rel, abs_ = bs.AGREEMENT_TOL["max_internal_force_N"]
    limit = rel * 1.57 + abs_
    near = bs.agreement(old, {**old, "max_internal_force_N": 1.57 + 0.9 * limit})
    far = bs.agreement(old, {**old, "max_internal_force_N": 1.57 + 1.1 * limit})
    assert near["max_internal_force_N"]["agree"] and not far["max_internal_force_N"]["agree"]
    assert not bs.agreement(old, {**old, "completed": False})["completed"]["agree"]
    assert not bs.agreement(old, {**old, "tip_updates": 700})["tip_updates"]["agree"]
    missing = bs.agreement(old, {k: v for k, v in old.items() if k != "tip_updates"})
    assert missing["tip_updates"]["agree"] is None


@pytest.mark.unit
def test_pooled_takes_one_side_and_says_why_it_is_missing():
    children = [
        {
            "side": "old",
            "steps": {"Plant.step": {"cpu_ns": [1, 2]}, "Camera.degrade": {"skipped": "AttributeError: x"}},
        },
        {"side": "new", "steps": {"Plant.step": {"cpu_ns": [7]}}},
        {"side": "old", "steps": {"Plant.step": {"cpu_ns": [3]}, "Camera.degrade": {"skipped": "AttributeError: x"}}},
    ]
    assert bs.pooled(children, "old", "Plant.step") == ([1, 2, 3], None)
    assert bs.pooled(children, "new", "Plant.step") == ([7], None)
    assert bs.pooled(children, "old", "Camera.degrade") == ([], "AttributeError: x")
    assert bs.pooled(children, "new", "Camera.degrade") == ([], "not measured")


@pytest.mark.unit
def test_timings_skip_a_step_whose_api_raises_and_keep_the_rest():
    tm = bs.Timings()
    calls = []

    def broken():
        calls.append(1)
        raise TypeError("step() takes 2 positional arguments but 3 were given")

    assert tm.call("A", lambda: 42) == 42
    assert tm.call("B", broken) is None
    assert tm.call("B", broken) is None  # skipped from then on: not called again
    assert len(calls) == 1
    tm.checks["A"] = {"replay_qpos_error": 0.0}
    res = tm.result(("A", "B", "C"))
    assert len(res["A"]["cpu_ns"]) == 1 and res["A"]["cpu_ns"][0] >= 0 and res["A"]["replay_qpos_error"] == 0.0
    assert res["B"] == {"skipped": "TypeError: step() takes 2 positional arguments but 3 were given"}
    assert res["C"] == {"cpu_ns": []}


@pytest.mark.unit
def test_figures_ratios_and_targets_from_children():
    def child(side, loop_cpu, step_ns):
        summary = {
            "completed": True,
            "max_internal_force_N": 1.5,
            "rms_internal_force_N": 0.2,
            "max_abs_theta_rad": 0.04,
            "tip_updates": 780,
        }
        return {
            "side": side,
            "files": {"handover": f"/{side}/handover/__init__.py"},
            "import_cpu_s": 1.0,
            "host": {"mj_step_us": 10.0},
            "simulate": {
                "sim_s": 10.0,
                "run_cpu_s": loop_cpu + 0.5,
                "loop_cpu_s": loop_cpu,
                "process_cpu_s": loop_cpu + 2.0,
                "loop_wall_s": 2.0,
                "summary": summary,
            },
            "steps": {"Plant.step": {"cpu_ns": step_ns}},
        }

    children = [child("old", 8.0, [100_000] * 10), child("new", 2.0, [20_000] * 10)]
    res = bs.figures(children, {"old": "rev", "new": "here"}, None)
    assert res["simulate"]["loop_cpu_per_sim_s"] == {"old": 0.8, "new": 0.2, "ratio": pytest.approx(0.25)}
    assert res["steps"]["Plant.step"]["ratio"]["median"] == pytest.approx(0.2)
    assert res["steps"]["Camera.degrade"]["old"] == {"skipped": "not measured"}
    cut = res["targets"]["simulate CPU cut, loop (old/new CPU per sim s)"]
    assert cut["value"] == pytest.approx(4.0) and cut["met"]
    assert res["targets"]["simulate x real time, wall (new)"]["value"] == 5.0
    assert not res["targets"]["simulate x real time, wall (new)"]["met"]
    assert all(r["agree"] for r in res["agreement"].values())


# ------------------------------------------------------------------------------ bench_zenoh


@pytest.mark.unit
def test_parse_stat_with_spaces_and_parentheses_in_the_command():
    # fields 3.. after the command: state, ppid (4), ..., starttime (22)
    text = "4242 (a (weird) name) S 17 4242 4242 0 -1 4194560 " + " ".join(["0"] * 12) + " 987654 123 456"
    assert bz.parse_stat(text) == (17, 987654)


@pytest.mark.unit
def test_descendants_walks_the_whole_tree_below_the_root():
    table = {1: (0, 1), 10: (1, 5), 11: (10, 6), 12: (11, 7), 13: (10, 8), 20: (1, 9)}
    assert bz.descendants(table, 10) == {(11, 6), (12, 7), (13, 8)}
    assert bz.descendants(table, 12) == set()


@pytest.mark.live
def test_descendants_of_this_process_in_the_real_proc_table():
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import subprocess, sys; p = subprocess.Popen(['sleep', '30']); print(p.pid, flush=True); p.wait()",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        grandchild = int(child.stdout.readline())
        pids = {p for p, _ in bz.descendants(bz.proc_table(), child.pid)}
        assert grandchild in pids
    finally:
        stopped = bz.stop_stragglers(bz.descendants(bz.proc_table(), child.pid))
        child.wait()
    assert stopped == [grandchild]  # the child itself (the root) is not its own descendant
    assert not Path(f"/proc/{grandchild}").exists()  # killed, and reaped by the child


@pytest.mark.live
def test_stop_stragglers_kills_one_that_ignores_sigterm(monkeypatch):
    monkeypatch.setattr(bz, "STRAGGLER_GRACE_S", 0.5)
    p = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN);"
            " print('ready', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert p.stdout.readline().strip() == "ready"
    start = bz.parse_stat(Path(f"/proc/{p.pid}/stat").read_text())[1]
    assert bz.stop_stragglers({(p.pid, start)}) == [p.pid]
    assert p.wait() == -9  # SIGTERM ignored, so SIGKILL after the grace
    assert bz.stop_stragglers({(p.pid, start)}) == []  # gone (or the pid reused: another start time)


@pytest.mark.unit
def test_last_json_line_skips_log_lines():
    text = 'WARNING something\n{"completed": true, "camera_fps": 59.8}\nnot json {\n{broken\n'
    assert bz.last_json_line(text) == {"completed": True, "camera_fps": 59.8}
    assert bz.last_json_line("no summary\n") is None


@pytest.mark.unit
def test_up_figures_misses_per_1000_ticks_and_missing_fields():
    s = {
        "completed": True,
        "camera_fps": 58.0,
        "safe_state_events": 0,
        "plant_watchdog_events": 1,
        "deadline_misses": 3,
        "controller_ticks": 4000,
        "tip_age_ms": {"p50": 30.0, "p99": 45.5},
    }
    f = bz.up_figures(s)
    assert f["misses_per_1k_ticks"] == pytest.approx(0.75)
    assert (f["tip_age_p99_ms"], f["watchdog_events"], f["completed"]) == (45.5, 1, True)
    empty = bz.up_figures(None)
    assert empty["completed"] is False and empty["misses_per_1k_ticks"] is None and empty["camera_fps"] is None


@pytest.mark.unit
def test_targets_16_judge_each_figure_of_the_parts_that_ran():
    results = {
        "cpus0": {
            "completed": True,
            "returned": True,
            "camera_fps": 40.0,
            "safe_state_events": 0,
            "watchdog_events": 0,
            "misses_per_1k_ticks": 2.0,
            "tip_age_p99_ms": None,
        },
        "rig": {"services_cores": [0.4, 0.6]},
    }
    rows = bz.targets_16(results)
    assert {r["part"] for r in rows.values()} == {"cpus0", "rig"}
    assert rows["one CPU: completes"]["met"] is True
    assert rows["one CPU: camera >= 57 fps"]["met"] is False
    assert rows["one CPU: 0 safe-state episodes"]["met"] is True
    assert rows["one CPU: deadline misses <= 1 per 1,000 ticks"]["met"] is False
    assert rows["one CPU: tip age p99 <= 47 ms"]["met"] is False  # no figure: not met
    assert rows["one CPU: tip age p99 <= 47 ms"]["missing"] and not rows["one CPU: completes"]["missing"]
    assert rows["two CPUs: services <= 0.5 core"]["value"] == 0.6
    assert rows["two CPUs: services <= 0.5 core"]["met"] is False
    assert bz.judge(False, True, "==") is False and bz.judge(8.0, 8.0, ">=") is True


@pytest.mark.unit
def test_select_parts_from_the_issue_flags():
    parse = bz.build_parser().parse_args
    assert bz.select_parts(parse(["--cpus", "0", "--busy", "2"])) == ["cpus0", "busy2"]
    assert bz.select_parts(parse(["--cpus", "0", "--parts", "speed"])) == ["speed", "cpus0"]
    assert bz.select_parts(parse([])) == list(bz.PARTS)
    assert bz.select_parts(parse(["--messages"])) == ["messages"]
