# The whole system on one Docker host: a Zenoh router and the five services, each in client mode
# with an explicit connect endpoint (bridge networks drop multicast). Each service runs exactly the
# `mfrpinp service NAME` command that `mfrpinp up` runs locally (tests/test_compose.py checks it,
# and checks the file against the Compose Specification).
#
#   mfrpinp keys --out keys [--owner 1000]   # once: the pair that signs weights and quantiles
#   docker compose up --build
#
# The router is `mfrpinp router` from the same image (Zenoh's router in this process; no second
# image to fetch). Its 7447/tcp is published on the host's loopback only (MFRPINP_PORT picks
# another host port), so tools on this host (`mfrpinp topics`) see everything and nothing else on
# the network does. Opening it to the
# network is a deliberate override (docs/deployment.md, "Laptop"): anyone who reaches it can
# then read every key and publish sensor data; weights and quantiles stay signed.
# No depends_on: each service keeps dialling until its router answers (mfrpinp/bus/session.py),
# and docker-compose v1 cannot extend a service that has one (compose.robot.yaml and
# compose.workstation.yaml extend these; they add depends_on themselves).
# The private key (keys/model.key) is mounted into the trainer and calibrator only; inference
# gets the public key.

services:
  router:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:${MFRPINP_PORT:-7447}:7447/tcp"
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2)"]
      interval: 15s
      timeout: 5s
      retries: 3

  groundtruth:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["service", "groundtruth"]
    environment:
      MFRPINP_CONFIG: /app/config/default.yaml
      MFRPINP__ZENOH__MODE: client
      MFRPINP__ZENOH__CONNECT: '["tcp/router:7447"]'
    volumes:
      - ./config:/app/config:ro
    healthcheck:
      test: ["CMD", "mfrpinp", "health", "groundtruth", "--timeout", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  trainer:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["service", "trainer", "--state-dir", "/data/trainer"]
    # The robot's path first on a shared machine: each container is its own cgroup, so the
    # trainer's niceness (trainer.nice, applied inside) ranks it only against itself; the CPU
    # weight ranks it against the other containers (default 1024: a quarter of their share
    # when the CPUs are contended, all of it when they are idle).
    cpu_shares: 256
    environment:
      MFRPINP_CONFIG: /app/config/default.yaml
      MFRPINP__ZENOH__MODE: client
      MFRPINP__ZENOH__CONNECT: '["tcp/router:7447"]'
      MFRPINP__SECURITY__SIGNING_KEY: /app/keys/model.key
    volumes:
      - ./config:/app/config:ro
      - ./keys:/app/keys:ro
      - trainer-state:/data
    stop_grace_period: 30s  # the trainer writes its checkpoint on SIGTERM
    healthcheck:
      test: ["CMD", "mfrpinp", "health", "trainer", "--timeout", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  calibrator:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["service", "calibrator"]
    # Workstation work, like the trainer: its own denials (the estimator over 30 s of data,
    # every 30 s) must not take the robot path's CPU when the machine is contended.
    cpu_shares: 256
    environment:
      MFRPINP_CONFIG: /app/config/default.yaml
      MFRPINP__ZENOH__MODE: client
      MFRPINP__ZENOH__CONNECT: '["tcp/router:7447"]'
      MFRPINP__SECURITY__SIGNING_KEY: /app/keys/model.key
      # It runs the trainer's model over denials of its own: it verifies weights as inference does.
      MFRPINP__SECURITY__TRUSTED_KEYS: '["/app/keys/model.pub"]'
    volumes:
      - ./config:/app/config:ro
      - ./keys:/app/keys:ro
    healthcheck:
      test: ["CMD", "mfrpinp", "health", "calibrator", "--timeout", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  inference:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["service", "inference"]
    environment:
      MFRPINP_CONFIG: /app/config/default.yaml
      MFRPINP__ZENOH__MODE: client
      MFRPINP__ZENOH__CONNECT: '["tcp/router:7447"]'
      MFRPINP__SECURITY__TRUSTED_KEYS: '["/app/keys/model.pub"]'
    volumes:
      - ./config:/app/config:ro
      - ./keys/model.pub:/app/keys/model.pub:ro
    healthcheck:
      test: ["CMD", "mfrpinp", "health", "inference", "--timeout", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  sensors:
    build: .
    image: mfrpinp:0.1.0
    init: true
    restart: unless-stopped
    command: ["service", "sensors", "--source", "sim", "--speed", "1", "--duration", "600"]
    # Seen once in CI (split project, loaded 2-core machine): SIGKILLed (137) after the default
    # 10 s before it had closed its session; a clean stop must not be cut short.
    stop_grace_period: 30s
    environment:
      MFRPINP_CONFIG: /app/config/default.yaml
      MFRPINP__ZENOH__MODE: client
      MFRPINP__ZENOH__CONNECT: '["tcp/router:7447"]'
    volumes:
      - ./config:/app/config:ro
    healthcheck:
      test: ["CMD", "mfrpinp", "health", "sensors", "--timeout", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

  # The live view in Foxglove (`mfrpinp foxglove`), in its own small image (no torch). Opt in:
  #   docker compose --profile viz up --build
  # then in Foxglove: Open connection -> Foxglove WebSocket -> ws://127.0.0.1:8765 (the host
  # port is MFRPINP_FOXGLOVE_PORT, default 8765). Published on the host's loopback only, like
  # the router: whoever reaches it sees every estimate.
  foxglove:
    build: {context: ., args: {EXTRAS: viz}}
    image: mfrpinp-viz:0.1.0
    profiles: [viz]
    init: true
    restart: unless-stopped
    command: ["foxglove"]
    environment:
      MFRPINP_CONFIG: /app/config/default.yaml
      MFRPINP__ZENOH__MODE: client
      MFRPINP__ZENOH__CONNECT: '["tcp/router:7447"]'
      MFRPINP__SECURITY__TRUSTED_KEYS: '["/app/keys/model.pub"]'
      MFRPINP__FOXGLOVE__URL: ws://0.0.0.0:8765
    volumes:
      - ./config:/app/config:ro
      - ./keys/model.pub:/app/keys/model.pub:ro
    ports:
      - "127.0.0.1:${MFRPINP_FOXGLOVE_PORT:-8765}:8765/tcp"
    healthcheck:
      test: ["CMD", "mfrpinp", "health", "foxglove", "--timeout", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 30s

volumes:
  trainer-state:
