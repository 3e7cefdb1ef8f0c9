"""Cost and accuracy of the vision step per frame, by mesh detail and llvmpipe thread count.

For every mesh detail (``--details``, MuJoCo ``numslices/numstacks``, applied through
:class:`~services.vision.camera.CameraConfig`) and every ``LP_NUM_THREADS`` setting
(``--threads``; ``unset`` removes it from the environment), a fresh worker process
(llvmpipe reads ``LP_NUM_THREADS`` when the GL display is first initialised, so a
setting needs a process of its own) builds the rig's :class:`VisionPipeline` and runs
``--frames`` frames paced by a 60 Hz :class:`~shared.rt.DeadlineClock`, the camera
rate of the rig. Paced, not hot: the VM halts idle vCPUs, so work after a sleep runs
slower than in a tight loop, and the camera's work always follows a sleep. ``--against REV``
compares the camera and tracker of git revision REV with this tree's, frame by frame, in one
process. The figures it prints: docs/benchmarks.md, "What bench_camera.py times".

    MUJOCO_GL=egl .venv/bin/python bench/bench_camera.py
    MUJOCO_GL=egl .venv/bin/python bench/bench_camera.py --details 12/8 4/2 --threads 1 --json -
    MUJOCO_GL=egl .venv/bin/python bench/bench_camera.py --against 5143262 --frames 600
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from bench_speed import write_json

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

CAMERA_RATE_HZ = 60.0
"""The camera rate of the rig's wiring table: the benchmark paces frames at it."""

DETAILS = ("28/16", "16/8", "12/8", "8/4")
"""Mesh details ``numslices/numstacks`` measured by default; 28/16 is MuJoCo's default, the reference."""

THREADS = ("unset", "0", "1")
"""``LP_NUM_THREADS`` settings measured by default: llvmpipe's default (one thread per core), inline, one thread."""

WARMUP_FRAMES = 20
"""Frames run before measuring: the first frames pay for shader compilation and first-touch page faults."""

TIMED = ("render", "noise", "track", "wall", "cpu")


