"""Mutation check of the fast tests: does each area's tests fail when its product code is broken by hand?

Each :class:`Mutation` is one named edit of product code (a file, a text that must occur in it exactly
once, its replacement). The script copies the working tree (``git ls-files`` tracked and untracked, not
ignored) to a temporary directory, never touching the checkout itself, runs each area's tests there once
unmutated (they must pass: the baseline), then for each mutation applies it to the copy, runs that area's
unit and in-process tests (``pytest -x -q``, a timeout per mutation), and puts the file back. A mutation
is *caught* when the tests fail (a timeout counts as caught and is shown as such), *missed* when they pass.
Prints a table grouped by area; ``study`` marks the mutations a hand-made mutation study once found
missed. Exits 1 when any mutation is missed, its text is no longer in its file (stale) or a baseline
fails; 0 when every mutation is caught.

    MUJOCO_GL=egl .venv/bin/python bench/mutation_check.py [--area NAME ...] [--list] [--timeout S]

Tests run with ``-p no:tiers -m 'not live'``: the areas name their test files, and live tests (ports,
processes) stay out whether or not a file marks its tiers. See docs/testing.md.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    """Replace ``old`` (exactly once in ``path``, relative to the tree) with ``new``; ``study``: a break of
    a kind the mutation study found missed (a hole the tests have since closed)."""

    area: str
    name: str
    path: str
    old: str
    new: str
    study: bool = False


AREA_TESTS: dict[str, tuple[str, ...]] = {
    "arbiter": ("tests/test_arbiter.py",),
    "swap & certificate": (
        "tests/test_authority.py",
        "tests/test_stability.py",
        "tests/test_dbf.py",
        "tests/test_arbiter.py",
    ),
    "guard's clocks": ("tests/test_period.py", "tests/test_guard.py"),
    "model error": ("tests/test_model_error.py",),
    "sweep table": (
        "tests/test_sweep.py::test_the_table_groups_over_the_seeds_with_rates_means_and_worsts_of_known_rows",
        "tests/test_sweep.py::test_the_grid_is_the_product_of_its_axes_in_order",
        "tests/test_sweep.py::test_a_resume_after_a_torn_last_line_writes_each_rerun_on_a_line_of_its_own",
    ),
    "Foxglove scene": ("tests/test_view.py", "-k", "not chromium"),
    "eq. 12": ("tests/test_eq12.py",),
    "relay": ("tests/test_relay.py",),
}
"""Each area's pytest arguments (files, a ``-k`` selection): the fast tests that guard it."""

ARB = "services/plant/arbiter.py"
AUTH = "shared/authority.py"
STAB = "shared/stability.py"
SUP = "services/controller/supervised.py"
ME = "shared/model_error.py"
SWEEP = "handover/sweep.py"
FOX = "handover/tools/foxglove.py"
RELAY = "services/controller/relay.py"

