"""``handover sweep`` (issue 19): the grid, the resume from ``runs.jsonl``, the table and figure, and the
same table from a Dask cluster as from the local processes (the runs are deterministic)."""

from __future__ import annotations

import json

import pytest

from handover import cli, sweep
from shared.config import RunConfig
from shared.errors import ConfigError

SHORT = RunConfig(max_duration_s=0.3)
"""A run this short ends before the hand-over: a lean point (about 2 s of model building and IK)."""
SMALL_GRID = [("switching", ["dbf", "hard"]), ("seed", ["0", "1"])]
HANDOVER = RunConfig(max_duration_s=5.0, model_error="rough")
"""Long enough for the second grasp and the start of the switch (the internal force exists from 4.2 s)."""


def _wall_free(rows):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.mark.unit
def test_the_grid_is_the_product_of_its_axes_in_order():
    points = sweep.grid_points(SHORT, [("model_error", ["none", "rough"]), *SMALL_GRID])
    assert len(points) == 8
    assert [dict(p.axes) for p in points[:2]] == [
        {"model_error": "none", "switching": "dbf", "seed": 0},
        {"model_error": "none", "switching": "dbf", "seed": 1},
    ]
    assert points[-1].run == RunConfig(max_duration_s=0.3, model_error="rough", switching="hard", seed=1)
    assert len({p.key for p in points}) == 8
    with pytest.raises(ConfigError, match="no_such_field"):
        sweep.grid_points(SHORT, [("no_such_field", ["1"])])
    with pytest.raises(ConfigError, match="switching"):
        sweep.grid_points(SHORT, [("switching", ["dbf", "soft"])])


