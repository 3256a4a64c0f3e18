"""compose.yaml: valid per the Compose Specification, and the same commands as `mfrpinp up`."""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from mfrpinp.apps.launcher import SERVICES, process_specs
from mfrpinp.config import load_config

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "compose.yaml"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_validates_against_the_compose_specification():
    from compose_spec import PyCompose  # a maintained, spec-complete validator (Rust)

    parsed = PyCompose_from(COMPOSE)
    assert set(parsed.service_names()) == {"router", *SERVICES, "foxglove"}
    with pytest.raises(ValueError):
        PyCompose.from_yaml("services:\n  a:\n    image: x\n    restart: sometimes\n")


def test_service_commands_are_exactly_what_up_runs(compose):
    specs = {s.name: list(s.args) for s in process_specs(1.0, 600.0, False, "", "/data/trainer")}
    for name in SERVICES:
        assert compose["services"][name]["command"] == specs[name], name


def test_every_service_is_a_client_of_the_router(compose, tmp_path):
    for name in SERVICES:
        svc = compose["services"][name]
        env = svc["environment"]
        assert env["MFRPINP__ZENOH__MODE"] == "client"
        assert env["MFRPINP__ZENOH__CONNECT"] == '["tcp/router:7447"]'
        assert svc["init"] is True and svc["restart"] == "unless-stopped"
        # docker-compose v1 cannot extend a service that has depends_on (the split files do).
        assert "depends_on" not in svc
        assert svc["healthcheck"]["test"][:4] == ["CMD", "mfrpinp", "health", name]
        assert "./config:/app/config:ro" in svc["volumes"]
        # The environment the container gets is a valid configuration.
        cfg_path = ROOT / env["MFRPINP_CONFIG"].removeprefix("/app/")
        cfg = load_config(env={**env, "MFRPINP_CONFIG": str(cfg_path)})
        assert cfg.zenoh.connect == ("tcp/router:7447",) and cfg.zenoh.mode == "client"
    assert "trainer-state:/data" in compose["services"]["trainer"]["volumes"]
    # Closed by default: the router is reachable from this host's loopback only (the host port
    # defaults to 7447; scripts/compose-test picks a free one).
    router = compose["services"]["router"]
    assert router["ports"] == ["127.0.0.1:${MFRPINP_PORT:-7447}:7447/tcp"]
    # The router is `mfrpinp router` from the project's image (no other image to fetch).
    assert router["image"] == "mfrpinp:0.1.0" and router["command"][0] == "router"
    assert "tcp/0.0.0.0:7447" in router["command"]


def test_model_keys_are_mounted_where_they_are_used(compose):
    """The private key goes to the signers only; inference gets the public key."""
    for name in SERVICES:
        svc = compose["services"][name]
        env, volumes = svc["environment"], set(svc["volumes"])
        cfg_path = ROOT / env["MFRPINP_CONFIG"].removeprefix("/app/")
        sec = load_config(env={**env, "MFRPINP_CONFIG": str(cfg_path)}).security
        assert sec.require_signatures is True
        if name in ("trainer", "calibrator"):
            assert sec.signing_key == "/app/keys/model.key" and "./keys:/app/keys:ro" in volumes
        else:
            assert sec.signing_key is None
            assert not any(v.startswith("./keys:") for v in volumes), name
        if name == "inference":
            assert sec.trusted_keys == ("/app/keys/model.pub",)
            assert "./keys/model.pub:/app/keys/model.pub:ro" in volumes


def test_foxglove_service_runs_the_live_view_of_up(compose):
    """The opt-in live view: `up --foxglove`'s command, on the host's loopback, trusting the
    public key like inference, in the image without torch."""
    import tomllib

    specs = {s.name: list(s.args) for s in process_specs(1.0, 600.0, False, "", "", True)}
    svc = compose["services"]["foxglove"]
    assert svc["command"] == specs["foxglove"]
    assert svc["profiles"] == ["viz"] and "depends_on" not in svc  # dials like the others
    assert svc["healthcheck"]["test"][:4] == ["CMD", "mfrpinp", "health", "foxglove"]
    env = svc["environment"]
    cfg = load_config(env={**env, "MFRPINP_CONFIG": str(ROOT / "config" / "default.yaml")})
    assert cfg.zenoh.connect == ("tcp/router:7447",) and cfg.zenoh.mode == "client"
    assert cfg.security.trusted_keys == ("/app/keys/model.pub",)
    assert cfg.security.signing_key is None
    assert "./keys/model.pub:/app/keys/model.pub:ro" in svc["volumes"]
    host, port = cfg.foxglove.host_port()
    # The host port is the user's to pick (the compose test runs it on a free one).
    assert host == "0.0.0.0"
    assert svc["ports"] == [f"127.0.0.1:${{MFRPINP_FOXGLOVE_PORT:-{port}}}:{port}/tcp"]
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = extras["optional-dependencies"]
    assert svc["build"]["args"]["EXTRAS"] == "viz"
    assert any(d.startswith("foxglove-sdk") for d in extras["viz"])
    assert not any(d.startswith("torch") for d in extras["viz"])