MUTATIONS: tuple[Mutation, ...] = (
    # ----- arbiter
    Mutation(
        "arbiter",
        "failover to a standby whose own command of the period is missing",
        ARB,
        "if not s_other.has(j) or s_other.epoch is None or s_other.gone:",
        "if s_other.epoch is None or s_other.gone:",
    ),
    Mutation(
        "arbiter",
        "a gap of both counted towards the leader's ride-through",
        ARB,
        "        if outrun < needed:\n",
        "        if missed < needed:\n",
    ),
    Mutation(
        "arbiter",
        "a blend whose shares do not sum to the schedule's total applied",
        ARB,
        'if abs(sum(shares) - self._total(k)) > SHARE_TOLERANCE:\n            self.refused["sum"] += 1',
        'if False:\n            self.refused["sum"] += 1',
    ),
    Mutation(
        "arbiter",
        "a stall ridden through 11 periods, not 10 (30 ms)",
        ARB,
        "self.ride_periods = max(1, round(STALL_RIDE_THROUGH_S / period_s))",
        "self.ride_periods = max(1, round(STALL_RIDE_THROUGH_S / period_s)) + 1",
    ),
    Mutation(
        "arbiter",
        "no hysteresis for the new leader after a failover",
        ARB,
        'return HYSTERESIS_FACTOR * self.ride_periods, "stall"',
        'return self.ride_periods, "stall"',
    ),
    Mutation(
        "arbiter", "a gone leader ridden through like a stall", ARB, "        if lost.gone:\n", "        if False:\n"
    ),
    Mutation(
        "arbiter",
        "a command's share not checked against the plant's schedule",
        ARB,
        "if abs(cmd.share - expected) > SHARE_TOLERANCE:",
        "if False:",
    ),
    Mutation(
        "arbiter",
        "a swap begun with a standby that is not in step",
        ARB,
        "if not self.slots[to].has(k - IN_STEP_PERIODS):",
        "if False:",
    ),
    # ----- swap & certificate
    Mutation(
        "swap & certificate",
        "certify_pair accepts an uncertified pair",
        AUTH,
        'return f"blend of {design_a} and {design_b} not certified: {exc}"',
        'return ""',
        True,
    ),
    Mutation(
        "swap & certificate",
        "the swap's blend replaced by a hard switch at half way",
        AUTH,
        "        s = self._to[i]\n        return 1.0 - s, s",
        "        s = float(self._to[i] >= 0.5)\n        return 1.0 - s, s",
        True,
    ),
    Mutation(
        "swap & certificate",
        "the swap done at an outgoing share of 1e-2, not 1e-3",
        AUTH,
        "while 1.0 - to[-1] >= SWAP_DONE_SHARE:",
        "while 1.0 - to[-1] >= 1e-2:",
    ),
    Mutation(
        "swap & certificate",
        "the incoming share held by any epoch of the standby's name",
        AUTH,
        "elif name == auth.swap_to and auth.swap_k0 >= 0 and epoch == auth.standby_epoch:",
        "elif name == auth.swap_to and auth.swap_k0 >= 0:",
    ),
    Mutation(
        "swap & certificate",
        "the blend's grid check skipped (left to the LMI)",
        STAB,
        "    if not worst_radius < 1.0:\n",
        "    if False:\n",
    ),
    Mutation(
        "swap & certificate",
        "a vertex that does not stabilise alone not refused",
        STAB,
        '        if not radius < 1.0:\n            raise DesignError(\n                f"controller {i + 1} alone',
        '        if False:\n            raise DesignError(\n                f"controller {i + 1} alone',
    ),
    # ----- guard's clocks
    Mutation(
        "guard's clocks",
        "the tip age counted from the delivery, not the capture",
        SUP,
        "            self.t_tip_delivered_s = tips.t_delivered_s",
        "            self.t_tip_delivered_s = t_s",
        True,
    ),
    Mutation(
        "guard's clocks",
        "the tip age counted from the newest found estimate only",
        SUP,
        "        if tips.t_delivered_s is not None:\n            self.t_tip_delivered_s = tips.t_delivered_s",
        "        if tips.t_capture_s is not None:\n            self.t_tip_delivered_s = tips.t_capture_s",
    ),
    Mutation(
        "guard's clocks",
        "an estimate due at its capture (no latency)",
        "services/controller/tips.py",
        "captures[0] + self.tip_latency_s <= t_s + DUE_TOL_S",
        "captures[0] <= t_s + DUE_TOL_S",
    ),
    Mutation(
        "guard's clocks",
        "the joint age judged before the plant runs",
        "services/controller/guard.py",
        "if plant_running and joint_age_s > self.joint_stale_s:",
        "if joint_age_s > self.joint_stale_s:",
    ),
    # ----- model error
    Mutation(
        "model error",
        "the pendulum's length error with its sign flipped",
        ME,
        "(1.0 + rel[2]) * nominal.l_m",
        "(1.0 - rel[2]) * nominal.l_m",
        True,
    ),
    Mutation(
        "model error",
        "the DH length errors with their sign flipped",
        ME,
        "lengths[idx] += err.link_length_m[k]",
        "lengths[idx] -= err.link_length_m[k]",
        True,
    ),
    Mutation(
        "model error",
        "the camera's rotation error with its sign flipped",
        ME,
        "np.add(nominal.camera_rotvec_rad, err.camera_rotvec_rad)",
        "np.subtract(nominal.camera_rotvec_rad, err.camera_rotvec_rad)",
        True,
    ),
    Mutation(
        "model error",
        "the grasp offsets ignored",
        ME,
        "handle_offsets_m=tuple(_vec3(np.add(n, row)) for n, row in "
        "zip(nominal.handle_offsets_m, err.grasp_offset_m)),",
        "handle_offsets_m=nominal.handle_offsets_m,",
        True,
    ),
    Mutation(
        "model error",
        "model_error_scale ignored",
        ME,
        "spread = PRESETS[run.model_error].scaled(run.model_error_scale)",
        "spread = PRESETS[run.model_error]",
        True,
    ),
    Mutation(
        "model error",
        "the tracker calibrated on the true rig",
        "services/vision/pipeline.py",
        "calibration=rig.DEFAULT_PARAMS)",
        "calibration=true_rig_params(run))",
        True,
    ),
    Mutation(
        "model error",
        "the camera's position error with its sign flipped",
        ME,
        "np.add(nominal.camera_pos_offset_m, err.camera_pos_m)",
        "np.subtract(nominal.camera_pos_offset_m, err.camera_pos_m)",
    ),
    Mutation(
        "model error",
        "the link masses' error with its sign flipped",
        ME,
        "links.mass_kg * (1.0 + err.link_mass_rel[k])",
        "links.mass_kg * (1.0 - err.link_mass_rel[k])",
    ),
    Mutation(
        "model error",
        "an explicit half-width ignored",
        ME,
        "    return replace(spread, **explicit)",
        "    return spread",
    ),
    # ----- sweep table
    Mutation(
        "sweep table",
        "the worst internal force as the min",
        SWEEP,
        '"f_int_max_worst_N": _stat(f_max, max),',
        '"f_int_max_worst_N": _stat(f_max, min),',
        True,
    ),
    Mutation(
        "sweep table",
        "the worst tilt as the min",
        SWEEP,
        '"tilt_max_worst_rad": _stat(tilt, max),',
        '"tilt_max_worst_rad": _stat(tilt, min),',
        True,
    ),
    Mutation(
        "sweep table",
        "no grouping over the seeds",
        SWEEP,
        'return tuple((n, v) for n, v in point.axes if n != "seed")',
        "return tuple(point.axes)",
        True,
    ),
    Mutation(
        "sweep table",
        "the below-4 N rate counting runs not completed",
        SWEEP,
        'if r["completed"] and (r["max_internal_force_N"] or 0.0) < BOUND_N',
        'if (r["max_internal_force_N"] or 0.0) < BOUND_N',
        True,
    ),
    Mutation(
        "sweep table",
        "the completion rate over the runs that gave a force",
        SWEEP,
        '"completion_rate": sum(1 for r in members if r["completed"]) / n,',
        '"completion_rate": sum(1 for r in members if r["completed"]) / len(f_max),',
    ),
    Mutation(
        "sweep table",
        "the rms force's mean as its max",
        SWEEP,
        '"f_int_rms_mean_N": _stat(f_rms, lambda v: sum(v) / len(v)),',
        '"f_int_rms_mean_N": _stat(f_rms, max),',
    ),
    Mutation(
        "sweep table",
        "a resume appends onto a torn last line",
        SWEEP,
        "    _drop_torn_tail(path)\n    done = read_rows(path)",
        "    done = read_rows(path)",
        True,
    ),
    Mutation(
        "sweep table",
        "a resume reruns the points already written",
        SWEEP,
        "todo = [p.run.as_dict() for p in points if p.key not in done]",
        "todo = [p.run.as_dict() for p in points]",
    ),
    # ----- Foxglove scene
    Mutation(
        "Foxglove scene",
        "orientations sent w, x, y, z (MuJoCo's order)",
        FOX,
        "p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = x, y, z, w",
        "p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = w, x, y, z",
        True,
    ),
    Mutation(
        "Foxglove scene",
        "box sizes sent as MuJoCo's half sizes",
        FOX,
        'cube.size.x, cube.size.y, cube.size.z = 2 * sx, 2 * sy, (2 * sz if s.kind == "box" else 2e-3)',
        'cube.size.x, cube.size.y, cube.size.z = sx, sy, (sz if s.kind == "box" else 2e-3)',
        True,
    ),
    Mutation(
        "Foxglove scene",
        "a cylinder's length sent as its half length",
        FOX,
        "cyl.size.x, cyl.size.y, cyl.size.z = 2 * sx, 2 * sx, 2 * sy",
        "cyl.size.x, cyl.size.y, cyl.size.z = 2 * sx, 2 * sx, sy",
        True,
    ),
    Mutation(
        "Foxglove scene",
        "an ellipsoid drawn as a sphere of its first radius",
        FOX,
        '(2 * sx,) * 3 if s.kind == "sphere" else (2 * sx, 2 * sy, 2 * sz)',
        "(2 * sx,) * 3",
    ),
    Mutation(
        "Foxglove scene",
        "a capsule without its caps",
        FOX,
        'if s.kind == "capsule":',
        "if False:",
        True,
    ),
    Mutation(
        "Foxglove scene",
        "capsule caps along the body's z, not the geom's own",
        FOX,
        "s.pos_B + _rotate(s.quat_B, np.array([0.0, 0.0, sign * sy]))",
        "s.pos_B + np.array([0.0, 0.0, sign * sy])",
        True,
    ),
    Mutation(
        "Foxglove scene",
        "capsule caps turned the inverse way",
        FOX,
        "return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)",
        "return v + 2.0 * np.cross(u, np.cross(u, v) - w * v)",
    ),
    Mutation(
        "Foxglove scene",
        "geoms posed without their pose in the body",
        "shared/geoms.py",
        "quat_B=np.array(model.geom_quat[g], dtype=np.float64),",
        "quat_B=np.array([1.0, 0.0, 0.0, 0.0]),",
    ),
    # ----- eq. 12
    Mutation(
        "eq. 12",
        "the hand's bias acceleration Jdot qd left out",
        "services/controller/arm_model.py",
        "[a0 - j0, a1 - j1, a2 - j2, a3 - j3, a4 - j4, a5 - j5]",
        "[a0, a1, a2, a3, a4, a5]",
    ),
    Mutation(
        "eq. 12",
        "the hand's wrench left out of the torque",
        "services/controller/arm_model.py",
        "        if w_hand is None:\n            return np.dot(self._1_qdd, self._FM, out=out)",
        "        if True:\n            return np.dot(self._1_qdd, self._FM, out=out)",
    ),
    # ----- the relay along n arms
    Mutation(
        "relay",
        "Omega couples neighbours that do not hold yet",
        RELAY,
        "        settled = [i for i in range(self._n) if self._settled(i, t)]",
        "        settled = list(range(self._n))",
    ),
    Mutation(
        "relay",
        "an arm lets go at half its share, not below release_rho",
        RELAY,
        "            and self.rho[i] < self.cfg.release_rho",
        "            and self.rho[i] < 0.5",
    ),
    Mutation(
        "relay",
        "N from the reach margins with the wrong sign (authority to the worst-placed arm)",
        RELAY,
        "            N[i, i] = self.margins_m[i] / self.relay.margin_scale_m",
        "            N[i, i] = -self.margins_m[i] / self.relay.margin_scale_m",
    ),
    Mutation(
        "relay",
        "a dropped arm's share left in the flow",
        "shared/dbf.py",
        "        v[i] = 0.0\n",
        "        v[i] = v[i]\n",
    ),
    Mutation(
        "relay",
        "the reference never stops",
        "services/controller/controller.py",
        "        t_ref = min(t - self._t_origin, self._t_ref_stop)",
        "        t_ref = t - self._t_origin",
    ),
    Mutation(
        "relay",
        "the plant's blend of n arms waits for the first two only (a mix of two periods)",
        ARB,
        "                if any(c is None or c[0].k != k for c in s.newest):",
        "                if any(c is None or c[0].k != k for c in s.newest[:2]):",
    ),
    Mutation(
        "relay",
        "a standby's relay does not take the leader's grasp as its own",
        RELAY,
        "            if closed and state in (APPROACH, TRACK):",
        "            if False:",
    ),
)