@pytest.mark.live
def test_an_interrupted_sweep_resumes_from_the_rows_written(tmp_path):
    points = sweep.grid_points(SHORT, [("seed", ["0", "1"])])
    calls = []
    rows = sweep.execute(points, tmp_path, jobs=1, progress=lambda done, total, row: calls.append((done, total)))
    assert calls == [(0, 2), (1, 2), (2, 2)]
    assert [r["config"]["seed"] for r in rows] == [0, 1] and not any(r["completed"] for r in rows)
    # interrupted: the second run's line torn half-way, as a killed sweep may leave it
    path = tmp_path / sweep.ROWS_FILE
    first, second = path.read_text().splitlines()
    path.write_text(first + "\n" + second[: len(second) // 2])
    calls.clear()
    again = sweep.execute(points, tmp_path, jobs=1, progress=lambda done, total, row: calls.append((done, total)))
    assert calls == [(1, 2), (2, 2)]  # only the torn run ran again
    assert _wall_free(again) == _wall_free(rows)
    # the file itself: the rerun's row on a line of its own (not appended onto the fragment), every line a row
    text = path.read_text()
    assert text.endswith("\n") and len(text.splitlines()) == 2
    assert _wall_free([json.loads(line) for line in text.splitlines()]) == _wall_free(rows)
    assert set(sweep.read_rows(path)) == {p.key for p in points}
    calls.clear()
    third = sweep.execute(points, tmp_path, jobs=1, progress=lambda done, total, row: calls.append((done, total)))
    assert calls == [(2, 2)]  # a second resume runs nothing
    assert path.read_text() == text and _wall_free(third) == _wall_free(rows)


def _row(
    point, error_scale, completed, f_max=None, f_rms=None, tilt=None, jump=None, error="", switch=None, sharing=None
):
    """A hand-made row of ``point`` (the fields the table reads; None: the run gave none)."""
    return {
        "config": point.run.as_dict(),
        "error_scale": error_scale,
        "completed": completed,
        "max_internal_force_N": f_max,
        "rms_internal_force_N": f_rms,
        "max_abs_theta_rad": tilt,
        "max_force_jump_N": jump,
        "t_rho1_below_0.1_s": switch,
        "max_internal_force_sharing_N": sharing,
        "error": error,
    }


@pytest.mark.unit
def test_the_table_groups_over_the_seeds_with_rates_means_and_worsts_of_known_rows():
    """Two groups of three seeds. ``none``: 1 N and 5 N completed, 2 N not completed (it fell), so one run
    of three is completed under 4 N; ``rough``: a run that broke (no values), 3.9 N and 4.0 N completed
    (4.0 is not under 4 N)."""
    points = sweep.grid_points(SHORT, [("model_error", ["none", "rough"]), ("seed", ["0", "1", "2"])])
    rows = [
        _row(points[0], 0.0, True, 1.0, 0.5, 0.01, 0.2, switch=4.0, sharing=0.25),
        _row(points[1], 0.0, True, 5.0, 1.5, 0.03, 0.4, switch=5.0, sharing=0.75),
        _row(points[2], 0.0, False, 2.0, 1.0, 0.50, 0.6),
        _row(points[3], 3.0, False, error="SimulationDiverged: the base left the workspace"),
        _row(points[4], 3.0, True, 3.9, 2.0, 0.02, 1.0),
        _row(points[5], 3.0, True, 4.0, 3.0, 0.04, 2.0),
    ]
    groups = sweep.table(points, rows)
    assert [(g["model_error"], g["error_scale"], g["runs"]) for g in groups] == [("none", 0.0, 3), ("rough", 3.0, 3)]
    assert all("seed" not in g for g in groups)
    none, rough = groups
    assert none["completion_rate"] == pytest.approx(2 / 3) and rough["completion_rate"] == pytest.approx(2 / 3)
    assert none["below_4N_rate"] == pytest.approx(1 / 3) and rough["below_4N_rate"] == pytest.approx(1 / 3)
    assert none["f_int_max_mean_N"] == pytest.approx(8 / 3) and none["f_int_max_worst_N"] == 5.0
    assert rough["f_int_max_mean_N"] == pytest.approx(3.95) and rough["f_int_max_worst_N"] == 4.0
    assert none["f_int_max_std_N"] == pytest.approx(1.699673) and rough["f_int_max_std_N"] == pytest.approx(0.05)
    assert none["f_int_rms_mean_N"] == pytest.approx(1.0) and rough["f_int_rms_mean_N"] == pytest.approx(2.5)
    assert none["tilt_max_mean_rad"] == pytest.approx(0.18) and none["tilt_max_worst_rad"] == 0.5
    assert rough["tilt_max_mean_rad"] == pytest.approx(0.03) and rough["tilt_max_worst_rad"] == 0.04
    assert none["force_jump_mean_N"] == pytest.approx(0.4) and rough["force_jump_mean_N"] == pytest.approx(1.5)
    md = sweep.markdown(groups).splitlines()
    assert md[0].startswith("| model_error | error_scale | runs | completion_rate | below_4N_rate |")
    assert none["switch_time_mean_s"] == pytest.approx(4.5) and rough["switch_time_mean_s"] is None
    assert none["f_int_sharing_max_mean_N"] == pytest.approx(0.5) and none["f_int_sharing_max_std_N"] == 0.25
    assert md[2] == "| none | 0 | 3 | 0.667 | 0.333 | 2.67 | 5 | 1.7 | 1 | 0.18 | 0.5 | 0.4 | 4.5 | 0.5 | 0.25 |"


@pytest.mark.unit
def test_a_period_axis_in_ms_and_a_camera_at_the_period_make_their_own_points():
    """``--period-ms 1,8 --camera-rate-hz 60,period``: four points per seed; the camera "at the period"
    is 1000 Hz at 1 ms and 125 Hz at 8 ms, its axis value the word (one group per camera mode), the K
    re-designed at each period (the printed one is for 3 ms only); a period
    that is not a positive number of ms is refused with the flag's name."""
    import argparse

    from handover.commands import sweep as command

    parser = argparse.ArgumentParser()
    command.add_arguments(parser)
    args = parser.parse_args(["--period-ms", "1,8", "--camera-rate-hz", "60,period", "--out", "x"])
    points = sweep.grid_points(RunConfig(max_duration_s=0.3, design="redesign"), command.axes_of(args))
    got = [(p.run.period_s, p.run.camera_rate_hz, dict(p.axes)["camera_rate_hz"]) for p in points]
    assert got == [(0.001, 60.0, 60.0), (0.001, 1000.0, "period"), (0.008, 60.0, 60.0), (0.008, 125.0, "period")]
    for bad in ("0", "-3", "fast"):
        args = parser.parse_args(["--period-ms", bad, "--out", "x"])
        with pytest.raises(ConfigError, match="--period-ms"):
            command.axes_of(args)


@pytest.mark.unit
@pytest.mark.parametrize("kept", [1, 0])
def test_a_resume_after_a_torn_last_line_writes_each_rerun_on_a_line_of_its_own(tmp_path, monkeypatch, kept):
    """The runner replaced by hand-made rows (seed s: ``s + 1`` N; no process, no run), the file's own
    handling is real: ``runs.jsonl`` holds ``kept`` whole rows of three seeds, then half of the next row (a
    killed sweep). The resume runs the torn point and the rest once, each row on its own line, every line
    a row; a second resume runs nothing and leaves the file as it was."""
    points = sweep.grid_points(SHORT, [("seed", ["0", "1", "2"])])
    ran = []

    def fake_local(configs, jobs):
        for config in configs:
            ran.append(config["seed"])
            yield _row(points[config["seed"]], 0.0, True, 1.0 + config["seed"], 0.5, 0.01, 0.1)

    monkeypatch.setattr(sweep, "_local", fake_local)
    path = tmp_path / sweep.ROWS_FILE
    whole = [json.dumps(_row(points[s], 0.0, True, 1.0 + s, 0.5, 0.01, 0.1)) for s in range(kept)]
    torn = json.dumps(_row(points[kept], 0.0, True, 1.0 + kept, 0.5, 0.01, 0.1))
    path.write_text("".join(line + "\n" for line in whole) + torn[: len(torn) // 2])
    rows = sweep.execute(points, tmp_path, jobs=1)
    assert ran == list(range(kept, 3))
    assert [r["max_internal_force_N"] for r in rows] == [1.0, 2.0, 3.0]
    text = path.read_text()
    lines = text.splitlines()
    assert text.endswith("\n") and len(lines) == 3
    assert [json.loads(line)["config"]["seed"] for line in lines] == [0, 1, 2]
    ran.clear()
    assert sweep.execute(points, tmp_path, jobs=1) == rows and ran == []
    assert path.read_text() == text


@pytest.mark.live
def test_the_command_writes_the_table_and_the_figure(tmp_path, capsys):
    out = tmp_path / "sweep"
    args = ["sweep", "--model-error", "none,calibrated", "--seeds", "1", "--set", "max_duration_s=0.3"]
    assert cli.main([*args, "--out", str(out), "--jobs", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    groups = json.loads((out / "table.json").read_text())
    assert [(g["model_error"], g["error_scale"], g["runs"]) for g in groups] == [
        ("none", 0.0, 1),
        ("calibrated", 1.0, 1),
    ]
    assert groups[0]["completion_rate"] == 0.0 and groups[0]["f_int_max_mean_N"] is None  # 0.3 s: no hand-over
    assert (out / "table.md").read_text() in printed
    assert (out / "sweep.png").stat().st_size > 10_000


@pytest.mark.live
def test_a_dask_cluster_gives_the_local_table(tmp_path):
    distributed = pytest.importorskip(
        "dask.distributed", reason="the optional extra [sweep] (dask[distributed]) is not installed"
    )
    points = sweep.grid_points(HANDOVER, SMALL_GRID)
    local = sweep.execute(points, tmp_path / "local", jobs=2)
    with distributed.LocalCluster(processes=True, n_workers=2, threads_per_worker=1, dashboard_address=None) as c:
        remote = sweep.execute(points, tmp_path / "dask", scheduler=c.scheduler_address)
    assert all(r["max_internal_force_N"] is not None for r in local)  # the two-hand phase was reached
    assert _wall_free(remote) == _wall_free(local)
    assert sweep.table(points, remote) == sweep.table(points, local)
    assert sweep.markdown(sweep.table(points, remote)) == sweep.markdown(sweep.table(points, local))
