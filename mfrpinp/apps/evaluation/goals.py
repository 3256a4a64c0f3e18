"""The goals of issue #13 that a scenario's report can measure (report.json ``goals``)."""

from __future__ import annotations

from typing import Any


def goals(r: dict[str, Any]) -> list[dict[str, Any]]:
    """The goals of issue #13 that this scenario can measure, each with its value and met."""
    m = r["models"]
    out: list[dict[str, Any]] = []

    def ratio(a: float | None, b: float | None) -> float | None:
        return None if a is None or b is None or b == 0 else a / b

    def add(goal: str, value: float | None, met: bool | None) -> None:
        out.append({"goal": goal, "value": value, "met": met})

    tp = {k: m[k].get("trajectory_rmse_position") for k in m}
    sc = m["mfrpinp_sc"]
    best = None
    # A real log (scored against its own ICP/VO poses): its robot parameters are identified,
    # so the physics model g2 is a baseline as well.
    real = r["reference"] in ("icp", "vo")
    if real:
        best = min((tp[k] for k in ("g2", "ukf_lf") if tp.get(k) is not None), default=None)
        q = ratio(tp["mfrpinp_sc"], best)
        add(
            "trajectory position RMSE <= 0.8x min(LF-only UKF, g2)",
            q,
            None if q is None else q <= 0.8,
        )
    else:
        q = ratio(tp["mfrpinp_sc"], tp["ukf_lf"])
        add("trajectory position RMSE <= 0.8x LF-only UKF", q, None if q is None else q <= 0.8)
    # As deployed: the physics filter where the gate (calibration denials) refuses the model.
    dep = sc.get("deployment", {}).get("served", "learned")
    tp_dep = tp["mfrpinp_sc"] if dep == "learned" else tp.get("filter_g2")
    base = best if real else tp["ukf_lf"]
    q = ratio(tp_dep, base)
    add(
        f"as deployed ({dep}): trajectory position RMSE <= 0.8x "
        + ("min(LF-only UKF, g2)" if real else "LF-only UKF"),
        q,
        None if q is None else q <= 0.8,
    )
    q = ratio(tp["mfrpinp_sc"], tp["dkf"])
    add("trajectory position RMSE <= 0.6x DKF", q, None if q is None else q <= 0.6)
    q = ratio(m["mfrpinp"]["rmse_one_step"], m["g2"]["rmse_one_step"])
    add("one-step RMSE <= 0.7x g2", q, None if q is None else q <= 0.7)
    if r["reference"] == "truth":
        c = sc.get("trajectory_coverage_joint")
        by = sc.get("coverage_by_horizon_s", {})
        ok = c is not None and 0.85 <= c <= 0.95 and all(0.85 <= v <= 0.95 for v in by.values())
        add("trajectory joint coverage of the truth in [0.85, 0.95], every horizon", c, ok)
    qh = sc.get("q_hat")
    add("q-hat of the SC model in [0.5, 3]", qh, None if qh is None else 0.5 <= qh <= 3)
    p99 = m["mfrpinp"]["step_latency_ms"]["p99"]
    add("estimator p99 <= 2 ms per step", p99, None if p99 is None else p99 <= 2.0)
    return out