@dataclass
class Outcome:
    mutation: Mutation | None
    area: str
    result: str  # caught, timeout, missed, stale, passed (a baseline), failed (a baseline)
    seconds: float
    first_failure: str = ""


def copy_tree(dest: Path) -> int:
    """Copy the checkout's files (tracked and untracked, not ignored; what exists) into ``dest``; how many."""
    out = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        check=True,
        capture_output=True,
    ).stdout
    n = 0
    for rel in sorted({p for p in out.decode().split("\0") if p}):
        src = ROOT / rel
        if not src.is_file():  # deleted in the working tree, or a directory entry
            continue
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, target, follow_symlinks=False)
        n += 1
    return n


def run_tests(tree: Path, args: tuple[str, ...], timeout_s: float) -> tuple[str, float, str]:
    """``pytest -x -q`` of ``args`` in ``tree``: (``passed`` | ``failed`` | ``timeout``, wall s, the first
    FAILED/ERROR line, or when passed pytest's count line: "12 passed, 3 deselected in 5.1s"). The run is
    its own process group, killed whole on a timeout."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), PYTHONPATH=str(tree))
    env["PYTHONDONTWRITEBYTECODE"] = "1"  # no .pyc: a mutation and its undo may share a size and an mtime second
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p", "no:tiers"]
    cmd += ["-m", "not live", *args]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    )
    try:
        output, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return "timeout", time.monotonic() - t0, ""
    wall = time.monotonic() - t0
    first = next((ln for ln in output.splitlines() if re.match(r"(FAILED|ERROR) ", ln)), "")
    if proc.returncode == 0:
        counts = [ln.strip("= ") for ln in output.splitlines() if re.search(r"\d+ passed", ln)]
        return "passed", wall, counts[-1] if counts else ""
    if proc.returncode == 5 or (not first and proc.returncode != 1):  # nothing collected, or pytest broke
        tail = " / ".join(output.strip().splitlines()[-3:])
        return "failed", wall, f"pytest exit {proc.returncode}: {tail}"
    return "failed", wall, first


def check(tree: Path, mutations: list[Mutation], timeout_s: float, log: Callable[[str], None] = print) -> list[Outcome]:
    """Baselines of the mutations' areas, then each mutation applied to ``tree``, tested and undone."""
    outcomes: list[Outcome] = []
    areas = list(dict.fromkeys(m.area for m in mutations))
    broken: set[str] = set()
    for area in areas:
        result, wall, first = run_tests(tree, AREA_TESTS[area], timeout_s)
        outcomes.append(Outcome(None, area, result, wall, first))
        log(f"baseline {area}: {result} ({wall:.0f} s) {first}")
        if result != "passed":
            broken.add(area)
    for m in mutations:
        if m.area in broken:
            continue
        path = tree / m.path
        original = path.read_text()
        if original.count(m.old) != 1:
            found = f"old text found {original.count(m.old)} times in {m.path}"
            outcomes.append(Outcome(m, m.area, "stale", 0.0, found))
            log(f"stale  {m.name}")
            continue
        path.write_text(original.replace(m.old, m.new))
        try:
            result, wall, first = run_tests(tree, AREA_TESTS[m.area], timeout_s)
        finally:
            path.write_text(original)
        verdict = {"failed": "caught", "timeout": "timeout", "passed": "missed"}[result]
        outcomes.append(Outcome(m, m.area, verdict, wall, first))
        log(f"{verdict:7s} {m.area}: {m.name} ({wall:.0f} s) {first}")
    return outcomes