# -- the split deployment: compose.robot.yaml and compose.workstation.yaml ---------------------

SPLIT = {
    "robot": (ROOT / "compose.robot.yaml", ("sensors", "inference")),
    "workstation": (ROOT / "compose.workstation.yaml", ("groundtruth", "trainer", "calibrator")),
}


def _acl_usernames(path: Path) -> set[str]:
    """User names the access control file grants anything to (parsed by Zenoh's JSON5)."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("access_control", path.read_text())
    acl = json.loads(conf.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    return {u for s in acl["subjects"] for u in s.get("usernames") or []}


@pytest.mark.parametrize("side", sorted(SPLIT))
def test_split_compose_files_validate_and_extend_the_laptop_services(side, compose):
    path, services = SPLIT[side]
    parsed = PyCompose_from(path)
    assert set(parsed.service_names()) == {"router", *services}
    split = yaml.safe_load(path.read_text())
    for name in services:
        svc = split["services"][name]
        # One source of truth: the command (and healthcheck, restart, init) come from
        # compose.yaml, whose commands are checked against the launcher above.
        assert svc["extends"] == {"file": "compose.yaml", "service": name}
        assert "command" not in svc and "healthcheck" not in svc
        assert svc["depends_on"] == ["router"]
        assert {"./config:/app/config:ro", "./certs:/app/certs:ro"} <= set(svc["volumes"])
        # The environment the container gets: the laptop's plus this service's own identity.
        env = {**compose["services"][name]["environment"], **svc["environment"]}
        assert env["MFRPINP__ZENOH__USER"] == name
        assert env["MFRPINP__ZENOH__PASSWORD_FILE"] == f"/app/certs/{name}.password"
        cfg_path = ROOT / env["MFRPINP_CONFIG"].removeprefix("/app/")
        cfg = load_config(env={**env, "MFRPINP_CONFIG": str(cfg_path)})
        assert cfg.zenoh.user == name and cfg.zenoh.connect == ("tcp/router:7447",)
        assert name in _acl_usernames(ROOT / "config" / "zenoh" / f"{side}-acl.json5")
        keys = {"./keys:/app/keys:ro", "./keys/model.pub:/app/keys/model.pub:ro"} & set(
            svc["volumes"]
        )
        want = {"trainer": "./keys:/app/keys:ro", "calibrator": "./keys:/app/keys:ro",
                "inference": "./keys/model.pub:/app/keys/model.pub:ro"}  # fmt: skip
        assert keys == ({want[name]} if name in want else set()), (name, keys)
    if side == "robot":  # the robot never holds the private key
        assert not any("./keys:" in v for s in split["services"].values() for v in s["volumes"])
    if side == "workstation":
        assert "trainer-state:/data" in split["services"]["trainer"]["volumes"]
        assert "trainer-state" in split["volumes"]


@pytest.mark.parametrize("side", sorted(SPLIT))
def test_split_routers_run_the_tested_router_config(side):
    from deployment import ROUTER_CONFIG  # what tests/test_split_deploy.py runs

    path, _ = SPLIT[side]
    router = yaml.safe_load(path.read_text())["services"]["router"]
    cmd = router["command"]
    assert cmd[:3] == ["router", "--config", ROUTER_CONFIG[side]]
    assert router["init"] is True and router["restart"] == "unless-stopped"
    assert "./certs:/app/certs:ro" in router["volumes"]
    # The committed router config is valid and names the committed access control file; its
    # relative paths resolve from the image's working directory /app (the repository root).
    cfg = load_config(ROOT / ROUTER_CONFIG[side], env={})
    zc = cfg.zenoh
    assert zc.access_control_file == f"config/zenoh/{side}-acl.json5"
    assert (ROOT / zc.access_control_file).is_file()
    assert zc.tls_root_ca == "certs/ca.crt" and zc.tls_cert == f"certs/{side}.crt"
    assert zc.users_file == f"certs/{side}-users.txt"
    if side == "robot":
        assert cmd[cmd.index("--connect") + 1].startswith("tls/${MFRPINP_WORKSTATION")
        assert zc.user == "robot" and zc.password_file == "certs/robot.password"
        assert "ports" not in router  # the robot's bus is reached only through the link
        assert "monitor" in _acl_usernames(ROOT / zc.access_control_file)
    else:
        assert "tls/0.0.0.0:7448" in cmd
        assert router["ports"] == ["${MFRPINP_LINK_PUBLISH:-7448}:7448/tcp"]


def PyCompose_from(path: Path):  # noqa: N802 - mirrors the validator's class name
    from compose_spec import PyCompose

    return PyCompose.from_yaml(with_defaults(path.read_text()))


def with_defaults(text: str) -> str:
    """``${VAR:-default}`` -> ``default``, as compose interpolates with VAR unset (compose
    validates after interpolation; the validator does not interpolate)."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", text)


