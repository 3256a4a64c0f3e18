"""identify recovers the simulator's true plant parameters; bad input is a clear error."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from mfrpinp.cli import app
from mfrpinp.config import load_config
from mfrpinp.core.identify import PARAMS, IdentifyError, identify
from mfrpinp.core.sim import simulate
from mfrpinp.io.simlog import save_log

# A true plant inside g2's model class: linear tyres (saturation far away), one terrain, no
# pushes. Its parameters differ from the nominal config (traction x1.4, lateral x3, I_z x0.05).
LINEAR = [
    "sim.plant.push_rate_hz=0",
    "sim.plant.slip_saturation_m_s=20",
    "sim.plant.terrain=[{duration_s: 1000, friction: 1.0}]",
]


@pytest.fixture(scope="module")
def sim():
    cfg = load_config(None, LINEAR)
    return cfg, simulate(cfg, 60.0, seed=3)


def test_identify_recovers_true_parameters_within_10_percent(sim):
    cfg, log = sim
    true = log.meta["true_params"]
    res = identify(
        log.wheels.stamp_ns, log.wheels.omega, log.truth.stamp_ns, log.truth.state, cfg.robot
    )
    for k in PARAMS:
        assert abs(res.params[k] / true[k] - 1) < 0.10, (k, res.params[k], true[k])
        assert 0 < res.std[k] < 0.1 * res.params[k]
    # The start (nominal C_t, C_alpha, I_z) is far off: the fit did the work.
    assert abs(res.initial["I_z"] / true["I_z"] - 1) > 1.0
    assert res.rms_after < 0.2 * res.rms_before
    snippet = res.yaml_snippet()
    fitted = load_config(None, [f"robot.{k}={res.params[k]}" for k in PARAMS]).robot
    assert np.isclose(fitted.I_z, res.params["I_z"]) and "robot:" in snippet


def test_identify_refuses_a_standing_robot(sim):
    cfg, log = sim
    n = 200
    still = np.zeros((n, 6))
    t = log.wheels.stamp_ns[:n]
    with pytest.raises(IdentifyError, match="no driving|never moves"):
        identify(t, np.zeros((n, 2)), t, still, cfg.robot)
    with pytest.raises(IdentifyError, match="fused state"):
        identify(t, log.wheels.omega[:n], t[:5], log.truth.state[:5], cfg.robot)


def test_identify_cli_writes_a_loadable_snippet(sim, tmp_path):
    _, log = sim
    p = save_log(log, tmp_path / "sim.npz")
    out = tmp_path / "robot.yaml"
    r = CliRunner().invoke(app, ["identify", "--log", str(p), "--hf", "truth", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "C_alpha" in r.output and "+-" in r.output
    cfg = load_config(out)
    assert abs(cfg.robot.C_alpha / log.meta["true_params"]["C_alpha"] - 1) < 0.1


def test_identify_cli_usage_errors(tmp_path):
    r = CliRunner().invoke(app, ["identify", "--log", str(tmp_path / "missing.npz")])
    assert r.exit_code == 2 and "no such file" in r.output
    r = CliRunner().invoke(app, ["identify", "--log", "x", "--hf", "bogus"])
    assert r.exit_code == 2
