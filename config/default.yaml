# The built-in defaults, spelled out (the paper's robot and rates). Copy and edit; pass with
# --config FILE or MFRPINP_CONFIG=FILE. Every field is validated at start.
robot_id: sim0
key_prefix: mfrpinp
robot: {m: 10.7, r_w: 0.034, L: 0.288, I_z: 4.35, C_t: 15.0, C_alpha: 11.5}
rates: {wheels_hz: 50.0, imu_hz: 50.0, icp_hz: 10.0, vo_hz: 5.0, health_hz: 1.0}
zenoh:
  mode: client
  connect: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
# Signed weights and quantiles (docs/deployment.md). `mfrpinp up` makes and passes a key pair
# per run; elsewhere `mfrpinp keys --out keys` and set signing_key (trainer, calibrator) and
# trusted_keys (inference).
security:
  require_signatures: true
# The live view (`mfrpinp foxglove`, `up --foxglove`): in Foxglove, Open connection -> Foxglove
# WebSocket -> this URL. Loopback: whoever reaches it sees every estimate.
foxglove: {url: "ws://127.0.0.1:8765"}