def test_with_defaults_interpolates_like_compose():
    text = '- "127.0.0.1:${MFRPINP_PORT:-7447}:7447/tcp"'
    assert with_defaults(text) == '- "127.0.0.1:7447:7447/tcp"'
    assert "${MFRPINP_WORKSTATION:?" in with_defaults("${MFRPINP_WORKSTATION:?set it}")


def test_the_robot_image_has_no_torch():
    """compose.robot.yaml builds its three services with extras that leave torch out (they
    serve the model in numpy, tests/test_serving.py); the workstation keeps the default."""
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.replace(" ", "").startswith("torch") for d in project["dependencies"])
    extras = project["optional-dependencies"]
    robot = yaml.safe_load((ROOT / "compose.robot.yaml").read_text())["services"]
    for name in ("router", "sensors", "inference"):
        wanted = robot[name]["build"]["args"]["EXTRAS"].split(",")
        assert set(wanted) <= extras.keys(), name
        assert not any(d.startswith("torch") for e in wanted for d in extras[e]), name
        assert robot[name]["image"] != "mfrpinp:0.1.0"  # not the image with torch
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "ARG EXTRAS=model" in dockerfile and '".${EXTRAS:+[$EXTRAS]}"' in dockerfile
    work = yaml.safe_load((ROOT / "compose.workstation.yaml").read_text())["services"]
    assert all("args" not in str(s.get("build", "")) for s in work.values())


def test_dockerfile_defaults_suit_a_machine_with_a_registry():
    """The build arguments scripts/compose-test sets have defaults for everyone else."""
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "ARG BASE_IMAGE=python:3.11-slim\nFROM ${BASE_IMAGE}" in dockerfile
    assert 'ARG TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"' in dockerfile
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {"keys", "certs", "certs-ca", ".venv", ".git"} <= set(ignored)  # no secrets in images


def _compose_test(tmp_path, *args: str, **env: str) -> subprocess.CompletedProcess:
    run_env = {**os.environ, "DOCKER_HOST": f"unix://{tmp_path}/none.sock",
               "MFRPINP_DOCKER_CACHE": str(tmp_path / "cache"), **env}  # fmt: skip
    if "MFRPINP_SKIP_COMPOSE" not in env:
        run_env.pop("MFRPINP_SKIP_COMPOSE", None)
    return subprocess.run([str(ROOT / "scripts" / "compose-test"), *args], env=run_env,
                          capture_output=True, text=True, timeout=120)  # fmt: skip


def test_compose_test_says_when_it_is_skipped_and_refuses_unknown_arguments(tmp_path):
    r = _compose_test(tmp_path, MFRPINP_SKIP_COMPOSE="1")
    assert r.returncode == 0 and r.stdout.startswith("compose: SKIPPED (MFRPINP_SKIP_COMPOSE=1)")
    r = _compose_test(tmp_path, "--bogus")
    assert r.returncode == 2 and "unknown argument --bogus" in r.stderr


