"""The live view's Foxglove side, one place for the server and the layout: its topics
(:func:`topic_names`), the JSON schemas of its JSON channels, and a Foxglove layout over them
(:func:`layout_json`; docs/foxglove-layout.json is the default config's). The server is
:mod:`mfrpinp.apps.liveview.server`.
"""

from __future__ import annotations

import json
from typing import Any

from mfrpinp.config import Config

SUBPROTOCOL = "foxglove.sdk.v1"

ESTIMATE_STATS_SCHEMA: dict[str, Any] = {
    "title": "mfrpinp.EstimateStats",
    "type": "object",
    "properties": {
        "target_stamp_ns": {"type": "integer", "description": "stamp the estimate is for [ns]"},
        "weights_version": {"type": "integer", "description": "model weights in use (0: none)"},
        "quantile_version": {"type": "integer", "description": "quantile in use (0: none)"},
        "q_hat": {"type": "number", "description": "conformal multiplier applied"},
        "learned": {"type": "integer", "description": "1: learned model, 0: physics fallback"},
        "latency_ms": {"type": "number", "description": "compute latency [ms]"},
        "hf_age_s": {"type": ["number", "null"], "description": "since the last HF state [s]"},
        "band_x_m": {"type": "number", "description": "calibrated band half-width, x [m]"},
        "band_y_m": {"type": "number", "description": "calibrated band half-width, y [m]"},
        "band_theta_rad": {"type": "number", "description": "calibrated band, θ [rad]"},
    },
}
CALIBRATION_SCHEMA: dict[str, Any] = {
    "title": "mfrpinp.Calibration",
    "type": "object",
    "properties": {
        "version": {"type": "integer"},
        "q_hat": {"type": "number", "description": "multiplier on std_raw"},
        "coverage": {"type": ["number", "null"], "description": "empirical joint coverage"},
        "target_coverage": {"type": "number", "description": "1 - alpha"},
        "n": {"type": "integer", "description": "calibration samples"},
        "mode": {"type": "string"},
    },
}
VIEW_STATS_SCHEMA: dict[str, Any] = {
    "title": "mfrpinp.ViewStats",
    "type": "object",
    "properties": {
        "received": {"type": "integer", "description": "valid messages received"},
        "rejected": {"type": "integer", "description": "payloads refused by the schemas"},
        "nonfinite_dropped": {"type": "integer", "description": "derived non-finite, not sent"},
        "quantiles_refused": {"type": "integer", "description": "not signed by a trusted key"},
    },
}


def topic_names(robot_id: str) -> dict[str, str]:
    """The view's Foxglove topics by role (one place: the server and the layout use it)."""
    root = f"/{robot_id}"
    return {
        "estimate_pose": f"{root}/estimate/pose",
        "groundtruth_pose": f"{root}/groundtruth/pose",
        "truth_pose": f"{root}/truth/pose",
        "scene": f"{root}/scene",
        "estimate_stats": f"{root}/estimate/stats",
        "calibration": f"{root}/calibration",
        "view_stats": f"{root}/foxglove/stats",
    }


def layout_json(cfg: Config) -> str:
    """A Foxglove layout (JSON, ``foxglove.layouts``) for this config's topics: the 3-D panel
    (poses with their covariance, the scene, following ``ros.frame_id``), plots of q-hat and
    coverage, of the weights and quantile versions and of the band, and the view's counters.
    docs/foxglove-layout.json is this for the default config (``mfrpinp foxglove --layout``)."""
    import foxglove.layouts as fl

    t = topic_names(cfg.robot_id)
    est, cal = t["estimate_stats"], t["calibration"]

    def pose(color: str) -> Any:
        return fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color=color, show_covariance=True, covariance_color=color
        )

    def plot(title: str, series: list[tuple[str, str]]) -> Any:
        return fl.PlotPanel(
            title=title,
            config=fl.PlotConfig(
                paths=[
                    fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime")
                    for v, label in series
                ],
                show_legend=True,
            ),
        )

    three_d = fl.ThreeDeePanel(
        title=f"{cfg.robot_id}: estimate, ground truth, truth",
        config=fl.ThreeDeeConfig(
            follow_tf=cfg.ros.frame_id,
            follow_mode="follow-none",
            topics={
                t["estimate_pose"]: pose("#1f77b4"),
                t["groundtruth_pose"]: pose("#2ca02c"),
                t["truth_pose"]: fl.BaseRendererPoseTopicSettings(
                    visible=True, type="arrow", color="#e6e6e6"
                ),
                t["scene"]: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
        ),
    )
    side = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(
                content=plot(
                    "calibration",
                    [
                        (f"{est}.q_hat", "q-hat (in use)"),
                        (f"{cal}.coverage", "coverage (calibrator)"),
                        (f"{cal}.target_coverage", "target coverage"),
                    ],
                )
            ),
            fl.SplitItem(
                content=plot(
                    "versions",
                    [
                        (f"{est}.weights_version", "weights version"),
                        (f"{est}.quantile_version", "quantile version"),
                        (f"{est}.learned", "learned (1) / physics (0)"),
                    ],
                )
            ),
            fl.SplitItem(
                content=plot(
                    "band [m]",
                    [(f"{est}.band_x_m", "band x"), (f"{est}.band_y_m", "band y")],
                )
            ),
            fl.SplitItem(
                proportion=0.6,
                content=fl.RawMessagesPanel(
                    title="live view counters",
                    config=fl.RawMessagesConfig(topic_path=t["view_stats"], expansion="all"),
                ),
            ),
        ],
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=3, content=three_d),
                fl.SplitItem(proportion=2, content=side),
            ],
        )
    )
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"
