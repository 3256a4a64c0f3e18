# Split deployment, robot side: a router, the simulated robot (sensors) and inference.
# The robot's router dials the workstation's router over mutual TLS (config/zenoh/
# robot-router.yaml, access control in config/zenoh/robot-acl.json5); each service logs in with
# its own user and password. Services extend compose.yaml, so their commands are exactly those
# of `mfrpinp up` (tests/test_compose.py checks both files). Certificates and passwords:
# scripts/gen-certs (see docs/deployment.md; copy the same certs/ folder to both hosts).
#
#   MFRPINP_WORKSTATION=192.168.1.20 docker compose -p mfrpinp-robot -f compose.robot.yaml up --build
#
# (No top-level `name:`: docker-compose v1 refuses it; -p names the project.)
#
# The router's port is not published: nothing outside this compose network reaches the robot's
# bus except through the workstation link.
#
# The robot's image has no torch (EXTRAS=ros, see the Dockerfile): inference serves the model
# through the numpy forward built from the weights message.

services:
  router:
    build: {context: ., args: {EXTRAS: ros}}
    image: mfrpinp-robot:0.1.0
    init: true
    restart: unless-stopped
    command: ["router", "--config", "config/zenoh/robot-router.yaml",
              "--listen", "tcp/0.0.0.0:7447",
              "--connect", "tls/${MFRPINP_WORKSTATION:?set MFRPINP_WORKSTATION to the workstation's address}:7448"]
    # A dial to the workstation started while the link is down waits on the kernel's SYN
    # retransmissions, which back off exponentially (after 4 linear ones on Linux >= 6.5): with
    # the default 6 retries the link that returned was used up to ~4 s late (the next SYN); with 1
    # a dial gives up within 3 s and Zenoh dials afresh (at most zenoh.reconnect_max_ms later).
    sysctls:
      net.ipv4.tcp_syn_retries: 1
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 15s
      timeout: 5s
      retries: 3

  sensors:
    extends: {file: compose.yaml, service: sensors}
    build: {context: ., args: {EXTRAS: ros}}
    image: mfrpinp-robot:0.1.0
    depends_on: [router]
    environment:
      MFRPINP__ZENOH__USER: sensors
      MFRPINP__ZENOH__PASSWORD_FILE: /app/certs/sensors.password
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro

  inference:
    extends: {file: compose.yaml, service: inference}
    build: {context: ., args: {EXTRAS: ros}}
    image: mfrpinp-robot:0.1.0
    depends_on: [router]
    environment:
      MFRPINP__ZENOH__USER: inference
      MFRPINP__ZENOH__PASSWORD_FILE: /app/certs/inference.password
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro
      - ./keys/model.pub:/app/keys/model.pub:ro
