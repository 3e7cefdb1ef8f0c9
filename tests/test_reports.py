"""Reports from MCAP recordings: timing jitter, the paper's Figures 4/5, camera video.

Recordings are synthesised with known contents, so every number a report prints can be
recomputed here from the data. Each carries its run configuration, as every recording of the rig
does; the reports take the period from it (a 6 ms run is reported at 6 ms without a flag), and
an old recording without one needs ``--period-ms``.
"""

from __future__ import annotations

import json
import time

import cv2
import numpy as np
import pytest
from numpy.testing import assert_allclose

from handover.cli import main
from handover.metrics import summarise
from handover.tools.mcap.reader import iter_recorded
from handover.tools.mcap.recorder import McapRecorder
from handover.tools.mcap.writer import write_sim_mcap
from handover.tools.reports import TimingThresholds, load_run, load_timing, timing_summary, timing_thresholds
from shared.config import DEFAULTS, RunConfig
from shared.messages import CameraFrame, ControllerTiming, TipEstimate
from shared.paper import CONTROL_PERIOD_S

pytestmark = pytest.mark.unit

PERIOD_US = CONTROL_PERIOD_S * 1e6


def _timing_data(n: int = 3000, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lateness = rng.gamma(2.0, 60.0, n)
    lateness[[500, 1700, 2900]] = [2800.0, 4000.0, 3100.0]  # three late wake-ups: deadline misses
    compute = rng.normal(400.0, 40.0, n).clip(50.0)
    joint_age = rng.uniform(0.0, 1.0, n)
    tip_age = rng.uniform(15.0, 38.0, n)
    tip_age[:20] = -1.0  # no tip estimate yet
    overrun = np.zeros(n, dtype=bool)
    overrun[1200] = True  # flagged by the controller although in time
    tick = np.arange(n, dtype=np.int64) + 10
    tick = np.delete(tick, [100, 101])  # two ticks skipped by the deadline clock
    keep = np.ones(n, dtype=bool)
    keep[[100, 101]] = False
    return {
        "tick": tick,
        "lateness_us": lateness[keep],
        "compute_us": compute[keep],
        "joint_age_ms": joint_age[keep],
        "tip_age_ms": tip_age[keep],
        "overrun": overrun[keep],
    }


SIX_MS = RunConfig(period_s=0.006, design="redesign", camera_rate_hz=50.0, seed=3)
"""A run at twice the paper's period (the printed K is 3 ms only: the redesigned one)."""


def _write_timing(path, d, batch: int = 30, run: RunConfig | None = DEFAULTS) -> None:
    """``d`` as ControllerTiming batches; ``run``: the recording's run configuration (None: an old file)."""
    period_s = run.period_s if run is not None else CONTROL_PERIOD_S
    with McapRecorder(path, "r0", run=run) as rec:
        for j, i in enumerate(range(0, d["tick"].size, batch)):
            sl = slice(i, i + batch)
            msg = ControllerTiming(
                seq=j,
                t_sim_s=float(d["tick"][i]) * period_s,
                tick=d["tick"][sl],
                lateness_us=d["lateness_us"][sl],
                compute_us=d["compute_us"][sl],
                joint_age_ms=d["joint_age_ms"][sl],
                tip_age_ms=d["tip_age_ms"][sl],
                overrun=d["overrun"][sl],
            )
            rec.write("/controller/timing", msg, time.time_ns())


def test_timing_report_numbers_equal_the_data(tmp_path, capsys):
    d = _timing_data()
    path = tmp_path / "timing.mcap"
    _write_timing(path, d)
    out = tmp_path / "rep"
    code = main(["report", "timing", str(path), "--out", str(out)])
    printed = capsys.readouterr().out
    s = json.loads((out / "timing_summary.json").read_text())
    for name in ("timing_hist.png", "timing_series.png", "timing.md"):
        assert (out / name).stat().st_size > 1000, name
    assert s["ticks"] == d["tick"].size
    assert s["ticks_missing"] == 2
    for name in ("lateness_us", "compute_us"):
        p50, p99, p999 = np.percentile(d[name], [50, 99, 99.9])
        assert_allclose(
            [s[name]["p50"], s[name]["p99"], s[name]["p99.9"], s[name]["max"]],
            [p50, p99, p999, d[name].max()],
            rtol=1e-12,
        )
    tip = d["tip_age_ms"][d["tip_age_ms"] >= 0.0]
    assert s["tip_age_ms"]["n"] == tip.size
    assert_allclose(s["tip_age_ms"]["p99"], np.percentile(tip, 99), rtol=1e-12)
    miss = d["overrun"] | (d["lateness_us"] + d["compute_us"] > PERIOD_US)
    assert s["deadline_misses"] == int(miss.sum()) == 4
    assert_allclose(s["miss_times_s"], d["tick"][miss] * CONTROL_PERIOD_S, atol=1e-6)
    # periodicity over consecutive ticks only (the skipped pair is excluded)
    wake = d["tick"] * PERIOD_US + d["lateness_us"]
    ok = np.diff(d["tick"]) == 1
    assert_allclose(s["period_mean_us"], np.diff(wake)[ok].mean(), rtol=1e-12)
    # verdict: miss fraction 4/2998 > 1e-3 (warn) and < 1e-2; lateness p99 < 750 us; compute p99 < 1500 us
    levels = {c["check"]: c["level"] for c in s["checks"]}
    assert levels["deadline misses (fraction)"] == "WARN"
    assert levels["periodicity (lateness p99)"] == "OK"
    assert s["verdict"] == "WARN"
    assert code == 0
    assert "**Verdict: WARN**" in printed and "deadline misses (fraction)" in printed


def test_a_six_ms_recording_is_reported_at_six_ms_without_a_flag(tmp_path):
    """The period comes from the recording's run configuration: at 6 ms the three late wake-ups of
    the data (2.8-4 ms late, ~0.4 ms compute) are in time, only the flagged overrun is a miss, and
    the miss is dated at tick x 6 ms; the same data recorded at 3 ms has 4 misses."""
    d = _timing_data()
    for run, misses in ((SIX_MS, 1), (DEFAULTS, 4)):
        path = tmp_path / f"t{run.period_s * 1e3:g}.mcap"
        _write_timing(path, d, run=run)
        out = tmp_path / f"rep{run.period_s * 1e3:g}"
        assert main(["report", "timing", str(path), "--out", str(out)]) == 0
        s = json.loads((out / "timing_summary.json").read_text())
        assert s["period_us"] == pytest.approx(run.period_s * 1e6, abs=1e-6)
        assert s["thresholds"]["period_s"] == run.period_s
        assert s["run_config"] == run.as_dict()
        miss = d["overrun"] | (d["lateness_us"] + d["compute_us"] > run.period_s * 1e6)
        assert s["deadline_misses"] == int(miss.sum()) == misses
        assert_allclose(s["miss_times_s"], d["tick"][miss] * run.period_s, atol=1e-6)
        assert f"period {run.period_s * 1e6:.0f} us from the recording" in (out / "timing.md").read_text()


def test_a_recording_without_a_run_configuration_needs_the_period_flag(tmp_path, capsys):
    """An old file (no run configuration): a clear error naming --period-ms, then the flag gives the
    period; a flag that contradicts a recorded run configuration is refused."""
    d = _timing_data()
    old = tmp_path / "old.mcap"
    _write_timing(old, d, run=None)
    assert main(["report", "timing", str(old), "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "carries no run configuration" in err and "--period-ms" in err
    assert main(["report", "timing", str(old), "--out", str(tmp_path / "b"), "--period-ms", "6"]) == 0
    s = json.loads((tmp_path / "b" / "timing_summary.json").read_text())
    assert s["period_us"] == pytest.approx(6000.0) and s["run_config"] is None and s["deadline_misses"] == 1
    assert "period 6000 us as given" in (tmp_path / "b" / "timing.md").read_text()
    recorded = tmp_path / "six.mcap"
    _write_timing(recorded, d, run=SIX_MS)
    assert main(["report", "timing", str(recorded), "--out", str(tmp_path / "c"), "--period-ms", "3"]) == 2
    assert "recorded with period_s = 0.006 s" in capsys.readouterr().err
    assert main(["report", "timing", str(recorded), "--out", str(tmp_path / "c"), "--period-ms", "6"]) == 0


def test_timing_verdict_error_above_error_threshold():
    d = _timing_data()
    th = TimingThresholds(compute_p99_warn_us=100.0, compute_p99_error_us=200.0)
    s = timing_summary(d, th)
    assert {c["check"]: c["level"] for c in s["checks"]}["execution time (compute p99)"] == "ERROR"
    assert s["verdict"] == "ERROR"


def test_a_check_without_data_is_no_data_never_ok():
    """Ages never seen (all -1) or no ticks at all: the check says NO DATA and so does the verdict,
    where a NaN once read as OK (issue 11: the joint-age check of a run whose ages were dropped)."""
    d = _timing_data()
    d["joint_age_ms"] = np.full(d["tick"].size, -1.0)
    d["overrun"][:] = False
    d["lateness_us"] = np.minimum(d["lateness_us"], 100.0)
    s = timing_summary(d)
    levels = {c["check"]: c["level"] for c in s["checks"]}
    assert levels["joint state age"] == "NO DATA" and s["joint_age_ms"]["n"] == 0
    assert {lv for name, lv in levels.items() if name != "joint state age"} == {"OK"}
    assert s["verdict"] == "NO DATA"
    empty = timing_summary({n: v[:0] for n, v in d.items()})
    assert {c["level"] for c in empty["checks"]} == {"NO DATA"} and empty["verdict"] == "NO DATA"
    d["compute_us"] = d["compute_us"] + 2000.0  # a WARN elsewhere outranks the missing figure
    assert timing_summary(d)["verdict"] in ("WARN", "ERROR")


def test_the_report_and_the_up_summary_count_the_same_deadline_misses():
    """One definition (shared.rt.deadline_misses): in real time a tick is a miss when its torques left
    more than a period after the release (lateness + compute) or the controller flagged it; in lockstep
    there is no deadline. The timing report and the ``handover up`` summary count alike."""
    from handover.live.harness import run_timing
    from shared.records import TICK_OUTPUTS, ControllerFacts, ControllerRecord, ControllerTimingRecord

    d = _timing_data()
    for run, misses in ((DEFAULTS, 4), (SIX_MS, 1), (RunConfig(lockstep=True), 0)):
        rec = ControllerRecord(
            k=np.zeros(0, dtype=np.int64),
            t_s=np.zeros(0),
            holding=np.zeros((0, 2), dtype=bool),
            phase=np.zeros(0, dtype=str),
            outputs={c.name: np.zeros((0, *c.shape_for(2))) for c in TICK_OUTPUTS},
            share=np.zeros(0),
            timing=ControllerTimingRecord(**d),
            facts=ControllerFacts({}, 0, 0, 0, 0.0, 0, ""),
            mode=run.clock,
            ticks=d["tick"].size,
            overruns=int(d["overrun"].sum()),
            skipped=0,
            scheduling="not requested",
            run=run,
        )
        th = TimingThresholds(period_s=run.period_s, lockstep=run.lockstep)
        assert timing_summary(d, th)["deadline_misses"] == run_timing(rec, None)["deadline_misses"] == misses


def _handover_arrays(n: int = 1500, f_int_amp: float = 2.0) -> dict[str, np.ndarray]:
    """A synthetic run: arm 1 alone, both hold while rho moves 1 -> 0, then arm 2 alone."""
    t = np.arange(n) * CONTROL_PERIOD_S
    a, b = n // 3, 2 * n // 3
    rho1 = np.ones(n)
    rho1[a:b] = 0.5 * (1.0 + np.cos(np.linspace(0.0, np.pi, b - a)))
    rho1[b:] = 0.0
    rho = np.stack([rho1, 1.0 - rho1], axis=1)
    holding = np.zeros((n, 2), dtype=bool)
    holding[:b, 0] = True
    holding[a:, 1] = True
    u = np.stack([np.sin(2.0 * t), np.cos(3.0 * t)], axis=1)
    bump = f_int_amp * np.sin(np.pi * np.clip((np.arange(n) - a) / (b - a), 0.0, 1.0))[:, None] * np.array([1.0, -0.5])
    f = np.zeros((n, 2, 3))
    f[:, 0, :2] = rho1[:, None] * u + bump
    f[:, 1, :2] = (1.0 - rho1)[:, None] * u - bump
    f[:, :, 2] = holding * 5.0
    phase = np.array(["stabilise_1"] * a + ["switch"] * (b - a) + ["stabilise_2"] * (n - b))
    return {
        "t_s": t,
        "rho": rho,
        "f_W_hand": f.copy(),
        "f_meas_N": f,
        "theta_rad": 0.01 * np.stack([np.sin(t), np.cos(t)], 1),
        "theta_hat": np.zeros((n, 2)),
        "p_base_m": np.stack([0.03 * t, np.zeros(n), 0.5 * np.ones(n)], 1),
        "p_W_base_hat": np.zeros((n, 3)),
        "u_N": u,
        "qdd_cmd": np.zeros((n, 2, 6)),
        "tau": np.zeros((n, 2, 6)),
        "qacc_meas": np.zeros((n, 2, 6)),
        "holding": holding,
        "phase": phase,
    }


def test_handover_report_matches_run_summary(tmp_path, capsys):
    runs = {}
    for name, amp in (("dbf", 2.0), ("reliable", 6.0)):
        arr = _handover_arrays(f_int_amp=amp)
        summary = summarise(arr, {"stabilise_1": 0.0}, True)
        write_sim_mcap(tmp_path / f"{name}.mcap", arr, summary, RunConfig(switching=name))
        runs[name] = (arr, summary)
    out = tmp_path / "rep"
    assert (
        main(
            [
                "report",
                "handover",
                str(tmp_path / "dbf.mcap"),
                "--out",
                str(out),
                "--compare",
                str(tmp_path / "reliable.mcap"),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    for name in ("handover.png", "handover_compare.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert "handover_compare.png" in (out / "handover.md").read_text()
    got = json.loads((out / "handover_summary.json").read_text())["runs"]
    for run, name in zip(got, ("dbf", "reliable")):
        arr, summary = runs[name]
        assert_allclose(run["max_internal_force_N"], summary["max_internal_force_N"], rtol=1e-9)
        assert_allclose(run["rms_internal_force_N"], summary["rms_internal_force_N"], rtol=1e-9)
        assert_allclose(run["max_abs_theta_rad"], summary["max_abs_theta_rad"], rtol=1e-12)
        assert run["two_hand_samples"] == int(arr["holding"].all(axis=1).sum())
        assert_allclose(run["phase_start_s"]["switch"], arr["t_s"][500], atol=1e-9)
        assert_allclose(run["base_travel_m"], 0.03 * arr["t_s"][-1], rtol=1e-9)
    # the bump's peak norm is amp * |(1, -0.5)| (sampled near the peak)
    assert_allclose(got[0]["max_internal_force_N"], 2.0 * np.hypot(1.0, 0.5), rtol=1e-4)
    assert got[1]["max_internal_force_N"] > 2.9 * got[0]["max_internal_force_N"]
    assert "dbf.mcap" in printed and "reliable.mcap" in printed
    assert [run["run_config"] for run in got] == [RunConfig(switching=n).as_dict() for n in ("dbf", "reliable")]
    assert "| switching | dbf | reliable |" in printed


def test_load_run_aligns_controller_state_with_truth(tmp_path):
    arr = _handover_arrays(n=300)
    write_sim_mcap(tmp_path / "r.mcap", arr, summarise(arr, {}, True), SIX_MS)
    run = load_run(tmp_path / "r.mcap")
    assert run["run_config"] == SIX_MS.as_dict()
    assert_allclose(run["rho"], arr["rho"], atol=0.0)
    assert (run["phase"] == arr["phase"]).all()
    assert_allclose(run["f_meas_N"], arr["f_meas_N"], atol=0.0)


def _dot_image(w: int, h: int) -> np.ndarray:
    img = np.full((h, w, 3), 100, dtype=np.uint8)
    return img


def test_video_report_draws_tip_on_frames_with_an_estimate(tmp_path, capsys):
    w, h, n = 96, 64, 12
    tip_px = (40.0, 30.0)
    with McapRecorder(tmp_path / "cam.mcap", "r0", image_format="png") as rec:
        for i in range(n):
            t = i / 30.0
            rec.write(
                "/vision/camera/frame",
                CameraFrame.from_image(_dot_image(w, h), seq=i, t_sim_s=t, t_capture_s=t),
                time.time_ns(),
            )
            rec.write(
                "/vision/tip_estimate",
                TipEstimate(
                    seq=i,
                    t_sim_s=t + 0.01,
                    p_W_tip_xy=[0.0, 0.0],
                    t_capture_s=t,
                    pixel=tip_px,
                    found=(i % 2 == 0),
                    quality=1.0,
                ),
                time.time_ns(),
            )
    out = tmp_path / "cam.mp4"
    assert main(["report", "video", str(tmp_path / "cam.mcap"), "--out", str(out)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == n and info["frames_with_tip"] == n // 2
    assert_allclose(info["fps"], 30.0, rtol=1e-6)
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img.astype(np.int32))
    cap.release()
    assert len(frames) == n
    u, v = int(tip_px[0]), int(tip_px[1])
    patch = (slice(v - 5, v + 6), slice(u - 5, u + 6))
    # frames with a tip carry the marker (far from the gray 100 background); the others do not
    assert min(np.abs(frames[i][patch] - 100).max() for i in range(0, n, 2)) > 60
    assert max(np.abs(frames[i][patch] - 100).max() for i in range(1, n, 2)) < 25


def test_report_refuses_bad_arguments(tmp_path, capsys):
    assert main(["report", "video", str(tmp_path / "missing.mcap")]) == 2
    arr = _handover_arrays(n=30)
    write_sim_mcap(tmp_path / "r.mcap", arr, {}, DEFAULTS)
    assert main(["report", "video", str(tmp_path / "r.mcap"), "--out", str(tmp_path / "x.avi")]) == 2
    assert main(["report", "timing", str(tmp_path / "r.mcap"), "--out", str(tmp_path / "t")]) == 2
    err = capsys.readouterr().err
    assert "no such recording" in err and "expected an .mp4" in err and "no ControllerTiming channel" in err


@pytest.mark.parametrize("fmt", ["raw", "png", "jpeg"])
def test_video_report_reads_every_image_format(tmp_path, fmt):
    from handover.tools.reports import video_report

    with McapRecorder(tmp_path / "c.mcap", "r0", image_format=fmt) as rec:
        for i in range(3):
            rec.write(
                "/vision/camera/frame",
                CameraFrame.from_image(_dot_image(32, 24), seq=i, t_sim_s=i * 0.1, t_capture_s=i * 0.1),
                time.time_ns(),
            )
    info = video_report(tmp_path / "c.mcap", tmp_path / "c.mp4")
    assert info["frames"] == 3 and info["size"] == [32, 24]


def test_run_mcap_with_controller_timing_feeds_the_timing_report(tmp_path):
    """``handover up --out`` writes the controller's per-tick timing into run.mcap: the report reads it back."""
    arr = _handover_arrays(n=300)
    rng = np.random.default_rng(4)
    n = 95  # not a multiple of the batch size: the last batch is short
    timing = {
        "tick": np.arange(n),
        "lateness_us": rng.gamma(2.0, 40.0, n),
        "compute_us": rng.gamma(5.0, 150.0, n),
        "joint_age_ms": rng.uniform(1.0, 2.5, n),
        "tip_age_ms": rng.uniform(10.0, 40.0, n),
        "overrun": rng.uniform(size=n) < 0.05,
    }
    counts = write_sim_mcap(tmp_path / "run.mcap", arr, summarise(arr, {}, True), SIX_MS, timing=timing)
    assert counts["/controller/timing"] == 4  # 30 + 30 + 30 + 5 ticks
    back = load_timing(tmp_path / "run.mcap")
    for name in ("tick", "lateness_us", "compute_us", "joint_age_ms", "tip_age_ms", "overrun"):
        assert_allclose(back[name], timing[name], rtol=1e-12)
    batches = [r for r in iter_recorded(tmp_path / "run.mcap") if r.message_type == "ControllerTiming"]
    assert [b.log_time_ns for b in batches] == [round(t * 0.006 * 1e9) for t in (29, 59, 89, 94)]  # last tick x 6 ms
    assert timing_thresholds(tmp_path / "run.mcap").period_s == 0.006
    summary = timing_summary(back)
    assert_allclose(summary["lateness_us"]["p99"], np.percentile(timing["lateness_us"], 99), rtol=1e-12)
    assert summary["ticks"] == n
