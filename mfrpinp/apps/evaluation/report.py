"""report.md of ``eval``: the paper's three tables for our run, and more (the PNGs:
:mod:`mfrpinp.apps.evaluation.plots`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

# The paper's figures (its Tables II-IV), for the side-by-side rows.
PAPER = {
    "lowest_rmse": {"mfrpinp": 0.154, "dkf": 0.958},
    "lowest_nll": {"mfrpinp_sc": -1.274, "mfrpinp": -0.201, "dkf": -0.192},
    "trajectory_rmse": {"mfrpinp": 1.164, "dkf": 2.015},
}
LABELS = {
    "mfrpinp": "MFR-PINP",
    "mfrpinp_sc": "MFR-PINP+SC",
    "mfrpinp_aci": "MFR-PINP+ACI",
    "dkf": "DKF",
    "ukf_lf": "LF-only UKF",
    "g1": "g1",
    "g2": "g2",
    "filter_g2": "filter around g2",
}
STATES = ("x", "y", "θ", "ẋ", "ẏ", "θ̇")


def _f(v: Any, fmt: str = ".4g") -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return format(float(v), fmt)


def _row(cells: list[str]) -> str:
    """One markdown table row of ``cells``."""
    return "| " + " | ".join(cells) + " |"


def _table_head(columns: list[str]) -> list[str]:
    """A markdown table's header row and its separator, one ``---`` per column (the tables whose
    columns are built per state or per horizon: the count follows the columns)."""
    return [_row(columns), "|" + "---|" * len(columns)]


def _table_section(title: str, text: str, columns: list[str]) -> list[str]:
    """The opening of a report section that is one table: its heading, the paragraph that says
    how to read the table, and the table's head (the caller appends the rows)."""
    return ["", f"## {title}", "", text, "", *_table_head(columns)]


def headline(r: dict[str, Any]) -> str:
    """The three paper tables for this run (markdown)."""
    m = r["models"]
    lines = [
        "**Table II (paper) — lowest held-out one-step RMSE reached during training**",
        "",
        "| | MFR-PINP | DKF |",
        "|---|---|---|",
        f"| paper | {PAPER['lowest_rmse']['mfrpinp']} | {PAPER['lowest_rmse']['dkf']} |",
        f"| this run | {_f(m['mfrpinp']['lowest_train_rmse'])} | "
        f"{_f(m['dkf']['lowest_train_rmse'])} |",
        "",
        "**Table III (paper) — lowest held-out NLL reached during training**",
        "",
        "| | SC calibrated | Uncalibrated | DKF |",
        "|---|---|---|---|",
        f"| paper | {PAPER['lowest_nll']['mfrpinp_sc']} | {PAPER['lowest_nll']['mfrpinp']} | "
        f"{PAPER['lowest_nll']['dkf']} |",
        f"| this run | {_f(m['mfrpinp_sc']['lowest_train_nll'])} | "
        f"{_f(m['mfrpinp']['lowest_train_nll'])} | {_f(m['dkf']['lowest_train_nll'])} |",
        "",
        "**Table IV (paper) — RMSE on the test trajectory (six states; position RMSE [m] in "
        "brackets)**",
        "",
        "| | MFR-PINP | DKF | LF-only UKF | g2 |",
        "|---|---|---|---|---|",
        f"| paper | {PAPER['trajectory_rmse']['mfrpinp']} | {PAPER['trajectory_rmse']['dkf']} "
        "| – | – |",
        "| this run | "
        + " | ".join(
            f"{_f(m[k].get('trajectory_rmse_state'))} ({_f(m[k].get('trajectory_rmse_position'))})"
            for k in ("mfrpinp", "dkf", "ukf_lf", "g2")
        )
        + " |",
    ]
    return "\n".join(lines)