def _worker(slices: int, stacks: int, frames: int, span_m: float) -> dict:
    """One setting in this process: timings (ms) per frame and tip error (mm); LP_NUM_THREADS from the environment."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from services.vision.camera import CameraConfig
    from services.vision.pipeline import VisionPipeline
    from shared import rig
    from shared.rt import DeadlineClock

    # renderer_threads=None: the parent process chose LP_NUM_THREADS for this worker.
    camera_cfg = CameraConfig(mesh_slices=slices, mesh_stacks=stacks, renderer_threads=None)
    pipeline = VisionPipeline(rig.DEFAULT_PARAMS, camera_cfg)
    model, data, camera, tracker = pipeline.model, pipeline.data, pipeline.camera, pipeline.tracker
    rng = camera.make_rng()
    qpos0 = data.qpos.copy()
    base_adr = model.jnt_qposadr[model.joint("base").id]
    tip = data.site("tip")
    times_ms = {name: np.empty(frames) for name in TIMED}
    errors_mm = np.empty(frames)
    clock = DeadlineClock(1.0 / CAMERA_RATE_HZ)
    clock.start()
    for k in range(-WARMUP_FRAMES, frames):
        phase = 2.0 * math.pi * k / 150.0  # a closed path every 150 frames, different points on each lap
        data.qpos[:] = qpos0
        data.qpos[base_adr : base_adr + 2] += [span_m * math.sin(phase), span_m * math.sin(1.5 * phase + 0.3)]
        if k == 0:
            ru0 = resource.getrusage(resource.RUSAGE_SELF)
        clock.wait()
        t0, c0 = time.perf_counter(), time.process_time()
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        clean = camera.render_clean(data)
        t1 = time.perf_counter()
        frame = camera.degrade(clean, rng)
        t2 = time.perf_counter()
        measurement = tracker.step(frame)
        t3, c3 = time.perf_counter(), time.process_time()
        if k < 0:
            continue
        for name, value in zip(TIMED, (t1 - t0, t2 - t1, t3 - t2, t3 - t0, c3 - c0)):
            times_ms[name][k] = value * 1e3
        errors_mm[k] = np.linalg.norm(measurement.p_W_tip_xy - tip.xpos[:2]) * 1e3 if measurement.found else np.nan
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    pipeline.close()
    run_cpu_s = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    found = np.isfinite(errors_mm)
    return {
        **{f"{name}_p50": float(np.median(v)) for name, v in times_ms.items()},
        **{f"{name}_p90": float(np.percentile(v, 90)) for name, v in times_ms.items()},
        "cpu_per_frame": run_cpu_s / frames * 1e3,
        "overruns": clock.overruns,
        "found": int(found.sum()),
        "frames": frames,
        "err_rms_mm": float(np.sqrt(np.mean(errors_mm[found] ** 2))) if found.any() else math.nan,
        "err_max_mm": float(errors_mm[found].max()) if found.any() else math.nan,
    }


STAGES = ("render", "degrade", "track")


def _module_at(rev: str, path: str, name: str):
    """The module of file ``path`` at git revision ``rev``, imported under ``name``."""
    import importlib.util
    import tempfile

    source = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True, capture_output=True, text=True
    ).stdout
    file = Path(tempfile.mkdtemp(prefix="bench_camera_")) / f"{name}.py"
    file.write_text(source)
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


AB_SIDES = ("old", "new", "window")


def _ab_worker(rev: str, frames: int, span_m: float, only: tuple[str, ...] = AB_SIDES) -> dict:
    """The ``only`` sides of old (``rev``) and new camera + tracker on the same frames: per-frame CPU
    ms per stage (``cpu_ms[side_stage]``), tip errors (``err_mm[side]``, NaN if not found), overruns."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    from services.vision import camera as new_camera
    from services.vision import tracker as new_tracker
    from shared import rig
    from shared.rt import DeadlineClock

    old_camera = _module_at(rev, "services/vision/camera.py", "old_camera")
    old_tracker = _module_at(rev, "services/vision/tracker.py", "old_tracker")
    _, model = rig.build_rig(rig.DEFAULT_PARAMS)
    data = mujoco.MjData(model)
    qpos0 = rig.initial_state(rig.DEFAULT_PARAMS, model)
    data.qpos[:] = qpos0
    mujoco.mj_kinematics(model, data)
    mujoco.mj_camlight(model, data)
    z_tip = float(data.site("tip").xpos[2])
    sides = {}
    for label, cam_mod, trk_mod in (
        ("old", old_camera, old_tracker),
        ("new", new_camera, new_tracker),
        ("window", new_camera, new_tracker),
    ):
        if label not in only:
            continue
        camera = cam_mod.Camera(model, cam_mod.CameraConfig())
        R, p = camera.extrinsics(data)
        tracker = trk_mod.TipTracker(camera.camera_matrix, R, p, trk_mod.TrackerConfig(z_tip_m=z_tip))
        sides[label] = (camera, tracker, camera.make_rng())
    base_adr = model.jnt_qposadr[model.joint("base").id]
    tip = data.site("tip")
    window_frame = np.zeros((240, 320, 3), dtype=np.uint8)
    cpu_ms = {f"{side}_{stage}": np.empty(frames) for side in sides for stage in STAGES}
    err_mm = {side: np.full(frames, np.nan) for side in sides}
    clock = DeadlineClock(1.0 / CAMERA_RATE_HZ)
    clock.start()
    for k in range(-WARMUP_FRAMES, frames):
        phase = 2.0 * math.pi * k / 150.0
        data.qpos[:] = qpos0
        data.qpos[base_adr : base_adr + 2] += [span_m * math.sin(phase), span_m * math.sin(1.5 * phase + 0.3)]
        clock.wait()
        order = tuple(sides) if k % 2 == 0 else tuple(sides)[::-1]
        for side in order:
            camera, tracker, rng = sides[side]
            c0 = time.process_time()
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            if side == "window":
                c1, c2, c3, measurement = _window_frame(camera, tracker, rng, data, window_frame, c0)
            else:
                clean = camera.render_clean(data)
                c1 = time.process_time()
                frame = camera.degrade(clean, rng)
                c2 = time.process_time()
                measurement = tracker.step(frame)
                c3 = time.process_time()
            if k < 0:
                continue
            for stage, value in zip(STAGES, (c1 - c0, c2 - c1, c3 - c2)):
                cpu_ms[f"{side}_{stage}"][k] = value * 1e3
            if measurement.found:
                err_mm[side][k] = np.linalg.norm(measurement.p_W_tip_xy - tip.xpos[:2]) * 1e3
    for camera, _, _ in sides.values():
        camera.close()
    return {
        "cpu_ms": {k: v.tolist() for k, v in cpu_ms.items()},
        "err_mm": {k: v.tolist() for k, v in err_mm.items()},
        "overruns": clock.overruns,
    }


