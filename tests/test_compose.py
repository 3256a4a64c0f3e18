"""compose.yaml: valid per the Compose Specification, and the same commands as `mfrpinp up`."""

from pathlib import Path

import pytest
import yaml

from mfrpinp.config import load_config
from mfrpinp.launcher import SERVICES, process_specs

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "compose.yaml"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def test_validates_against_the_compose_specification():
    from compose_spec import PyCompose  # a maintained, spec-complete validator (Rust)

    parsed = PyCompose.from_yaml(COMPOSE.read_text())
    assert set(parsed.service_names()) == {"router", *SERVICES}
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
        assert svc["healthcheck"]["test"][:4] == ["CMD", "mfrpinp", "health", name]
        assert "./config:/app/config:ro" in svc["volumes"]
        # The environment the container gets is a valid configuration.
        cfg_path = ROOT / env["MFRPINP_CONFIG"].removeprefix("/app/")
        cfg = load_config(env={**env, "MFRPINP_CONFIG": str(cfg_path)})
        assert cfg.zenoh.connect == ("tcp/router:7447",) and cfg.zenoh.mode == "client"
    assert "trainer-state:/data" in compose["services"]["trainer"]["volumes"]
    assert compose["services"]["router"]["ports"] == ["7447:7447/tcp"]
