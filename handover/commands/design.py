"""``handover design``: the paper's K vs. the re-design, the Sigma fit, and the DBF switch times."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from shared import paper
from shared.dbf import DEFAULT_THRESHOLDS, omega_matrix, switch_time_s, t_rho1_below
from shared.design import (
    LinearController,
    closed_loop,
    comparison_table,
    paper_controller,
    redesign_controller,
    spectral_radius,
)
from shared.errors import ConfigError
from shared.pendulum import compare_with_printed, fit_printed_sigma, printed_plant


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--T",
        type=float,
        default=paper.CONTROL_PERIOD_S,
        metavar="SECONDS",
        help=f"sample period of the controllers (default {paper.CONTROL_PERIOD_S} s, §4.3)",
    )
    parser.add_argument(
        "--omega",
        type=float,
        default=float(paper.DBF_OMEGA[0, 1]),
        metavar="W",
        help=f"anti-diagonal of Omega in eq. 2 (default {paper.DBF_OMEGA[0, 1]}, §4.2)",
    )


def _controller_json(k: LinearController) -> dict:
    return {
        "AK": k.AK.tolist(),
        "BK": k.BK.tolist(),
        "CK": k.CK.tolist(),
        "DK": k.DK.tolist(),
        "eig_AK": [[float(e.real), float(e.imag)] for e in np.linalg.eigvals(k.AK)],
        "spectral_radius": spectral_radius(closed_loop(printed_plant(), k)),
    }


def build_report(T_s: float, omega: float) -> dict:
    """The report as a JSON-ready dict (see module docstring for the keys)."""
    if not (math.isfinite(T_s) and T_s > 0.0):
        raise ConfigError(f"--T must be a positive number of seconds, got {T_s}")
    if not math.isfinite(omega) or omega == 0.0:
        raise ConfigError(f"--omega must be finite and non-zero (Omega = 0 never leaves H0), got {omega}")
    times = t_rho1_below(DEFAULT_THRESHOLDS, Omega=omega_matrix(omega), dt_s=min(T_s, 0.01))
    fit = fit_printed_sigma()
    return {
        "T": T_s,
        "paper": _controller_json(paper_controller(T_s)),
        "redesign": _controller_json(redesign_controller(T_s)),
        "comparison": [
            {"quantity": r.quantity, "paper": None if math.isnan(r.paper) else r.paper, "redesign": r.redesign}
            for r in comparison_table(T_s)
        ],
        "dbf": {
            "omega": omega,
            "t_rho1_below": {f"{level:g}": times[level] for level in DEFAULT_THRESHOLDS},
            "switch_time_0.9_to_0.1": switch_time_s(times),
        },
        "linearisation": {
            "printed_params": vars(paper.PRINTED_PENDULUM),
            "vs_printed": [
                {
                    "element": r.name,
                    "derived": r.derived,
                    "printed": r.printed,
                    "relative_difference": r.relative_difference,
                }
                for r in compare_with_printed(paper.PRINTED_PENDULUM)
            ],
            "fitted_params": vars(fit.params),
            "fit_max_abs_residual": fit.max_abs_residual,
            "fitted_vs_printed": [
                {"element": r.name, "derived": r.derived, "printed": r.printed}
                for r in compare_with_printed(fit.params)
            ],
        },
    }


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:12.5g}"


def _text(report: dict) -> str:
    lines = [f"Sample period T = {report['T']} s", "", f"{'quantity':34s} {'paper':>12s} {'redesign':>12s}"]
    for row in report["comparison"]:
        lines.append(f"{row['quantity']:34s} {_fmt(row['paper']):>12s} {_fmt(row['redesign']):>12s}")
    for name in ("paper", "redesign"):
        k = report[name]
        lines += [
            "",
            f"{name} K:",
            f"  AK = {np.round(k['AK'], 4).tolist()}",
            f"  BK = {np.round(k['BK'], 4).tolist()}",
            f"  CK = {np.round(k['CK'], 4).tolist()}",
            f"  DK = {np.round(k['DK'], 4).tolist()}",
        ]
    lin = report["linearisation"]
    lines += [
        "",
        "Sigma: derived from printed parameters (M=0.70) vs printed",
        f"{'element':8s} {'derived':>10s} {'printed':>10s} {'rel diff':>10s}",
    ]
    for r in lin["vs_printed"]:
        lines.append(f"{r['element']:8s} {r['derived']:10.4f} {r['printed']:10.4f} {r['relative_difference']:10.3%}")
    p = lin["fitted_params"]
    lines += [
        "",
        f"Parameters reproducing the printed Sigma: M = {p['M_kg']:.4f} kg, m = {p['m_kg']:.4f} kg, "
        f"l = {p['l_m']:.3f} m, J = {p['J_kgm2']:.5f} kg m^2 (max abs residual {lin['fit_max_abs_residual']:.4f})",
    ]
    dbf = report["dbf"]
    lines += [
        "",
        f"DBF (omega = {dbf['omega']}): rho1 falls below "
        + ", ".join(f"{k} at {v:.3f} s" for k, v in dbf["t_rho1_below"].items())
        + f"; 0.9 -> 0.1 takes {dbf['switch_time_0.9_to_0.1']:.3f} s",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    report = build_report(args.T, args.omega)
    print(json.dumps(report, indent=2) if args.json else _text(report))
    return 0