def _ab_summary(rev: str, raw: dict) -> dict:
    """Medians and p90 (ms) per side and stage, and tip error rms/max (mm), of :func:`_ab_worker`'s ``raw``."""
    cpu_ms = {k: np.asarray(v) for k, v in raw["cpu_ms"].items()}
    out = {"rev": rev, "frames": len(cpu_ms["old_render"]), "overruns": raw["overruns"]}
    for side in AB_SIDES:
        cpu_ms[f"{side}_total"] = sum(cpu_ms[f"{side}_{s}"] for s in STAGES)
    for name, v in cpu_ms.items():
        out[f"{name}_p50"], out[f"{name}_p90"] = float(np.median(v)), float(np.percentile(v, 90))
    for side, e in raw["err_mm"].items():
        e = np.asarray(e)
        found = np.isfinite(e)
        out[f"{side}_found"] = int(found.sum())
        out[f"{side}_err_rms_mm"] = float(np.sqrt(np.mean(e[found] ** 2)))
        out[f"{side}_err_max_mm"] = float(e[found].max())
    return out


def _ab_alone(rev: str, frames: int, span_m: float) -> dict:
    """Each side in a process of its own (one GL context, as in the services), twice, in the order
    old, new, window, window, new, old; the raw figures of both runs of a side pooled."""
    raw: dict = {"cpu_ms": {}, "err_mm": {}, "overruns": 0}
    for side in (*AB_SIDES, *AB_SIDES[::-1]):
        cmd = [
            sys.executable,
            __file__,
            "--against",
            rev,
            "--ab-side",
            side,
            "--frames",
            str(frames),
            "--span-m",
            str(span_m),
        ]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        part = json.loads(out.strip().splitlines()[-1])
        for group in ("cpu_ms", "err_mm"):
            for k, v in part[group].items():
                raw[group].setdefault(k, []).extend(v)
        raw["overruns"] += part["overruns"]
    return raw


def _window_frame(camera, tracker, rng, data, frame: np.ndarray, c0: float):
    """One frame of :class:`VisionPipeline` with ``full_frames=False``, timed by stage (the same steps
    as its ``step``): (c1 render done, c2 degrade done, c3 track done, measurement); process times."""
    height, width = frame.shape[:2]
    offset = camera.noise_offset(rng)
    window = tracker.predicted_window(frame.shape)
    render_t = degrade_t = track_t = 0.0
    measurement = None
    if window is not None:
        reach = camera.blur_reach_px
        x0, y0 = max(window[0] - reach, 0), max(window[1] - reach, 0)
        x1, y1 = min(window[0] + window[2] + reach, width), min(window[1] + window[3] + reach, height)
        box = (x0, y0, x1 - x0, y1 - y0)
        clean = camera.render_clean(data, box)
        t1 = time.process_time()
        frame[y0:y1, x0:x1] = camera.degrade_window(clean, offset, box)
        t2 = time.process_time()
        measurement = tracker.track_window(frame)
        t3 = time.process_time()
        render_t, degrade_t, track_t = t1 - c0, t2 - t1, t3 - t2
    if measurement is None:
        t0 = c0 if window is None else time.process_time()
        clean = camera.render_clean(data)
        t1 = time.process_time()
        whole = camera.degrade_window(clean, offset, (0, 0, width, height))
        t2 = time.process_time()
        measurement = tracker.acquire(whole)
        t3 = time.process_time()
        render_t, degrade_t, track_t = render_t + t1 - t0, degrade_t + t2 - t1, track_t + t3 - t2
    c1 = c0 + render_t  # cumulative stage ends from c0, as the other sides report them
    return c1, c1 + degrade_t, c1 + degrade_t + track_t, measurement


def _ab_table(r: dict) -> str:
    lines = [
        f"A/B against {r['rev']}: {r['frames']} frames paced at {CAMERA_RATE_HZ:.0f} Hz "
        f"({r['overruns']} overruns), process CPU ms per frame",
        "| stage | old p50/p90 | new p50/p90 | new/old p50 | window p50/p90 | window/old p50 |",
        "|---|---|---|---|---|---|",
    ]
    for stage in (*STAGES, "total"):
        o50, o90, n50, n90, w50, w90 = (
            r[f"{side}_{stage}_{q}"] for side in ("old", "new", "window") for q in ("p50", "p90")
        )
        lines.append(
            f"| {stage} | {o50:.3f}/{o90:.3f} | {n50:.3f}/{n90:.3f} | {n50 / o50:.2f} "
            f"| {w50:.3f}/{w90:.3f} | {w50 / o50:.2f} |"
        )
    for side in ("old", "new", "window"):
        lines.append(
            f"tip error {side}: rms {r[side + '_err_rms_mm']:.3f} mm, max {r[side + '_err_max_mm']:.3f} mm, "
            f"found {r[side + '_found']}/{r['frames']}"
        )
    return "\n".join(lines)


def _run_setting(detail: str, threads: str, frames: int, span_m: float) -> dict:
    slices, stacks = (int(v) for v in detail.split("/"))
    env = dict(os.environ)
    env.pop("LP_NUM_THREADS", None)
    if threads != "unset":
        env["LP_NUM_THREADS"] = threads
    cmd = [sys.executable, __file__, "--worker", f"{slices}/{stacks}", "--frames", str(frames), "--span-m", str(span_m)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return {"detail": detail, "lp_num_threads": threads, **json.loads(out.strip().splitlines()[-1])}


def _table(rows: list[dict]) -> str:
    ref = rows[0]
    head = [
        "detail",
        "LP_NUM_THREADS",
        *(f"{n} p50/p90" for n in TIMED),
        "cpu/frame",
        "x wall",
        "x cpu",
        "err rms/max mm",
        "found",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["detail"], r["lp_num_threads"]]
        cells += [f"{r[n + '_p50']:.2f}/{r[n + '_p90']:.2f}" for n in TIMED]
        cells += [
            f"{r['cpu_per_frame']:.2f}",
            f"{r['wall_p50'] / ref['wall_p50']:.2f}",
            f"{r['cpu_p50'] / ref['cpu_p50']:.2f}",
        ]
        cells += [f"{r['err_rms_mm']:.3f}/{r['err_max_mm']:.3f}", f"{r['found']}/{r['frames']}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--details", nargs="+", default=list(DETAILS), help="numslices/numstacks, reference first")
    parser.add_argument("--threads", nargs="+", default=list(THREADS), help="LP_NUM_THREADS values or 'unset'")
    parser.add_argument(
        "--frames", type=int, default=300, help=f"measured frames per setting (after {WARMUP_FRAMES} warm-up)"
    )
    parser.add_argument("--span-m", type=float, default=0.2, help="half-range of the base's path in x and y (m)")
    parser.add_argument("--json", metavar="FILE", help="write the rows as JSON ('-' for stdout)")
    parser.add_argument(
        "--against", metavar="REV", help="A/B in one process: REV's camera and tracker against this tree's"
    )
    parser.add_argument(
        "--alone",
        action="store_true",
        help="with --against: each side in a process of its own (twice, pooled) instead of all in one",
    )
    parser.add_argument("--ab-side", choices=AB_SIDES, help=argparse.SUPPRESS)
    parser.add_argument("--worker", metavar="S/T", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.against and args.ab_side:
        print(json.dumps(_ab_worker(args.against, args.frames, args.span_m, only=(args.ab_side,))))
        return
    if args.against:
        print(f"load average before: {os.getloadavg()}", file=sys.stderr)
        run = _ab_alone if args.alone else _ab_worker
        row = _ab_summary(args.against, run(args.against, args.frames, args.span_m))
        print(f"load average after: {os.getloadavg()}", file=sys.stderr)
        print(_ab_table(row))
        if args.json:
            text = json.dumps(row, indent=1)
            print(text) if args.json == "-" else Path(args.json).write_text(text)
        return
    if args.worker:
        slices, stacks = (int(v) for v in args.worker.split("/"))
        print(json.dumps(_worker(slices, stacks, args.frames, args.span_m)))
        return
    print(f"load average before: {os.getloadavg()}", file=sys.stderr)
    rows = [_run_setting(d, t, args.frames, args.span_m) for d in args.details for t in args.threads]
    print(f"load average after: {os.getloadavg()}", file=sys.stderr)
    print(_table(rows))
    write_json(rows, args.json)


if __name__ == "__main__":
    main()
