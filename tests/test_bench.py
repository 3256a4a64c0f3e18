"""The benchmark's engine comparison runs every engine it names on the shipped model, and each
agrees with the eager torch forward (a bench section that breaks only reports an error, so
nothing else would notice)."""

from __future__ import annotations

from mfrpinp.apps.benchmark.compute import _briefly_trained, _setup, bench_forward


def test_every_forward_engine_runs_and_agrees_with_eager():
    cfg, _, s, mf, _ = _setup(30.0)
    model = _briefly_trained(cfg, s, mf.model.stats())
    r = bench_forward(cfg, model, s, n=60)
    engines = {"eager", "numpy_reference", "numpy", "jit_freeze"}
    assert engines <= set(r), r
    for name in engines - {"eager"}:
        assert "error" not in r[name], r[name]
        assert r[name]["max_abs_diff_vs_eager"] <= 1e-6, (name, r[name])
        assert r[name]["n"] == 40 and r[name]["p50"] > 0
