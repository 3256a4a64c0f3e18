"""The numpy serving forward (mfrpinp.core.serving) against the torch model it serves.

Parity is held on *trained* weights (a tiny model, a few dozen iterations on a short simulated
log), with and without IMU features and the residual attention, on every Prediction field;
then through the shipped paths: the Weights message, the estimator's predictor, a recursion
with an HF denial, and the robot side in a process that never imports torch.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from mfrpinp.config import Config, ModelConfig, TrainConfig
from mfrpinp.core import features as F  # noqa: N812
from mfrpinp.core.estimator_replay import ReplayStreams, replay_estimator
from mfrpinp.core.feature_stats import FeatureStats
from mfrpinp.core.model import MFRPINP, Trainer, to_tensors
from mfrpinp.core.model.networks import Prediction
from mfrpinp.core.predictors import eager_predictor, mfrpinp_predictor
from mfrpinp.core.serving import NumpyMFRPINP, architecture, numpy_predictor
from mfrpinp.core.sim import simulate
from mfrpinp.io.checkpoint import model_to_weights
from mfrpinp.io.weights import CheckpointError, forward_from_weights
from mfrpinp.schemas import Weights
from mfrpinp.schemas.codec import decode, encode

TINY = ModelConfig(
    context_len=4, hidden=16, heads=2, latent_dim=4, embed_layers=1, decoder_layers=2
)
# Every output is held to 1e-6 absolute: float32 with a different summation order in the
# matrix products differs by a few ulp of the largest activations (measured <= 1.2e-7 here).
ATOL = 1e-6
VARIANTS = {
    "imu+res_attn": {},
    "imu, no res_attn": {"residual_attention": False},
    "no imu+res_attn": {"imu_features": False},
    "no imu, no res_attn": {"imu_features": False, "residual_attention": False},
}


@pytest.fixture(scope="module")
def log():
    return simulate(Config(), 20.0, seed=5)


def _samples(log, mc: ModelConfig) -> F.Samples:
    w, tr = log.wheels, log.truth
    imu = F.log_imu_features(w.stamp_ns, log.imu, mc.imu_age)
    return F.samples_from_hf(
        w.stamp_ns, w.omega, tr.stamp_ns, tr.state, Config().robot, mc.context_len, 0.05, imu=imu
    )


def _trained(log, mc: ModelConfig, iterations: int = 40) -> tuple[MFRPINP, F.Samples]:
    s = _samples(log, mc)
    t = Trainer(mc, TrainConfig(batch_size=256, freeze_every=5, seed=1), FeatureStats.fit(s))
    t.add(s)
    for _ in range(iterations):
        t.step()
    return t.model.eval(), s


def _numpy(model: MFRPINP) -> NumpyMFRPINP:
    return NumpyMFRPINP(model.cfg, {k: v.detach().numpy() for k, v in model.state_dict().items()})


@pytest.fixture(scope="module", params=list(VARIANTS), ids=list(VARIANTS))
def trained(request, log):
    return _trained(log, TINY.model_copy(update=VARIANTS[request.param]))


@pytest.mark.parametrize(
    "update",
    [{}, {"residual_attention": False}, {"imu_features": False}, {"residual_skip": False,
     "residual_persistence": False, "imu_skip": False}, {"embed_layers": 3, "heads": 4}],
)  # fmt: skip
def test_architecture_names_the_torch_state_dict(update):
    mc = TINY.model_copy(update=update)
    stats = FeatureStats.fit(_samples(simulate(Config(), 3.0, seed=0), mc))
    sd = MFRPINP(mc, stats).state_dict()
    assert {k: tuple(v.shape) for k, v in sd.items()} == architecture(mc)


def test_training_moved_the_weights_the_parity_is_held_on(trained):
    model, _ = trained
    assert model.res.gain is None or not torch.allclose(model.res.gain, torch.ones(6))
    fresh = MFRPINP(model.cfg, model.stats())
    moved = [k for k, v in fresh.state_dict().items() if k.startswith("low.")]
    assert any(not torch.equal(model.state_dict()[k], fresh.state_dict()[k]) for k in moved)


def test_every_output_matches_the_torch_forward(trained):
    model, s = trained
    fwd = _numpy(model)
    # Recursion-like rows too: where the newest residual was not observed β·ρ is off.
    obs = np.arange(len(s)) % 3 != 0
    b = to_tensors(s)
    b["residual_observed"] = torch.as_tensor(obs, dtype=torch.float32)
    with torch.no_grad():
        ref = model.predict(b)
    got = fwd.predict(s, obs)
    for f in dataclasses.fields(Prediction):
        r, g = getattr(ref, f.name).numpy(), getattr(got, f.name)
        assert g.shape == r.shape and g.dtype == np.float32, f.name
        np.testing.assert_allclose(g, r, rtol=0, atol=ATOL, err_msg=f.name)
    # One row at a time (the estimator's call) gives the batch's numbers.
    for i in (0, len(s) // 2, len(s) - 1):
        one = fwd.predict(s.select(slice(i, i + 1)), obs[i : i + 1])
        np.testing.assert_allclose(one.mu[0], got.mu[i], rtol=0, atol=ATOL)
        np.testing.assert_allclose(one.sigma[0], got.sigma[i], rtol=0, atol=ATOL)


def test_the_predictor_matches_the_eager_predictor(trained):
    model, s = trained
    eager, fast = eager_predictor(model), numpy_predictor(_numpy(model))
    assert mfrpinp_predictor.__doc__ and "numpy" in mfrpinp_predictor.__doc__
    for i in range(0, len(s), max(1, len(s) // 25)):
        one = s.select(slice(i, i + 1))
        for observed in (True, False):
            (m1, s1), (m2, s2) = eager(one, observed), fast(one, observed)
            assert m2.dtype == s2.dtype == np.float64 and m2.shape == s2.shape == (6,)
            np.testing.assert_allclose(m2, m1, rtol=0, atol=ATOL)
            np.testing.assert_allclose(s2, s1, rtol=0, atol=ATOL)


@pytest.mark.parametrize(
    "update",
    [
        {},  # the tiny model (d = 8: the 1/√d folded into the query is not exact)
        {"hide_own_residuals": True},
        {"residual_skip": False, "residual_persistence": False, "imu_skip": False},
        {"residual_attention": False, "imu_features": False, "embed_layers": 3},
        # The served size (context 10, width 64, 4 heads, latent 32: the defaults).
        {k: ModelConfig().model_dump()[k] for k in ("context_len", "hidden", "heads",
         "latent_dim", "embed_layers", "decoder_layers")},
    ],
    ids=["tiny", "hidden_context", "no_skips", "no_res_attn_no_imu", "paper_size"],
)  # fmt: skip
def test_the_fused_one_row_step_matches_the_torch_model(log, update):
    """The step the estimator runs (``predict_one``: first layers merged, key MLPs folded into
    the attention, value/output projections per head) against torch's ``predict`` on trained
    weights, observed and unobserved, every row: μ and σ within 1e-6."""
    model, s = _trained(log, TINY.model_copy(update=update), iterations=30)
    fwd = _numpy(model)
    b = to_tensors(s)
    for observed in (True, False):
        b["residual_observed"] = torch.full((len(s),), float(observed))
        with torch.no_grad():
            ref = model.predict(b)
        rows = range(0, len(s), max(1, len(s) // 40))
        pairs = [fwd.predict_one(s.select(slice(i, i + 1)), observed) for i in rows]
        mu, sigma = tuple(p[0] for p in pairs), tuple(p[1] for p in pairs)
        assert all(m.dtype == np.float32 and m.shape == (6,) for m in mu + sigma)
        idx = list(rows)
        np.testing.assert_allclose(np.stack(mu), ref.mu.numpy()[idx], rtol=0, atol=ATOL)
        np.testing.assert_allclose(np.stack(sigma), ref.sigma.numpy()[idx], rtol=0, atol=ATOL)
        # Not equal by accident: the unobserved step differs (persistence off, context hidden).
    assert model.cfg.residual_persistence is False or not np.allclose(
        fwd.predict_one(s.select(slice(5, 6)), True)[0],
        fwd.predict_one(s.select(slice(5, 6)), False)[0],
    )


def test_the_estimator_serves_the_same_recursion_as_the_eager_model(log, trained):
    model, _ = trained
    cfg = Config(model=model.cfg)
    w, tr = log.wheels, log.truth
    t0, t1 = int(w.stamp_ns[50]), int(w.stamp_ns[700])
    deny = int(w.stamp_ns[400])  # the last 6 s purely recursive: differences would compound
    streams = ReplayStreams(w.stamp_ns, w.omega, log.imu, tr.stamp_ns, tr.state, None)
    args = (cfg, streams, t0, t1, deny)
    ref = replay_estimator(*args, model=model, predict=eager_predictor(model))
    got = replay_estimator(*args, model=model)  # default: the numpy serving forward
    assert ref.learned.sum() > 100 and np.array_equal(ref.learned, got.learned)
    assert np.array_equal(ref.index, got.index)
    np.testing.assert_allclose(got.mean, ref.mean, rtol=0, atol=1e-5)
    # Covariance entries span 1e2 (an unobserved initial state) to 1e-15: relative, with an
    # absolute floor far below any σ² that matters (1e-9 m², rad², ...).
    np.testing.assert_allclose(got.cov, ref.cov, rtol=1e-5, atol=1e-9)


def test_weights_message_to_forward_and_its_refusals(trained):
    model, s = trained
    cfg = Config(model=model.cfg)
    msg = decode(encode(model_to_weights(model, cfg, version=3)), Weights)
    fwd = forward_from_weights(msg, cfg)
    ref = _numpy(model).predict(s)
    assert np.array_equal(fwd.predict(s).mu, ref.mu)
    np.testing.assert_array_equal(fwd.out_scale, model.out_scale.numpy())
    other = Config(model=model.cfg.model_copy(update={"sigma_floor": 0.3}))
    with pytest.raises(CheckpointError, match="fingerprint"):
        forward_from_weights(msg, other)
    arrays = msg.to_arrays()
    tampered = msg.model_copy(update={"sha256": "0" * 64})
    with pytest.raises(CheckpointError, match="SHA-256"):
        forward_from_weights(tampered, cfg)

    def rebuilt(a: dict[str, np.ndarray]) -> Weights:
        return Weights.from_arrays(3, msg.fingerprint, a, msg.meta)

    bad = dict(arrays, **{"low.norm.weight": np.zeros(3, np.float32)})
    with pytest.raises(CheckpointError, match=r"'low.norm.weight' is \(3,\)"):
        forward_from_weights(rebuilt(bad), cfg)
    nan = dict(arrays)
    nan["res.decoder.0.bias"] = np.full_like(nan["res.decoder.0.bias"], np.nan)
    with pytest.raises(ValueError, match="non-finite"):  # the wire refuses NaN before this
        NumpyMFRPINP(model.cfg, nan)
    ints = dict(arrays, **{"low.norm.bias": np.ones(16, np.int64)})
    with pytest.raises(CheckpointError, match="not a floating-point"):
        forward_from_weights(rebuilt(ints), cfg)
    missing = {k: v for k, v in arrays.items() if k != "low.key.0.weight"}
    with pytest.raises(CheckpointError, match="missing"):
        forward_from_weights(rebuilt(missing), cfg)
    neg = dict(arrays, x_std=-np.abs(arrays["x_std"]))
    with pytest.raises(CheckpointError, match="positive"):
        forward_from_weights(rebuilt(neg), cfg)
    with pytest.raises(ValueError, match="must divide"):
        NumpyMFRPINP(model.cfg.model_copy(update={"heads": 3}), arrays)


def test_the_robot_side_runs_without_torch(tmp_path, log, trained):
    """The inference and sensors services, the CLI and the whole serving path (weights message
    → numpy forward → estimator steps) in a fresh interpreter: torch is never imported."""
    model, _ = trained
    cfg = Config(model=model.cfg)
    (tmp_path / "weights.msgpack").write_bytes(encode(model_to_weights(model, cfg, version=1)))
    w, tr = log.wheels, log.truth
    np.savez(tmp_path / "log.npz", t=w.stamp_ns[:200], omega=w.omega[:200], x0=tr.state[0])
    code = textwrap.dedent(
        f"""
        import json, sys
        from pathlib import Path
        import numpy as np
        import mfrpinp.cli, mfrpinp.services.inference.service, mfrpinp.services.sensors.service
        import mfrpinp.core.sim
        from mfrpinp.config import Config, ModelConfig
        from mfrpinp.core.estimator import OnlineEstimator, mfrpinp_predictor
        from mfrpinp.io.weights import forward_from_weights
        from mfrpinp.schemas.codec import decode
        from mfrpinp.schemas import Weights

        d = Path({str(tmp_path)!r})
        cfg = Config(model=ModelConfig.model_validate_json({model.cfg.model_dump_json()!r}))
        fwd = forward_from_weights(decode((d / "weights.msgpack").read_bytes(), Weights), cfg)
        est = OnlineEstimator(cfg)
        est.set_model(fwd, 1, mfrpinp_predictor(fwd))
        z = np.load(d / "log.npz")
        est.on_hf(int(z["t"][0]), z["x0"])
        for t, u in zip(z["t"], z["omega"]):
            est.on_wheels(int(t), u)
        heavy = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "safetensors"))
        print(json.dumps({{"heavy": heavy, "counters": est.counters}}))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    import json

    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["heavy"] == [], res["heavy"]
    assert res["counters"]["learned"] > 100, res["counters"]
