"""CPU cost of the in-process hand-over and of each of its steps, this tree against a revision.

    .venv/bin/python bench/bench_speed.py --against 5143262 --repeats 3
    .venv/bin/python bench/bench_speed.py --repeats 1 --calls 500 --json out.json

REV is exported with ``git archive`` into a temporary directory and both trees run with this
venv's Python, each side in its own subprocess with ``PYTHONPATH`` at its tree (the child checks
that ``handover``, ``services`` and ``shared`` really import from there and reports their
``__file__``). The sides alternate, old then new, ``--repeats`` times (ABAB), so that a drift of
the host's load falls on both. Each child, in this order:

1. ``simulate``: :func:`handover.sim.run` of the default run (stopped, seed 0), process CPU from
   ``getrusage`` (every thread: llvmpipe renders in worker threads): the control loop alone (from
   the first progress call, at tick 0, to the end of the run; model building excluded), the whole
   process (interpreter, imports, building, loop, summary), and the loop's wall realtime factor.
   Per simulated second: ``cpu_per_sim_s``; the headroom target is old/new >= 4.
2. ``steps``: each step's public API called on the states of one real in-process run, the same
   states for both trees (recorded once, by a first child running this tree's ``handover.sim.run``
   with the steps wrapped; the old tree's if that fails): ``Plant.step`` and ``Plant.ground_truth``
   on a fresh plant driven by the recorded torques and grips (so it passes through the run's states),
   ``Camera.render_clean``, ``Camera.degrade`` and ``TipTracker.step`` on the recorded capture
   ``qpos`` (as :meth:`VisionPipeline.step` calls them), ``VisionPipeline.step`` whole, and
   ``Controller.step`` on a fresh controller fed the recorded inputs in order. CPU time per call
   (``time.process_time_ns``), median, p90 and p99 over the calls of every repeat. A step whose API
   differs in a tree is skipped there with the reason (the exception it raised).
3. ``host``: the hot ``mj_step`` of the rig model (us per step), the host-speed figure printed
   beside every result, with the old tree's simulate CPU per simulated second.

The summaries of both sides' simulate must agree (:func:`agreement`: completed, internal force,
tilt, tip updates within :data:`AGREEMENT_TOL`); the table says so.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_REV = "5143262"
PACKAGES = ("handover", "services", "shared")
"""The project's top-level packages; each must import from the tree a child is given."""

STEPS = (
    "Plant.step",
    "Plant.ground_truth",
    "Camera.render_clean",
    "Camera.degrade",
    "TipTracker.step",
    "VisionPipeline.step",
    "Controller.step",
)
"""The steps measured, in the order of the table."""

AGREEMENT_TOL: dict[str, tuple[float, float]] = {
    "max_internal_force_N": (0.05, 0.02),
    "rms_internal_force_N": (0.05, 0.01),
    "max_abs_theta_rad": (0.05, 0.001),
    "tip_updates": (0.02, 2.0),
}
"""Summary figure -> (relative, absolute) tolerance of new against old: agree when
``|new - old| <= rel * |old| + abs``. The noise of a run: a different render or noise stream moves
the tip estimates by a pixel, which moves these figures by about this much; ``completed`` must be equal."""

HOST_STEPS = 200
"""mj_step calls per batch of the host-speed figure (0.2 s of physics from the initial state)."""
HOST_BATCHES = 15


# ------------------------------------------------------------------------------ pure helpers


def stats_us(samples_ns: list[int] | list[float]) -> dict[str, float] | None:
    """Median, p90, p99 (us) and count of per-call CPU times given in ns; None for no samples."""
    if not samples_ns:
        return None
    s = sorted(samples_ns)

    def q(p: float) -> float:  # linear interpolation between closest ranks (numpy's default)
        x = p * (len(s) - 1)
        i = int(x)
        j = min(i + 1, len(s) - 1)
        return (s[i] + (s[j] - s[i]) * (x - i)) * 1e-3

    return {"median": q(0.5), "p90": q(0.9), "p99": q(0.99), "n": len(s)}