def _change_sentence(r: dict[str, Any]) -> str:
    m = r["models"]
    a, b = m["mfrpinp"]["lowest_train_rmse"], m["dkf"]["lowest_train_rmse"]
    t_m, t_d = m["mfrpinp"].get("trajectory_rmse_state"), m["dkf"].get("trajectory_rmse_state")
    n = (m["mfrpinp_sc"]["lowest_train_nll"], m["mfrpinp"]["lowest_train_nll"])
    nd = m["dkf"]["lowest_train_nll"]
    order = "holds" if n[0] < n[1] < nd else "does not hold"
    parts = [
        f"Against the paper: MFR-PINP's lowest one-step RMSE is {a / b:.2f}x the DKF's here "
        f"(paper {PAPER['lowest_rmse']['mfrpinp'] / PAPER['lowest_rmse']['dkf']:.2f}x)",
    ]
    if t_m is not None and t_d:
        parts.append(
            f"its trajectory RMSE {t_m / t_d:.2f}x the DKF's (paper "
            f"{PAPER['trajectory_rmse']['mfrpinp'] / PAPER['trajectory_rmse']['dkf']:.2f}x)"
        )
    parts.append(
        f"and the paper's ordering of the lowest NLLs (Table III) SC < uncalibrated < DKF {order}"
    )
    s = ", ".join(parts) + "."
    s += (
        " Our absolute numbers are not the paper's: different robot and data (a simulator or the "
        "Warthog log, not the paper's robot), one-step errors measured on held-out samples "
        f"against {r['labels']} labels, and {r['iterations']} iterations at batch "
        f"{r['batch_size']} instead of the paper's (unstated) budget."
    )
    return s


def write_markdown(out: Path, r: dict[str, Any]) -> Path:
    """report.md from the report dict ``r``: the paper's tables for this run, every comparator,
    one-step coverage, per-state errors, the denial band, the goals, identified parameters and
    notes. Returns its path."""
    L = _md_intro(r) + _md_coverage(r) + _md_per_state(r) + _md_band(r) + _md_closing(r)
    p = out / "report.md"
    p.write_text("\n".join(L))
    return p