def table(outcomes: list[Outcome]) -> str:
    """The outcomes as markdown, grouped by area, with a count per area."""
    lines = ["| area | mutation | study | result | s | first failing test |", "|---|---|---|---|---|---|"]
    for area in dict.fromkeys(o.area for o in outcomes):
        rows = [o for o in outcomes if o.area == area and o.mutation is not None]
        base = next(o for o in outcomes if o.area == area and o.mutation is None)
        if base.result != "passed":
            why = f"**baseline {base.result}** | {base.seconds:.0f} | {base.first_failure}"
            lines.append(f"| {area} | (baseline) | | {why} |")
            continue
        for o in rows:
            assert o.mutation is not None
            test = re.sub(r"^(FAILED|ERROR) ", "", o.first_failure).split(" - ")[0]
            result = o.result if o.result == "caught" else f"**{o.result}**"
            study = "missed" if o.mutation.study else ""
            lines.append(f"| {area} | {o.mutation.name} | {study} | {result} | {o.seconds:.0f} | {test} |")
        caught = sum(o.result in ("caught", "timeout") for o in rows)
        count = f"{base.seconds:.0f} | unmutated: {base.first_failure}"
        lines.append(f"| {area} | **{caught} of {len(rows)} caught** | | | {count} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--area", action="append", choices=list(AREA_TESTS), help="only this area (repeatable)")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--timeout", type=float, default=600.0, help="per test run (s; default 600)")
    parser.add_argument("--keep", action="store_true", help="keep the tree's copy (its path is printed)")
    args = parser.parse_args(argv)
    mutations = [m for m in MUTATIONS if not args.area or m.area in args.area]
    if args.list:
        for m in mutations:
            print(f"{m.area}: {m.name} ({m.path}){'  [study: missed]' if m.study else ''}")
        return 0
    tree = Path(tempfile.mkdtemp(prefix="mutation-check-"))
    try:
        n = copy_tree(tree)
        print(f"{n} files of {ROOT} copied to {tree}; {len(mutations)} mutations", flush=True)
        outcomes = check(tree, mutations, args.timeout, log=lambda s: print(s, flush=True))
    finally:
        if args.keep:
            print(f"copy kept: {tree}")
        else:
            shutil.rmtree(tree, ignore_errors=True)
    print()
    print(table(outcomes))
    bad = [o for o in outcomes if o.result in ("missed", "stale", "failed")]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
