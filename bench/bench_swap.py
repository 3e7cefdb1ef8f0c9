"""The paper's §1 argument between two controller processes, in process: a swap by Double Bracket Flow
against a hard switch and against both controllers at full output ("reliable control").

Runs ``handover simulate`` (:func:`handover.sim.run`, seed 0, stopped) without a swap (the printed K,
and the re-designed and the slow K alone, for their own noise levels), then with a standby and a swap at ``--swap-at-s``
(6 s: in the two-hand phase) in each ``swap_mode`` (dbf, hard, both) for the pairs paper -> paper and
paper -> redesign, and a forced dbf and hard swap paper -> slow (a pair whose blend is not certified:
the live plant refuses it, simulate runs it and reports the certificate). Prints one table row per run:
the run's completion, max internal force, max tilt, largest commanded-torque and force jumps (the
summary's, over the two-hand phase), and of the swap window (its start to 1 s after it is done) the
max internal force, the max tilt and the largest part of a torque jump that is the shares' change
(``max_blend_step_Nm``). Writes ``docs/figures/swap_sigma_rho.png``: sigma and rho through the
paper -> redesign dbf swap.

    MUJOCO_GL=egl .venv/bin/python bench/bench_swap.py [--json FILE] [--figure PATH]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FIGURE = ROOT / "docs" / "figures" / "swap_sigma_rho.png"

RUNS: tuple[tuple[str, str, str], ...] = (
    ("paper", "", ""),
    ("redesign", "", ""),
    ("slow", "", ""),
    *(("paper", to, mode) for to in ("paper", "redesign") for mode in ("dbf", "hard", "both")),
    ("paper", "slow", "dbf"),
    ("paper", "slow", "hard"),
)
"""(design, standby design or "" for no standby, swap_mode) of each run, in table order."""

COLUMNS = (
    ("completed", "completed"),
    ("max_internal_force_N", "f_int N"),
    ("max_abs_theta_rad", "tilt rad"),
    ("max_torque_jump_Nm", "dtau N m"),
    ("max_force_jump_N", "df N"),
)
SWAP_COLUMNS = (
    ("max_internal_force_N", "swap f_int N"),
    ("max_abs_theta_rad", "swap tilt rad"),
    ("max_blend_step_Nm", "blend step N m"),
)


def run_one(design: str, standby_design: str, mode: str, swap_at_s: float) -> tuple[dict[str, Any], dict]:
    """The summary and the arrays of one in-process run (seed 0, stopped)."""
    from handover.sim import SimConfig, run
    from shared.config import DEFAULTS

    cfg = replace(DEFAULTS, design=design)
    if standby_design:
        cfg = replace(cfg, standby=True, standby_design=standby_design, swap_at_s=swap_at_s, swap_mode=mode)
    result = run(SimConfig(run=cfg))
    return result.summary, result.arrays


def _cell(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def table(rows: list[dict[str, Any]]) -> str:
    """The results as a markdown table, one row per run."""
    head = ["run", *(h for _, h in COLUMNS), *(h for _, h in SWAP_COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        s, swap = r["summary"], r["summary"].get("swap", {})
        cells = [r["label"], *(_cell(s.get(k)) for k, _ in COLUMNS), *(_cell(swap.get(k)) for k, _ in SWAP_COLUMNS)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_sigma_rho(arrays: dict, summary: dict[str, Any], path: Path) -> Path:
    """sigma_a, sigma_b (top) and rho_1, rho_2 (bottom) against sim time, the swap's start and end marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, shares, rho = arrays["t_s"], arrays["shares"], arrays["rho"]
    swap = summary["swap"]
    fig, (ax_s, ax_r) = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax_s.plot(t, shares[:, 0], label=f"sigma_a (controller, {swap['from_design']})")
    ax_s.plot(t, shares[:, 1], label=f"sigma_b (standby, {swap['to_design']})")
    ax_r.plot(t, rho[:, 0], label="rho_1 (arm 1)")
    ax_r.plot(t, rho[:, 1], label="rho_2 (arm 2)")
    both = arrays["holding"].all(axis=1)
    for ax in (ax_s, ax_r):
        for x in (swap["t_start_s"], swap["t_done_s"]):
            if x is not None:
                ax.axvline(x, color="grey", linestyle="--", linewidth=0.8)
        if both.any():
            ax.axvspan(t[both][0], t[both][-1], color="tab:green", alpha=0.08)
        ax.set_ylim(-0.05, 1.05)
        ax.legend(loc="center left", fontsize=8)
        ax.grid(alpha=0.3)
    ax_s.set_ylabel("controller share")
    ax_r.set_ylabel("arm share")
    ax_r.set_xlabel("sim time (s)")
    ax_s.set_title("DBF swap of controllers (shaded: both hands hold; dashed: swap start, done)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--swap-at-s", type=float, default=6.0, help="sim time of the swap (s)")
    p.add_argument("--json", type=Path, default=None, help="also write the rows (summaries) as JSON")
    p.add_argument("--figure", type=Path, default=FIGURE, help="where to write the sigma/rho plot")
    args = p.parse_args()
    rows = []
    for design, to, mode in RUNS:
        label = f"{design} -> {to} {mode}" if to else f"{design}, no swap"
        summary, arrays = run_one(design, to, mode, args.swap_at_s)
        rows.append({"label": label, "summary": summary})
        if (to, mode) == ("redesign", "dbf"):
            print("figure:", plot_sigma_rho(arrays, summary, args.figure))
        if "swap" in summary and summary["swap"]["certificate"]:
            print(f"{label}: {summary['swap']['certificate']}")
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2, default=lambda x: np.asarray(x).tolist()) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