def test_compose_test_packages_only_installs_nothing_when_told_not_to_start(tmp_path):
    """--packages-only (what scripts/test runs before pytest, so that pytest's engine tests
    find dockerd on a fresh machine) on a machine without Docker — a PATH without docker,
    dockerd, docker-compose, debootstrap or apt-get — and MFRPINP_DOCKER_NO_START=1: it tries
    to install nothing (else it would fail for the lack of apt-get) and says it is done. Without
    MFRPINP_DOCKER_NO_START it does try, and says what it could not install."""
    left_out = {"docker", "dockerd", "docker-compose", "debootstrap", "apt-get"}
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for d in ("/usr/local/bin", "/usr/bin", "/bin", "/usr/sbin", "/sbin"):
        for exe in sorted(Path(d).glob("*")) if Path(d).is_dir() else []:
            link = bin_dir / exe.name
            if exe.name not in left_out and not link.exists() and os.access(exe, os.X_OK):
                link.symlink_to(exe)
    r = _compose_test(tmp_path, "--packages-only", PATH=str(bin_dir), MFRPINP_DOCKER_NO_START="1")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "compose-test: packages ready"
    assert not (tmp_path / "cache" / "docker.pid").exists()
    r = _compose_test(tmp_path, "--packages-only", PATH=str(bin_dir))
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAILED at engine" in r.stderr and "docker.io" in r.stderr, r.stderr


@pytest.mark.skipif(shutil.which("dockerd") is None, reason="needs dockerd installed")
def test_compose_test_fails_loudly_when_the_engine_does_not_start(tmp_path):
    """A storage driver dockerd cannot use: the script names the step, shows dockerd's own
    last log lines, exits non-zero and leaves no dockerd behind."""
    r = _compose_test(tmp_path, "--build-only", MFRPINP_DOCKER_STORAGE="no-such-driver")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAILED at engine: dockerd did not start" in r.stderr
    assert "no-such-driver" in r.stderr  # dockerd's log, not just our message
    pidfile = tmp_path / "cache" / "docker.pid"
    if pidfile.exists() and pidfile.read_text().strip():
        assert not Path(f"/proc/{pidfile.read_text().strip()}").exists()


def test_compose_test_fails_at_once_when_no_engine_is_reachable(tmp_path):
    """MFRPINP_DOCKER_NO_START=1 with DOCKER_HOST at a socket nobody serves (no file there; a
    socket bound but not listening; one that accepts and never answers): the script says the
    engine is not reachable, shows what `docker info` said, exits 1 within a bounded time (the
    silent one: its 10 s time-out) and installs or starts nothing."""
    import socket
    import time

    bound = socket.socket(socket.AF_UNIX)
    bound.bind(str(tmp_path / "bound.sock"))  # connect: refused
    silent = socket.socket(socket.AF_UNIX)
    silent.bind(str(tmp_path / "silent.sock"))
    silent.listen(8)  # connect: accepted by the kernel; nothing ever reads or answers
    try:
        for name, says, most_s in (
            ("none.sock", "", 8),
            ("bound.sock", "", 8),
            ("silent.sock", "(docker info: no answer in 10 s)", 25),
        ):
            host = f"unix://{tmp_path}/{name}"
            t0 = time.monotonic()
            r = _compose_test(
                tmp_path, "--build-only", DOCKER_HOST=host, MFRPINP_DOCKER_NO_START="1"
            )
            took = time.monotonic() - t0
            assert r.returncode == 1, (name, r.stdout, r.stderr)
            assert (
                f"compose-test: FAILED at engine: the Docker engine is not reachable at {host} "
                "(MFRPINP_DOCKER_NO_START=1: nothing is installed or started)"
            ) in r.stderr, r.stderr
            assert f"--- last lines of {tmp_path}/cache/engine.log ---" in r.stderr
            assert says in r.stderr
            if shutil.which("docker") and not says:  # docker's own words, whatever they are
                tail = r.stderr.split("engine.log ---\n", 1)[1]
                assert "connect" in tail.lower() or "docker" in tail.lower(), tail
            assert took < most_s, (name, took)
            assert "installing" not in r.stdout and "started dockerd" not in r.stdout
            cache = tmp_path / "cache"
            assert not (cache / "dockerd.log").exists() and not (cache / "apt.log").exists()
    finally:
        bound.close()
        silent.close()
