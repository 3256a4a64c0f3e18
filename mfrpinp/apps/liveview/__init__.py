"""``mfrpinp foxglove``: the robot's keys, live, over the Foxglove WebSocket protocol.

Subscribes (through the project's :class:`~mfrpinp.bus.bus.Bus`, so every payload is decoded
and validated by the schemas, and a bad one is refused and counted) to the estimate, the
ground truth, the simulator's truth and the quantile, and serves them with ``foxglove-sdk``
(its WebSocket server; subprotocol ``foxglove.sdk.v1``, the current name of
``foxglove.websocket.v1``). Topics (:func:`~mfrpinp.apps.liveview.topics.topic_names`),
``R`` = ``/<robot_id>``:

- ``R/estimate/pose``: ``geometry_msgs/msg/PoseWithCovarianceStamped`` (cdr, ros2msg schema),
  from ``state/estimate``;
- ``R/groundtruth/pose``: the same type, from ``state/groundtruth`` (state and covariance);
- ``R/truth/pose``: ``foxglove.PoseInFrame`` (protobuf), from ``sim/truth`` (sim only);
- ``R/scene``: ``foxglove.SceneUpdate`` (protobuf), the three trajectories and the ellipse, at
  ``foxglove.scene_hz`` while a client subscribes;
- ``R/estimate/stats``: ``mfrpinp.EstimateStats`` (json), from ``state/estimate``;
- ``R/calibration``: ``mfrpinp.Calibration`` (json), from ``model/quantile``;
- ``R/foxglove/stats``: ``mfrpinp.ViewStats`` (json), this process's counters.

The estimate's covariance is the ROS bridge's (:func:`mfrpinp.ros.cdr.estimate_covariances`:
``q̂² · cov_raw`` plus the HF odometry's drift); the planar model fixes z, roll and pitch, so
their variance is written as 0 here (the 3-D panel would otherwise draw a kilometre-tall
ellipsoid). The scene holds the three 2-D trajectories (line strips; a point is added once the
robot moved ``foxglove.trajectory_step_m``) and the *calibrated position ellipse* around the
latest estimate: the published band on x and y (``std`` with the drift at the joint box's z,
:func:`mfrpinp.core.hf_drift.world_std`, what the dashboard scores against truth) drawn as the
ellipse of the model's x–y correlation whose bounding box is exactly that band. Quantiles are
shown only when signed by a trusted key (as the dashboard and inference require).

Nothing non-finite is sent: the schemas refuse NaN/Inf on the wire, and a derived value that
overflows (a covariance squared past float range) drops that message, counted as
``nonfinite_dropped``. The counters go out on ``R/foxglove/stats`` and in the health message.

Modules: :mod:`~mfrpinp.apps.liveview.server`, the view (its subscriptions, the scene,
:func:`~mfrpinp.apps.liveview.server.run_foxglove`), and :mod:`~mfrpinp.apps.liveview.topics`,
its topics, their JSON schemas and the Foxglove layout over them.
"""