def ratio(new: float | None, old: float | None) -> float | None:
    """new / old, None when either is missing or old is not positive."""
    if new is None or old is None or old <= 0.0:
        return None
    return new / old


def abab_order(repeats: int) -> list[str]:
    """The order of the children: old, new, old, new, ... (``repeats`` of each)."""
    return ["old", "new"] * repeats


def agreement(old: dict[str, Any], new: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Whether two simulate summaries agree within the noise (:data:`AGREEMENT_TOL`).

    Returns figure -> {old, new, agree}; ``completed`` must be equal; a figure missing on either
    side does not agree (None)."""
    rows: dict[str, dict[str, Any]] = {
        "completed": {
            "old": old.get("completed"),
            "new": new.get("completed"),
            "agree": old.get("completed") is not None and old.get("completed") == new.get("completed"),
        }
    }
    for name, (rel, abs_) in AGREEMENT_TOL.items():
        a, b = old.get(name), new.get(name)
        ok = None if a is None or b is None else abs(b - a) <= rel * abs(a) + abs_
        rows[name] = {"old": a, "new": b, "agree": ok}
    return rows


def pooled(children: list[dict[str, Any]], side: str, step: str) -> tuple[list[int], str | None]:
    """Every per-call CPU time (ns) of ``step`` over the children of ``side``, and the reason it was
    skipped (the first child's) when no child measured it."""
    samples: list[int] = []
    reason = None
    for c in children:
        if c["side"] != side:
            continue
        r = c["steps"].get(step, {})
        samples.extend(r.get("cpu_ns", []))
        reason = reason or r.get("skipped")
    return samples, (None if samples else reason or "not measured")


def median(xs: list[float]) -> float | None:
    """The median of ``xs`` (None for none)."""
    xs = sorted(x for x in xs if x is not None)
    if not xs:
        return None
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def cpu_s() -> float:
    """CPU seconds (user + system, every thread) of this process so far."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ------------------------------------------------------------------------------ the child


def _check_imports(tree: Path) -> dict[str, str]:
    """Import the project's packages; raise unless each comes from ``tree``; their ``__file__``."""
    import importlib

    files = {}
    for name in PACKAGES:
        f = Path(importlib.import_module(name).__file__).resolve()
        if tree.resolve() not in f.parents:
            raise RuntimeError(f"{name} imported from {f}, not from {tree}")
        files[name] = str(f)
    return files


def _make_plant(run_cfg):
    """The plant as :func:`handover.sim.run` builds it (revision 5143262)."""
    from services.plant.plant import Plant, PlantConfig
    from shared import rig

    sc = run_cfg.scenario_spec
    return Plant(
        PlantConfig(
            rig_params=rig.DEFAULT_PARAMS,
            seed=run_cfg.seed,
            p_W_base_offset_m=sc.p_W_offset_start_m,
            initial_theta_rad=run_cfg.initial_theta_rad,
        )
    )


def _run_simulate() -> dict[str, Any]:
    """One default in-process run: CPU of the loop and of the process, wall realtime factor, summary."""
    import inspect

    from handover.sim import SimConfig
    from handover.sim import run as run_sim
    from shared.config import DEFAULTS

    first: list[tuple[float, float]] = []

    def progress(*_a) -> None:
        if not first:
            first.append((cpu_s(), time.perf_counter()))

    has_progress = "progress" in inspect.signature(run_sim).parameters  # without it the loop is not separable
    cpu0 = cpu_s()
    res = run_sim(SimConfig(DEFAULTS), progress) if has_progress else run_sim(SimConfig(DEFAULTS))
    cpu1, wall1 = cpu_s(), time.perf_counter()
    sim_s = float(res.summary["duration_s"])
    loop_cpu = cpu1 - first[0][0] if first else None
    loop_wall = getattr(res, "loop_wall_s", None) or (wall1 - first[0][1] if first else None)
    return {
        "sim_s": sim_s,
        "run_cpu_s": cpu1 - cpu0,
        "loop_cpu_s": loop_cpu,
        "process_cpu_s": cpu1,
        "loop_wall_s": loop_wall,
        "summary": res.summary,
    }


class Timings:
    """Per-call CPU times (ns) of named steps; a step whose call raises is skipped from then on,
    with the exception's text as the reason (another revision's API)."""

    def __init__(self) -> None:
        self.cpu_ns: dict[str, list[int]] = {}
        self.skipped: dict[str, str] = {}
        self.checks: dict[str, dict[str, float]] = {}

    def call(self, name: str, f: Callable[[], Any]) -> Any:
        """``f()`` timed as one call of ``name``; None if ``name`` is (or now becomes) skipped. ``f`` runs
        here, at once: the lambdas the replays pass read their loop's variables safely (their noqa: B023)."""
        if name in self.skipped:
            return None
        try:
            t = time.process_time_ns()
            r = f()
            self.cpu_ns.setdefault(name, []).append(time.process_time_ns() - t)
            return r
        except Exception as e:  # noqa: BLE001 - another revision's API: skip the step, say why
            self.skip(name, f"{type(e).__name__}: {e}")
            return None

    def skip(self, name: str, reason: str) -> None:
        self.skipped.setdefault(name, reason)
        self.cpu_ns.pop(name, None)

    def result(self, names: tuple[str, ...]) -> dict[str, Any]:
        """name -> {cpu_ns, checks...} or {skipped: reason} for each of ``names``."""
        return {
            n: (
                {"skipped": self.skipped[n]}
                if n in self.skipped
                else {"cpu_ns": self.cpu_ns.get(n, []), **self.checks.get(n, {})}
            )
            for n in names
        }


def _step_plant(rec, limit: int | None, tm: Timings) -> None:
    """Plant.step and Plant.ground_truth on a fresh plant driven through the recorded run (the grips
    at their ticks, ground truth before each step, as handover.sim.run calls them)."""
    import numpy as np

    from shared.arms import Arm
    from shared.config import DEFAULTS

    plant = _make_plant(DEFAULTS)
    plant.reset(DEFAULTS.seed)
    tau, dur, grips = rec["step_tau"], rec["step_dur"], rec["grips"]
    n = len(dur) if limit is None else min(limit, len(dur))
    g = 0
    for i in range(n):
        while g < len(grips) and grips[g][0] <= i:
            plant.grip(Arm(int(grips[g][1])), bool(grips[g][2]))
            g += 1
        tm.call("Plant.ground_truth", plant.ground_truth)
        if tm.call("Plant.step", lambda: plant.step(tau[i, 0], tau[i, 1], float(dur[i]))) is None:  # noqa: B023
            tm.skip("Plant.ground_truth", "the plant's replay stopped with Plant.step")
            return
    if n:
        tm.checks["Plant.step"] = {"replay_qpos_error": float(np.abs(plant.data.qpos - rec["qpos_after"][n - 1]).max())}


def _step_vision(rec, limit: int | None, tm: Timings) -> None:
    """Camera.render_clean, Camera.degrade and TipTracker.step on the recorded capture states, as
    VisionPipeline.step calls them; then VisionPipeline.step whole on a fresh pipeline."""
    import mujoco

    from services.vision.camera import camera_config
    from services.vision.pipeline import VisionPipeline
    from shared import rig
    from shared.config import DEFAULTS

    qpos = rec["vision_qpos"]
    if not len(qpos):  # that tree's simulate did not call VisionPipeline.step: the plant's states at the captures
        qpos = rec["qpos_after"][DEFAULTS.camera_every_periods - 1 :: DEFAULTS.camera_every_periods]
    qpos = qpos if limit is None else qpos[:limit]
    pipe = VisionPipeline(rig.DEFAULT_PARAMS, camera_config(DEFAULTS))
    try:
        cam, tracker, data, rng = pipe.camera, pipe.tracker, pipe.data, pipe.camera.make_rng()
        found = 0
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_kinematics(pipe.model, data)
            mujoco.mj_camlight(pipe.model, data)
            clean = tm.call("Camera.render_clean", lambda: cam.render_clean(data))
            if clean is None:
                tm.skip("Camera.degrade", "no clean frame (Camera.render_clean skipped)")
            frame = None if clean is None else tm.call("Camera.degrade", lambda: cam.degrade(clean, rng))  # noqa: B023
            if frame is None:
                tm.skip("TipTracker.step", "no degraded frame (Camera.degrade skipped)")
            else:
                found += bool(getattr(tm.call("TipTracker.step", lambda: tracker.step(frame)), "found", False))  # noqa: B023
            if clean is None:
                break
        tm.checks["TipTracker.step"] = {"found_share": found / max(len(qpos), 1)}
    finally:
        pipe.close()
    pipe = VisionPipeline(rig.DEFAULT_PARAMS, camera_config(DEFAULTS))
    try:
        found = 0
        for q in qpos:
            result = tm.call("VisionPipeline.step", lambda: pipe.step(q))  # noqa: B023
            found += bool(getattr(getattr(result, "tip", None), "found", False))
        tm.checks["VisionPipeline.step"] = {"found_share": found / max(len(qpos), 1)}
    finally:
        pipe.close()


def _step_controller(rec, limit: int | None, tm: Timings) -> None:
    """Controller.step on a fresh controller (built as handover.sim.run builds it) fed the recorded
    inputs in order (fields this tree's ControllerInputs lacks are dropped, and counted); the check is
    the largest difference of its torques from the recorded ones."""
    import dataclasses

    import numpy as np

    from services.controller.build import build_controller, controller_config
    from services.controller.controller import ControllerConfig, ControllerInputs
    from shared import rig
    from shared.config import DEFAULTS

    plant = _make_plant(DEFAULTS)
    home_q = np.array([s.q for s in plant.reset(DEFAULTS.seed)])
    ctrl = build_controller(
        rig.DEFAULT_PARAMS, DEFAULTS.scenario_spec, controller_config(DEFAULTS, ControllerConfig()), home_q
    )
    inputs = rec["controller_inputs"] if limit is None else rec["controller_inputs"][:limit]
    known = {f.name for f in dataclasses.fields(ControllerInputs)}
    dropped = sorted(set(inputs[0][0]) - known) if inputs else []  # recorded by a tree with more inputs
    err = 0.0
    for fields, tau_rec in inputs:
        ins = ControllerInputs(**{k: v for k, v in fields.items() if k in known})  # untimed: the service decodes it
        out = tm.call("Controller.step", lambda: ctrl.step(ins))  # noqa: B023
        if out is None:
            return
        err = max(err, float(np.abs(np.asarray(out.tau) - tau_rec).max()))
    tm.checks["Controller.step"] = {"replay_tau_error_Nm": err, "inputs_dropped": len(dropped)}


STEP_GROUPS = (
    (("Plant.step", "Plant.ground_truth"), _step_plant),
    (("Camera.render_clean", "Camera.degrade", "TipTracker.step", "VisionPipeline.step"), _step_vision),
    (("Controller.step",), _step_controller),
)
"""The steps of :data:`STEPS` by the replay that measures them."""


def _run_steps(record_file: Path, limit: int | None) -> dict[str, Any]:
    """Every step of :data:`STEPS`; a step whose API differs (or whose replay cannot be set up in this
    tree) is skipped with the exception's text."""
    import pickle

    rec = pickle.loads(record_file.read_bytes())
    tm = Timings()
    for names, f in STEP_GROUPS:
        try:
            f(rec, limit, tm)
        except Exception as e:  # noqa: BLE001 - the replay's set-up in another revision: skip, say why
            for name in names:
                if name not in tm.cpu_ns:
                    tm.skip(name, f"set-up: {type(e).__name__}: {e}")
    return tm.result(STEPS)


def host_speed() -> dict[str, float]:
    """Hot mj_step of the rig model (us per step, CPU): the fastest of the batches, each from the
    initial state (the least disturbed by other load on the host)."""
    import mujoco

    from shared.config import DEFAULTS

    plant = _make_plant(DEFAULTS)
    m, d = plant.model, plant.data
    per_step = []
    for _ in range(HOST_BATCHES):
        plant.reset(DEFAULTS.seed)
        mujoco.mj_step(m, d, nstep=10)  # warm
        t = time.process_time_ns()
        mujoco.mj_step(m, d, nstep=HOST_STEPS)
        per_step.append((time.process_time_ns() - t) * 1e-3 / HOST_STEPS)
    return {"mj_step_us": min(per_step)}


def child_measure(tree: Path, record_file: Path | None, limit: int | None) -> dict[str, Any]:
    """Everything one side measures, in one process (see the module docstring)."""
    cpu_start = cpu_s()
    files = _check_imports(tree)
    import handover.sim  # noqa: F401 - the imports of simulate, timed apart from the run

    res: dict[str, Any] = {"files": files, "startup_cpu_s": cpu_start, "import_cpu_s": cpu_s() - cpu_start}
    try:
        res["simulate"] = _run_simulate()
    except Exception as e:  # noqa: BLE001 - another revision's handover.sim: say why, measure the rest
        res["simulate"] = {"skipped": f"{type(e).__name__}: {e}"}
    res["steps"] = _run_steps(record_file, limit) if record_file else {}
    res["host"] = host_speed()
    return res


def child_record(tree: Path, record_file: Path) -> dict[str, Any]:
    """Run this tree's :func:`handover.sim.run` with the steps wrapped and pickle the states the
    steps saw: the plant's torques, grips and qpos after each step, the capture qpos and the
    controller's inputs (with the torques it returned)."""
    import dataclasses
    import pickle

    import numpy as np

    from handover.sim import SimConfig
    from handover.sim import run as run_sim
    from services.controller.controller import Controller
    from services.plant.plant import Plant
    from services.vision.pipeline import VisionPipeline
    from shared.config import DEFAULTS

    files = _check_imports(tree)
    rec: dict[str, Any] = {
        "step_tau": [],
        "step_dur": [],
        "grips": [],
        "qpos_after": [],
        "vision_qpos": [],
        "controller_inputs": [],
    }
    orig = {"step": Plant.step, "grip": Plant.grip, "vstep": VisionPipeline.step, "cstep": Controller.step}

    def step(self, tau1, tau2, duration_s):
        rec["step_tau"].append(np.array([tau1, tau2], dtype=float))
        rec["step_dur"].append(float(duration_s))
        r = orig["step"](self, tau1, tau2, duration_s)
        rec["qpos_after"].append(self.data.qpos.copy())
        return r

    def grip(self, arm, close):
        rec["grips"].append((len(rec["step_dur"]), int(arm), bool(close)))
        return orig["grip"](self, arm, close)

    def vstep(self, qpos):
        rec["vision_qpos"].append(np.array(qpos, dtype=float))
        return orig["vstep"](self, qpos)

    def cstep(self, inputs):
        out = orig["cstep"](self, inputs)
        fields = {
            f.name: (v.copy() if isinstance(v := getattr(inputs, f.name), np.ndarray) else v)
            for f in dataclasses.fields(inputs)
        }
        rec["controller_inputs"].append((fields, np.array(out.tau, dtype=float)))
        return out

    Plant.step, Plant.grip, VisionPipeline.step, Controller.step = step, grip, vstep, cstep
    try:
        summary = run_sim(SimConfig(DEFAULTS)).summary
    finally:
        Plant.step, Plant.grip, VisionPipeline.step, Controller.step = (
            orig["step"],
            orig["grip"],
            orig["vstep"],
            orig["cstep"],
        )
    rec["step_tau"] = np.array(rec["step_tau"])
    rec["qpos_after"] = np.array(rec["qpos_after"])
    record_file.write_bytes(pickle.dumps(rec))
    return {
        "files": files,
        "steps": len(rec["step_dur"]),
        "frames": len(rec["vision_qpos"]),
        "ticks": len(rec["controller_inputs"]),
        "completed": summary.get("completed"),
    }


# ------------------------------------------------------------------------------ the parent


def export_rev(rev: str, dest: Path) -> str:
    """``git archive`` of ``rev`` (of this tree's repository) into ``dest``; the full commit id."""
    sha = subprocess.run(
        ["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout.strip()
    dest.mkdir(parents=True)
    archive = subprocess.Popen(["git", "archive", sha], cwd=ROOT, stdout=subprocess.PIPE)
    subprocess.run(["tar", "-x", "-C", str(dest)], stdin=archive.stdout, check=True)
    if archive.wait() != 0:
        raise RuntimeError(f"git archive {sha} failed")
    return sha


def run_child(mode: str, tree: Path, out_file: Path, extra: list[str]) -> dict[str, Any]:
    """This script as a child on ``tree`` (PYTHONPATH at it, cwd in it); its JSON result."""
    env = {**os.environ, "PYTHONPATH": str(tree), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        f"--child-{mode}",
        str(tree),
        "--child-out",
        str(out_file),
        *extra,
    ]
    p = subprocess.run(cmd, cwd=tree, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{mode} child on {tree} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(out_file.read_text())


def _head() -> str:
    sha = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    return sha + (" + uncommitted changes" if dirty else "")


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Export REV, record the states once, run the ABAB children; every figure (see :func:`figures`)."""
    with tempfile.TemporaryDirectory(prefix="bench-speed-") as tmp:
        tmp_p = Path(tmp)
        sha = export_rev(args.against, tmp_p / "rev")
        trees = {"new": ROOT, "old": tmp_p / "rev"}
        record = tmp_p / "states.pkl"
        recorded = None
        for side in ("new", "old"):
            try:
                recorded = {
                    "side": side,
                    **run_child("record", trees[side], tmp_p / "record.json", ["--record", str(record)]),
                }
                break
            except RuntimeError as e:
                print(f"recording the states on the {side} tree failed: {e}", file=sys.stderr)
        extra = [] if args.calls is None else ["--calls", str(args.calls)]
        if recorded is not None:
            extra += ["--record", str(record)]
        children = []
        for i, side in enumerate(abab_order(args.repeats)):
            print(f"  child {i + 1}/{2 * args.repeats}: {side}", file=sys.stderr)
            children.append({"side": side, **run_child("measure", trees[side], tmp_p / f"child{i}.json", extra)})
    return figures(children, {"new": f"{ROOT} ({_head()})", "old": f"{args.against} = {sha[:12]}"}, recorded)


def side_figures(cs: list[dict[str, Any]], tree: str) -> dict[str, Any]:
    """One side's figures, each the median over its children (None where simulate was skipped)."""
    sims = [c["simulate"] for c in cs if "skipped" not in c["simulate"]]

    def med(f: Callable[[dict], float | None]) -> float | None:
        return median([f(s) for s in sims])

    return {
        "tree": tree,
        "files": cs[0]["files"],
        "mj_step_us": median([c["host"]["mj_step_us"] for c in cs]),
        "import_cpu_s": median([c["import_cpu_s"] for c in cs]),
        "loop_cpu_per_sim_s": med(lambda s: s["loop_cpu_s"] / s["sim_s"] if s["loop_cpu_s"] else None),
        "total_cpu_per_sim_s": med(lambda s: s["process_cpu_s"] / s["sim_s"]),
        "setup_cpu_s": med(lambda s: s["run_cpu_s"] - s["loop_cpu_s"] if s["loop_cpu_s"] else None),
        "process_cpu_s": med(lambda s: s["process_cpu_s"]),
        "wall_realtime_x": med(lambda s: s["sim_s"] / s["loop_wall_s"] if s["loop_wall_s"] else None),
        "cpu_realtime_x": med(lambda s: s["sim_s"] / s["loop_cpu_s"] if s["loop_cpu_s"] else None),
        "summary": sims[0]["summary"] if sims else {},
        "simulate_skipped": None if sims else cs[0]["simulate"]["skipped"],
        "summaries_identical_across_repeats": all(s["summary"] == sims[0]["summary"] for s in sims),
    }


def figures(children: list[dict[str, Any]], trees: dict[str, str], recorded: dict | None) -> dict[str, Any]:
    """The per-side figures (medians over repeats), the per-step statistics, the ratios and the checks."""
    sides = {side: side_figures([c for c in children if c["side"] == side], trees[side]) for side in ("old", "new")}
    steps: dict[str, Any] = {}
    for step in STEPS:
        row: dict[str, Any] = {}
        for side in ("old", "new"):
            samples, reason = pooled(children, side, step)
            row[side] = stats_us(samples) if samples else {"skipped": reason}
            checks = {
                k: v
                for c in children
                if c["side"] == side
                for k, v in c["steps"].get(step, {}).items()
                if k not in ("cpu_ns", "skipped")
            }
            row[side].update(checks)
        row["ratio"] = {k: ratio(row["new"].get(k), row["old"].get(k)) for k in ("median", "p90", "p99")}
        steps[step] = row
    old, new = sides["old"], sides["new"]
    sim = {
        k: {"old": old[k], "new": new[k], "ratio": ratio(new[k], old[k])}
        for k in (
            "loop_cpu_per_sim_s",
            "total_cpu_per_sim_s",
            "setup_cpu_s",
            "import_cpu_s",
            "process_cpu_s",
            "wall_realtime_x",
            "cpu_realtime_x",
        )
    }
    targets = {
        "simulate CPU cut, loop (old/new CPU per sim s)": {
            "value": ratio(old["loop_cpu_per_sim_s"], new["loop_cpu_per_sim_s"]),
            "target": 4.0,
            "rule": ">=",
        },
        "simulate CPU cut, whole process (old/new)": {
            "value": ratio(old["total_cpu_per_sim_s"], new["total_cpu_per_sim_s"]),
            "target": 4.0,
            "rule": ">=",
        },
        "simulate x real time, wall (new)": {"value": new["wall_realtime_x"], "target": 8.0, "rule": ">="},
        "simulate x real time, CPU (new, sim s / loop CPU s)": {
            "value": new["cpu_realtime_x"],
            "target": 8.0,
            "rule": ">=",
        },
    }
    for t in targets.values():
        t["met"] = None if t["value"] is None else t["value"] >= t["target"]
    return {
        "trees": {s: {"tree": sides[s]["tree"], "files": sides[s]["files"]} for s in sides},
        "repeats": len(children) // 2,
        "recorded_from": recorded,
        "host": {
            "mj_step_us": {"old": old["mj_step_us"], "new": new["mj_step_us"]},
            "old_simulate_cpu_per_sim_s": old["loop_cpu_per_sim_s"],
        },
        "simulate": sim,
        "simulate_skipped": {s: sides[s]["simulate_skipped"] for s in sides},
        "steps": steps,
        "agreement": agreement(old["summary"], new["summary"]),
        "deterministic": {s: sides[s]["summaries_identical_across_repeats"] for s in sides},
        "summaries": {s: sides[s]["summary"] for s in sides},
        "targets": targets,
    }


def _f(x: float | None, spec: str = "8.2f") -> str:
    return f"{'-':>{spec.split('.')[0]}}" if x is None else format(x, spec)


def host_line(res: dict[str, Any]) -> str:
    """The host-speed figure printed beside every result."""
    h = res["host"]
    return (
        f"[host: mj_step {_f(h['mj_step_us']['old'], '.1f')} us (old tree) / {_f(h['mj_step_us']['new'], '.1f')} us"
        f" (new); old simulate {_f(h['old_simulate_cpu_per_sim_s'], '.3f')} CPU s per sim s]"
    )


def print_report(res: dict[str, Any]) -> None:
    hl = host_line(res)
    print(f"\n## bench_speed: {res['repeats']} repeat(s) per side, ABAB")
    for side in ("old", "new"):
        t = res["trees"][side]
        print(f"{side}: {t['tree']}\n     imports: {', '.join(t['files'].values())}")
    rec = res["recorded_from"]
    print(
        "states: "
        + (
            "none recorded (steps not measured)"
            if rec is None
            else f"recorded on the {rec['side']} tree: {rec['steps']} plant steps, {rec['frames']} frames, "
            f"{rec['ticks']} controller ticks"
        )
    )
    print(f"\n## simulate (default run, stopped, seed 0)  {hl}")
    print(f"{'figure':24} {'old':>9} {'new':>9} {'new/old':>8}")
    for name, r in res["simulate"].items():
        print(f"{name:24} {_f(r['old'], '9.3f')} {_f(r['new'], '9.3f')} {_f(r['ratio'], '8.3f')}")
    for side, reason in res["simulate_skipped"].items():
        if reason:
            print(f"  simulate ({side}) skipped: {reason}")
    print(f"\n## steps: CPU us per call (median p90 p99; n calls pooled over repeats)  {hl}")
    print(
        f"{'step':20} {'old med':>8} {'p90':>8} {'p99':>8} {'n':>6} | {'new med':>8} {'p90':>8} {'p99':>8} {'n':>6}"
        f" | {'ratio med':>9} {'p90':>6} {'p99':>6}"
    )
    notes = []
    for step, row in res["steps"].items():
        cells = []
        for side in ("old", "new"):
            r = row[side]
            if "median" in r:
                cells.append(f"{r['median']:8.1f} {r['p90']:8.1f} {r['p99']:8.1f} {r['n']:6d}")
            else:
                cells.append(f"{'skipped':>8} {'':8} {'':8} {'':6}")
                notes.append(f"{step} ({side}) skipped: {r['skipped']}")
            extra = {k: v for k, v in r.items() if k not in ("median", "p90", "p99", "n", "skipped")}
            if extra:
                notes.append(f"{step} ({side}) replay check: " + ", ".join(f"{k}={v:.3g}" for k, v in extra.items()))
        rt = row["ratio"]
        print(
            f"{step:20} {cells[0]} | {cells[1]} | {_f(rt['median'], '9.3f')} {_f(rt['p90'], '6.2f')} "
            f"{_f(rt['p99'], '6.2f')}"
        )
    for n in notes:
        print("  " + n)
    print(f"\n## agreement of the two simulate summaries (tolerance: |new-old| <= rel*|old| + abs)  {hl}")
    for name, r in res["agreement"].items():
        tol = AGREEMENT_TOL.get(name)
        print(
            f"{name:24} old {r['old']!s:>22} new {r['new']!s:>22}  {'agree' if r['agree'] else 'DIFFER'}"
            + (f"  (rel {tol[0]}, abs {tol[1]})" if tol else "")
        )
    print(f"summaries identical across repeats: {res['deterministic']}")
    print(f"\n## headroom targets  {hl}")
    for name, t in res["targets"].items():
        verdict = "-" if t["met"] is None else ("met" if t["met"] else "NOT met")
        print(f"{name:52} {_f(t['value'], '8.2f')}   target {t['rule']} {t['target']:.1f}   {verdict}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--against", default=DEFAULT_REV, help=f"the revision to compare with (default {DEFAULT_REV})")
    p.add_argument("--repeats", type=int, default=3, help="children per side, alternating old/new (default 3)")
    p.add_argument("--calls", type=int, default=None, help="at most this many calls per step (default: the whole run)")
    p.add_argument("--json", metavar="FILE", help="write every figure as JSON ('-' for stdout)")
    p.add_argument("--child-measure", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--child-record", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--child-out", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--record", type=Path, help=argparse.SUPPRESS)  # the states file (written by --child-record)
    return p


def _child_main(args: argparse.Namespace) -> int:
    tree = args.child_measure or args.child_record
    sys.path.insert(0, str(tree))  # before the script's own directory (bench/), as PYTHONPATH says
    os.environ.setdefault("MUJOCO_GL", "egl")
    res = child_measure(tree, args.record, args.calls) if args.child_measure else child_record(tree, args.record)
    args.child_out.write_text(json.dumps(res))
    return 0


def write_json(res: object, dest: str | None) -> None:
    """Write a benchmark's results as JSON to ``dest``: a file, ``-`` for stdout, None or "" for nowhere."""
    if dest == "-":
        json.dump(res, sys.stdout, indent=2)
        print()
    elif dest:
        Path(dest).write_text(json.dumps(res, indent=2))


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.child_measure or args.child_record:
        return _child_main(args)
    if args.repeats < 1:
        build_parser().error("--repeats must be >= 1")
    signal.signal(signal.SIGTERM, _exit_on_sigterm)  # subprocess.run kills the running child on the way out
    res = measure(args)
    print_report(res)
    write_json(res, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
