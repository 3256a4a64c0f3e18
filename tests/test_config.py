"""Config: defaults are the paper's, sources layer correctly, bad values name the field."""

import pytest

from mfrpinp.config import Config, ConfigError, load_config


def test_defaults_are_paper_table_one():
    cfg = load_config(env={})
    r = cfg.robot
    assert (r.m, r.r_w, r.L, r.I_z, r.C_t, r.C_alpha) == (10.7, 0.034, 0.288, 4.35, 15.0, 11.5)
    assert (cfg.rates.wheels_hz, cfg.rates.imu_hz, cfg.rates.icp_hz, cfg.rates.vo_hz) == (
        50,
        50,
        10,
        5,
    )
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh.multicast_scouting is False


def test_yaml_then_env_then_cli(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("robot_id: bot7\nrobot:\n  m: 20.0\n  C_t: 9.0\n")
    cfg = load_config(
        f, ["robot.C_t=3.5"], env={"MFRPINP__ROBOT__M": "25", "MFRPINP__RATES__ICP_HZ": "8"}
    )
    assert cfg.robot_id == "bot7"
    assert cfg.robot.m == 25.0  # env beats file
    assert cfg.robot.C_t == 3.5  # CLI beats file
    assert cfg.rates.icp_hz == 8.0


def test_config_env_var_names_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("robot:\n  L: 1.08\n")
    assert load_config(env={"MFRPINP_CONFIG": str(f)}).robot.L == 1.08


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("robot.m=-1", "robot.m"),
        ("rates.imu_hz=0", "rates.imu_hz"),
        ("robot.wheel_raduis=0.1", "robot.wheel_raduis"),
        ("zenoh.mode=satellite", "zenoh.mode"),
        ("robot_id=a*b", "robot_id"),
        ("zenoh.connect=[localhost]", "zenoh"),
    ],
)
def test_invalid_value_names_the_field(override, field):
    with pytest.raises(ConfigError) as e:
        load_config(overrides=[override], env={})
    assert field in str(e.value)


def test_bad_files_are_clear(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml", env={})
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad, env={})
    with pytest.raises(ConfigError, match="section.field=value"):
        load_config(overrides=["robot.m"], env={})


def test_fingerprint_tracks_content():
    a, b = load_config(env={}), load_config(overrides=["robot.m=11"], env={})
    assert a.fingerprint() != b.fingerprint()
    assert a.fingerprint("rates") == b.fingerprint("rates")


def test_trainer_priority_fields_are_validated():
    assert Config().trainer.nice == 10 and Config().trainer.cpus is None
    with pytest.raises(ConfigError, match="trainer.cpus"):
        load_config(None, ["trainer.cpus=[1, 1]"])
    with pytest.raises(ConfigError, match="nice"):
        load_config(None, ["trainer.nice=25"])


def test_fingerprint_is_stable():
    # The fingerprint travels with weights (checkpoints, weights messages): a refactor of the
    # config code must not change it. These values were computed before mfrpinp/config.py was
    # split into the mfrpinp/config/ package (issue #15), on mfrpinp/config.py with the fields
    # main had gained meanwhile (trainer.hf_max_lag_s, ros.topics.groundtruth, lyrical), and
    # updated on purpose for ros.topics.sim_truth (a new field: the whole config's fingerprint
    # moves), and for zenoh.close_timeout_s, train.zero_init_corrections and
    # calibrator.anchor_floor (same); the weights' fingerprint ("robot", "model") did not
    # change. A change here orphans every saved checkpoint, so only update them on purpose, for
    # a real change of the content.
    assert Config().fingerprint() == "a70a0065461c0bb1"
    assert Config().fingerprint("robot", "model") == "4576d6ae5ad607ac"
    cases = {
        ("robot.m=12.5",): ("4e014f9fa39999ef", "1365490cbbf9b0f3"),
        ("rates.imu_hz=200",): ("22788653146720dd", "4576d6ae5ad607ac"),
        ("ukf.alpha=0.5",): ("17e5b30c6571fbca", "4576d6ae5ad607ac"),
        ("sim.seed=7", "robot_id=r2"): ("ec0be8cdf204923b", "4576d6ae5ad607ac"),
        ("model.hidden=32",): ("073304cf16b281bd", "ae453f3b31b012a7"),
        ("model.context_len=5", "robot.r_w=0.04"): ("c4d936d917c2a88b", "c17c46aa5d6abe96"),
    }
    for overrides, (whole, weights) in cases.items():
        cfg = load_config(overrides=list(overrides), env={})
        assert (cfg.fingerprint(), cfg.fingerprint("robot", "model")) == (whole, weights)