def _md_intro(r: dict[str, Any]) -> list[str]:
    """The run's description, the paper's tables and the table of all comparators."""
    m = r["models"]
    L = [
        f"# Evaluation: {r['scenario']} (seed {r['seed']})",
        "",
        r["description"] + ".",
        f"Samples: {r['samples']['train']} train / {r['samples']['calib']} calibration / "
        f"{r['samples']['test']} test; {len(r['segments'])} test segments with "
        f"{', '.join(r['segments'][0]['withheld']) if r['segments'] else '–'} withheld; "
        f"trajectory reference: {r['reference']}; one-step labels: {r['labels']} "
        f"({r.get('label_operator', 'fused')}); "
        f"{r['iterations']} iterations at batch {r['batch_size']} for both learned models; "
        f'α = {r["alpha"]}. Run time {r["seconds"]:.0f} s. "vs HF odometry": position RMSE '
        "against the un-denied fused states at the same steps — the error the denial adds, "
        "without the HF odometry's own drift against the world that every estimator fed by it "
        "carries into the denial.",
        "",
        "## The paper's tables, for this run",
        "",
        headline(r),
        "",
        _change_sentence(r),
        "",
        "## All comparators",
        "",
        "| model | one-step RMSE | one-step NLL | traj. RMSE pos [m] | vs HF odometry [m] | "
        "traj. RMSE 6-state | joint coverage | step p50 / p99 [ms] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k, lab in LABELS.items():
        if k not in m:
            continue
        v = m[k]
        lat = v.get("step_latency_ms") or {}
        L.append(
            f"| {lab} | {_f(v.get('rmse_one_step'))} | {_f(v.get('nll_one_step'))} | "
            f"{_f(v.get('trajectory_rmse_position'))} | "
            f"{_f(v.get('trajectory_rmse_position_vs_hf'))} | "
            f"{_f(v.get('trajectory_rmse_state'))} | "
            f"{_f(v.get('coverage_joint'), '.3f')} | {_f(lat.get('p50'), '.3f')} / "
            f"{_f(lat.get('p99'), '.3f')} |"
        )
    unobs = m["mfrpinp"].get("rmse_one_step_unobserved")
    if unobs is not None:
        g2 = m["g2"]["rmse_one_step"]
        L += [
            "",
            f"MFR-PINP's one-step RMSE with the persistence term left out, as the step is "
            f"served inside a recursion (no observed residual): {_f(unobs)}"
            + (f" ({unobs / g2:.2f}x g2's {_f(g2)})." if g2 else "."),
        ]
    return L


def _md_coverage(r: dict[str, Any]) -> list[str]:
    """One-step coverage and interval width of the learned models on the test part."""
    m = r["models"]
    L = _table_section(
        "Coverage and interval width (one-step, test part)",
        "Intervals: MFR-PINP and DKF Gaussian boxes (Šidák z per state for a joint 1−α); "
        "SC: μ ± q̂σ with q̂ from the calibration part; ACI: μ ± q̂_t σ, q̂_t adapted online over "
        "the test stream (DtACI: ACI experts over step sizes 0.001-0.128). Rolling coverage "
        "over 200 steps.",
        [
            "model",
            "joint",
            "min rolling",
            *(f"cov {s}" for s in STATES),
            *(f"width {s}" for s in STATES),
        ],
    )
    for k in ("mfrpinp", "mfrpinp_sc", "mfrpinp_aci", "dkf"):
        v = m[k]
        L.append(
            _row(
                [
                    LABELS[k],
                    _f(v["coverage_joint"], ".3f"),
                    _f(v.get("rolling_coverage_min"), ".3f"),
                    *(_f(c, ".3f") for c in v["coverage_per_state"]),
                    *(_f(c, ".3g") for c in v["mean_interval_width"]),
                ]
            )
        )
    return L


def _md_per_state(r: dict[str, Any]) -> list[str]:
    """One-step and trajectory RMSE per state of every comparator."""
    m = r["models"]
    L = _table_section(
        "Per-state errors",
        "One-step RMSE per state (test samples) and trajectory RMSE per state (test segments).",
        ["model", *(f"1-step {s}" for s in STATES), *(f"traj {s}" for s in STATES)],
    )
    for k, lab in LABELS.items():
        if k == "mfrpinp_sc" or k == "mfrpinp_aci" or k not in m:
            continue
        v = m[k]
        one = v.get("rmse_one_step_per_state") or [None] * 6
        tr = v.get("trajectory_rmse_per_state") or [None] * 6
        L.append(_row([lab, *(_f(c, ".3g") for c in one), *(_f(c, ".3g") for c in tr)]))
    return L


def _md_band(r: dict[str, Any]) -> list[str]:
    """Coverage of the published band through the test denials, by horizon."""
    m = r["models"]
    ref = {
        "truth": "the simulator's true states; the band adds the HF odometry's drift "
        "(drift_std, from the configured drift rates and the distance travelled), which the "
        "truth does not share",
        "icp": "the log's raw ICP poses for x, y, θ (scored at the wheel steps nearest each "
        "ICP stamp), the full-sensor UKF for the velocities",
        "vo": "the log's raw VO poses for x, y, θ (scored at the wheel steps nearest each VO "
        "stamp), the full-sensor UKF for the velocities",
    }.get(
        r["reference"],
        "the full-sensor UKF (encoders, IMU, ICP) — it fuses the same wheels and gyro",
    )
    L = _table_section(
        "The published band through an HF denial (trajectory segments)",
        f"Each segment is an HF denial run by the shipped estimator; reference: {ref}. The band "
        "is μ ± mult·σ of the filter's propagated covariance: q̂ per horizon bin (MFR-PINP+SC, "
        "split conformal over denials in the calibration part against the fused states, one "
        "q̂ per bin of time since the last HF state, listed bin by bin) or the Gaussian Šidák "
        "z (the others). Coverage: share of steps whose reference lies inside the box on all "
        "six states (joint) or on x and y; by horizon: steps whose time into the denial lies "
        "in (previous, h] seconds.",
        [
            "model",
            "mult",
            "joint",
            "position",
            *(f"≤{h} s" for h in ("1", "5", "10", "30", "60")),
            "selected iteration",
        ],
    )
    for k in ("mfrpinp", "mfrpinp_sc", "dkf", "filter_g2"):
        v = m.get(k, {})
        if "trajectory_coverage_joint" not in v:
            continue
        by = v.get("coverage_by_horizon_s", {})
        qh = v.get("q_hat_by_horizon") if k == "mfrpinp_sc" else None
        mult = "/".join(_f(q, ".2g") for q in qh.values()) if qh else "z"
        L.append(
            _row(
                [
                    LABELS.get(k, k),
                    mult,
                    _f(v["trajectory_coverage_joint"], ".3f"),
                    _f(v["trajectory_coverage_position"], ".3f"),
                    *(_f(by.get(h), ".3f") for h in ("1", "5", "10", "30", "60")),
                    _f(v.get("selected_iteration")),
                ]
            )
        )
    return L


def _md_closing(r: dict[str, Any]) -> list[str]:
    """The goals, the identified robot parameters, the notes and the list of plots."""
    L = ["", "## Goals (issue #13)", "", "| goal | value | met |", "|---|---|---|"]
    for g in r["goals"]:
        L.append(f"| {g['goal']} | {_f(g['value'], '.3g')} | {_f(g['met'])} |")
    if r.get("identified"):
        idf = r["identified"]
        L += [
            "",
            "## Identified robot parameters (training part)",
            "",
            "| parameter | value | 1-σ |",
            "|---|---|---|",
        ]
        for k, v in idf["params"].items():
            L.append(f"| {k} | {v:.5g} | {idf['std'][k]:.2g} |")
    if r["notes"]:
        L += ["", "## Notes", ""] + [f"- {n}" for n in r["notes"]]
    L += [
        "",
        "Plots: `convergence_rmse.png`, `convergence_nll.png`, `trajectory.png`, "
        "`rolling_coverage.png`; TUM files of every trajectory in `tum/`.",
        "",
    ]
    return L


def seed_summary(reports: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and spread (population std) over seeds of the headline ratios of one scenario:
    trajectory position RMSE of MFR-PINP+SC over the LF-only UKF, over min(LF-only UKF, g2),
    over the DKF; one-step RMSE over g2; the SC band's joint trajectory coverage and q̂."""

    def get(r: dict[str, Any], name: str) -> float | None:
        m = r["models"]
        tp = {k: m[k].get("trajectory_rmse_position") for k in m}
        one = {k: m[k].get("rmse_one_step") for k in m}

        def ratio(a: float | None, b: float | None) -> float | None:
            return None if a is None or not b else a / b

        best = min((v for v in (tp.get("ukf_lf"), tp.get("g2")) if v is not None), default=None)
        return {
            "trajectory_position_vs_ukf_lf": ratio(tp.get("mfrpinp_sc"), tp.get("ukf_lf")),
            "trajectory_position_vs_best_lf": ratio(tp.get("mfrpinp_sc"), best),
            "trajectory_position_vs_dkf": ratio(tp.get("mfrpinp_sc"), tp.get("dkf")),
            "one_step_rmse_vs_g2": ratio(one.get("mfrpinp"), one.get("g2")),
            "trajectory_coverage_joint": m["mfrpinp_sc"].get("trajectory_coverage_joint"),
            "q_hat": m["mfrpinp_sc"].get("q_hat"),
        }[name]

    names = (
        "trajectory_position_vs_ukf_lf", "trajectory_position_vs_best_lf",
        "trajectory_position_vs_dkf", "one_step_rmse_vs_g2", "trajectory_coverage_joint", "q_hat",
    )  # fmt: skip
    out: dict[str, Any] = {"scenario": reports[0]["scenario"], "ratios": {}}
    for n in names:
        vals = [v for v in (get(r, n) for r in reports) if v is not None]
        out["ratios"][n] = {
            "mean": float(np.mean(vals)) if vals else None,
            "std": float(np.std(vals)) if vals else None,
            "values": vals,
            "seeds": [r["seed"] for r in reports],
        }
    return out
