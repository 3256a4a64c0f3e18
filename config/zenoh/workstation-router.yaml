# The workstation's Zenoh router in the split deployment (docs/deployment.md):
#   mfrpinp router --config config/zenoh/workstation-router.yaml
# Local services (groundtruth, trainer, calibrator) dial tcp/127.0.0.1:7447 with their own user
# and password; the robot's router dials tls/<this host>:7448 with a certificate signed by the
# demo CA (mutual TLS) and the "robot" user. Paths are relative to the working directory (the
# repository root); scripts/gen-certs writes certs/.
zenoh:
  listen: ["tcp/127.0.0.1:7447", "tls/0.0.0.0:7448"]
  tls_root_ca: certs/ca.crt
  tls_cert: certs/workstation.crt
  tls_key: certs/workstation.key
  users_file: certs/workstation-users.txt
  access_control_file: config/zenoh/workstation-acl.json5
  lease_ms: 3000
