# The robot's Zenoh router in the split deployment (docs/deployment.md):
#   mfrpinp router --config config/zenoh/robot-router.yaml --connect tls/WORKSTATION:7448
# Local services (sensors, inference) dial tcp/127.0.0.1:7447 with their own user and password;
# the router dials the workstation's router over mutual TLS as "robot" (certificate CN and
# user). Paths are relative to the working directory (the repository root); scripts/gen-certs
# writes certs/.
zenoh:
  listen: ["tcp/127.0.0.1:7447"]
  tls_root_ca: certs/ca.crt
  tls_cert: certs/robot.crt
  tls_key: certs/robot.key
  user: robot
  password_file: certs/robot.password
  users_file: certs/robot-users.txt
  access_control_file: config/zenoh/robot-acl.json5
  # A cut link is noticed within the lease and re-dialled at most this often once it is back.
  lease_ms: 3000
  reconnect_max_ms: 1000
