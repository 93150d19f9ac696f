#!/usr/bin/env python3
"""Reproduce the paper's Table I and Figures 2-6 with one command.

    python tools/reproduce_paper.py --out DIR [--duration S] [--latency {handoff,zero}]

Runs the paper scenario (lockstep, deterministic) with MBNO and with CiLQR and writes into DIR:

* ``results.json``: both runs' metrics, the paper's printed numbers, and the settings used;
* ``table.md``: Table I (mean and RMS position and orientation error) beside the paper's, with the
  paper-style Euler error, its pre-wrap values and the geodesic error, motor-output total variation
  overall and in 30-37 s, ticks with a motor at zero, and planner statistics;
* ``fig2_reference.{png,pdf}`` reference trajectory; ``fig3_u_act_mbno`` and ``fig4_u_act_cilqr``
  motor outputs; ``fig5_errors`` position and orientation errors of both; ``fig6_delta_u`` per-motor
  input increments of both;
* ``mbno/`` and ``cilqr/``: each run's ``log.npz`` and ``metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from flightstack.planning.planner import LATENCY_MODES, PlannerSettings  # noqa: E402
from sitl.metrics import euler_yxz  # noqa: E402
from sitl.runner import run_scenario, write_outputs  # noqa: E402
from sitl.scenarios import get_scenario  # noqa: E402

#: Table I of the paper (Sec. V-A) and the numbers its text gives.
PAPER = {
    "cilqr": {"pos_err_mean_m": 0.0038, "pos_err_rms_m": 0.0046, "ori_err_euler_mean_rad": 0.1027,
              "ori_err_euler_rms_rad": 0.5575, "ori_err_euler_prewrap_mean_rad": 0.0504,
              "ori_err_euler_prewrap_rms_rad": 0.0650},
    "mbno": {"pos_err_mean_m": 0.0095, "pos_err_rms_m": 0.0146, "ori_err_euler_mean_rad": 0.1070,
             "ori_err_euler_rms_rad": 0.5700, "ori_err_euler_prewrap_mean_rad": 0.0507,
             "ori_err_euler_prewrap_rms_rad": 0.0657},
}

ROWS = [
    ("Mean pos [m]", "pos_err_mean_m"),
    ("RMS pos [m]", "pos_err_rms_m"),
    ("Mean ori, Euler [rad]", "ori_err_euler_mean_rad"),
    ("RMS ori, Euler [rad]", "ori_err_euler_rms_rad"),
    ("Mean ori, Euler pre-wrap [rad]", "ori_err_euler_prewrap_mean_rad"),
    ("RMS ori, Euler pre-wrap [rad]", "ori_err_euler_prewrap_rms_rad"),
    ("Mean ori, geodesic [rad]", "ori_err_geodesic_mean_rad"),
    ("RMS ori, geodesic [rad]", "ori_err_geodesic_rms_rad"),
    ("u_act total variation [N]", "u_act_tv_total"),
    ("u_act total variation, 30-37 s [N]", "u_act_tv_30_37s_total"),
    ("ticks with a motor at zero", "ticks_with_motor_at_zero"),
]
PLANNER_ROWS = [("planner solve p50 / p99 / max [ms]", ("planner_solve_ms_p50", "planner_solve_ms_p99", "planner_solve_ms_max")),
                ("planner iterations (mean)", ("planner_iterations_mean",)),
                ("planner windows / fallback windows", ("planner_windows", "planner_fallback_windows")),
                ("planner latency mode", ("planner_latency_mode",))]


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def make_table(metrics: dict) -> str:
    m, c = metrics["mbno"], metrics["cilqr"]
    lines = ["| metric | ours, CiLQR | paper, CiLQR (Our Method) | ours, MBNO | paper, MBNO |",
             "|---|---|---|---|---|"]
    for label, key in ROWS:
        lines.append(f"| {label} | {_fmt(c.get(key))} | {_fmt(PAPER['cilqr'].get(key))} | "
                     f"{_fmt(m.get(key))} | {_fmt(PAPER['mbno'].get(key))} |")
    for label, keys in PLANNER_ROWS:
        lines.append(f"| {label} | {' / '.join(_fmt(c.get(k)) for k in keys)} | - | - | - |")
    lines.append(f"| real-time factor (lockstep) | {_fmt(c['real_time_factor'])} | - | {_fmt(m['real_time_factor'])} | - |")
    return "\n".join(lines) + "\n"


def save_figure(fig, out: Path, name: str) -> None:
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=110)
    fig.savefig(out / f"{name}.pdf")
    plt.close(fig)


def fig_reference(log: dict):
    t = log["t"]
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, name in enumerate("xyz"):
        axes[0].plot(t, log["ref_position"][:, i], label=name)
    axes[0].set_ylabel("position [m]")
    axes[0].legend(loc="best")
    eul = euler_yxz(log["ref_attitude"])
    for i, name in enumerate(["$\\xi_y$", "$\\xi_x$", "$\\xi_z$"]):
        axes[1].plot(t, eul[:, i], label=name)
    axes[1].set_ylabel("orientation (Y-X-Z Euler) [rad]")
    axes[1].set_xlabel("t [s]")
    axes[1].legend(loc="best")
    fig.suptitle("Fig. 2: reference trajectory")
    return fig


def fig_u_act(log: dict, title: str):
    t, u = log["t"], log["u_act"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for i in range(u.shape[1]):
        ax.plot(t, u[:, i], lw=0.8, label=f"motor {i + 1}")
    ax.axvspan(30.0, 37.0, color="0.9", zorder=0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("$u_{act}$ [N]")
    ax.legend(ncol=4, fontsize=7, loc="upper left")
    ax.set_title(title)
    return fig


def fig_errors(logs: dict):
    fig, axes = plt.subplots(2, 3, figsize=(11, 5), sharex=True)
    for label, log in logs.items():
        ep = log["ref_position"] - log["position"]
        eo = euler_yxz(log["attitude"]) - euler_yxz(log["ref_attitude"])
        for i in range(3):
            axes[0, i].plot(log["t"], ep[:, i], lw=0.8, label=label)
            axes[1, i].plot(log["t"], eo[:, [1, 0, 2][i]], lw=0.8, label=label)
    for i, name in enumerate("xyz"):
        axes[0, i].set_title(f"$e_{name}$ [m]")
        axes[1, i].set_title(f"$e_{{\\xi_{name}}}$ [rad]")
        axes[1, i].set_xlabel("t [s]")
    axes[0, 0].legend()
    fig.suptitle("Fig. 5: position and orientation errors (Euler error wraps at t = 30 s)")
    return fig


def fig_delta_u(logs: dict):
    n = next(iter(logs.values()))["u_act"].shape[1]
    fig, axes = plt.subplots(n // 2, 2, figsize=(10, 9), sharex=True)
    for label, log in logs.items():
        du = np.diff(log["u_act"], axis=0)
        for i in range(n):
            axes.flat[i].plot(log["t"][1:], du[:, i], lw=0.6, label=label)
    for i in range(n):
        axes.flat[i].set_title(f"motor {i + 1}: $\\Delta u_{{act}}$ [N]", fontsize=9)
    axes.flat[0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Fig. 6: per-motor input increments")
    return fig


def figures(logs: dict) -> dict:
    """The paper's figures from the two runs' logs ({"mbno": log, "cilqr": log}), by file name."""
    return {
        "fig2_reference": fig_reference(logs["mbno"]),
        "fig3_u_act_mbno": fig_u_act(logs["mbno"], "Fig. 3: $u_{act}$ under MBNO"),
        "fig4_u_act_cilqr": fig_u_act(logs["cilqr"], "Fig. 4: $u_{act}$ under CiLQR"),
        "fig5_errors": fig_errors({"CiLQR": logs["cilqr"], "MBNO": logs["mbno"]}),
        "fig6_delta_u": fig_delta_u({"MBNO": logs["mbno"], "CiLQR": logs["cilqr"]}),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/paper")
    ap.add_argument("--duration", type=float, default=None, help="seconds to simulate (default: all 60)")
    ap.add_argument("--latency", choices=LATENCY_MODES, default="handoff")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        print("error: --duration must be > 0", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"error: cannot create {out}: {exc.strerror}", file=sys.stderr)
        return 2
    planner = PlannerSettings(latency=args.latency)
    results, logs = {}, {}
    for allocator in ("mbno", "cilqr"):
        r = run_scenario("paper", allocator, duration=args.duration, progress=not args.quiet, planner=planner)
        write_outputs(r, out / allocator)
        results[allocator], logs[allocator] = r.metrics, r.log
    (out / "results.json").write_text(json.dumps({
        "ours": results, "paper": PAPER, "scenario": get_scenario("paper").description,
        "duration_s": args.duration or 60.0, "latency": args.latency,
        "planner": {"horizon": planner.horizon, "control_horizon": planner.control_horizon,
                    "max_iterations": planner.max_iterations, "warm_start": planner.warm_start,
                    "smoothing_N": planner.model.smoothing, "wrench_weight": planner.model.wrench_weight,
                    "increment_weights": "identity"},
    }, indent=2))
    table = make_table(results)
    (out / "table.md").write_text("# Table I, reproduced\n\n" + table)
    for name, fig in figures(logs).items():
        save_figure(fig, out, name)
    print(table)
    print(f"wrote {out}/table.md, results.json and figures fig2..fig6 (.png, .pdf)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
