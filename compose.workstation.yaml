# Split deployment, workstation side: a router, groundtruth, trainer and calibrator.
# The router listens for the robot's router on 7448/tcp (mutual TLS + user/password,
# config/zenoh/workstation-router.yaml; access control in config/zenoh/workstation-acl.json5:
# only the trainer may publish model/weights, only the calibrator model/quantile). Services
# extend compose.yaml, so their commands are exactly those of `mfrpinp up`
# (tests/test_compose.py checks it). Certificates and passwords: scripts/gen-certs with the
# workstation's address in --workstation-san (docs/deployment.md).
#
#   docker compose -p mfrpinp-workstation -f compose.workstation.yaml up --build

services:
  router:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["router", "--config", "config/zenoh/workstation-router.yaml",
              "--listen", "tcp/0.0.0.0:7447", "--listen", "tls/0.0.0.0:7448"]
    ports:
      # the robot link (TLS); 7447 stays inside this compose network. MFRPINP_LINK_PUBLISH:
      # where on the host, e.g. 192.168.1.20:7448 for one interface (default: all, port 7448).
      - "${MFRPINP_LINK_PUBLISH:-7448}:7448/tcp"
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 15s
      timeout: 5s
      retries: 3

  groundtruth:
    extends: {file: compose.yaml, service: groundtruth}
    depends_on: [router]
    environment:
      MFRPINP__ZENOH__USER: groundtruth
      MFRPINP__ZENOH__PASSWORD_FILE: /app/certs/groundtruth.password
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro

  trainer:
    extends: {file: compose.yaml, service: trainer}
    depends_on: [router]
    environment:
      MFRPINP__ZENOH__USER: trainer
      MFRPINP__ZENOH__PASSWORD_FILE: /app/certs/trainer.password
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro
      - ./keys:/app/keys:ro
      - trainer-state:/data  # checkpoints and the replay buffer survive restarts

  calibrator:
    extends: {file: compose.yaml, service: calibrator}
    depends_on: [router]
    environment:
      MFRPINP__ZENOH__USER: calibrator
      MFRPINP__ZENOH__PASSWORD_FILE: /app/certs/calibrator.password
    volumes:
      - ./config:/app/config:ro
      - ./certs:/app/certs:ro
      - ./keys:/app/keys:ro

volumes:
  trainer-state:
