"""``handover sweep`` (issue 19): the grid, the resume from ``runs.jsonl``, the table and figure, and the
same table from a Dask cluster as from the local processes (the runs are deterministic)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")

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
