"""The benchmark helpers that must be right for their numbers to mean anything."""

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import brax_compat
from benchmarks.brax_parity import return_at, summarize


def test_device_put_replicated_shim_stacks_one_copy_per_device():
    tree = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2), jnp.int32),)}
    devices = jax.local_devices()
    out = brax_compat.device_put_replicated(tree, devices)
    assert out["a"].shape == (len(devices), 3) and out["b"][0].shape == (len(devices), 2, 2)
    np.testing.assert_array_equal(out["a"][0], tree["a"])
    assert out["b"][0].dtype == jnp.int32
    assert {d for s in out["a"].addressable_shards for d in [s.device]} == set(devices)


def test_parity_summary_interpolates_and_takes_medians():
    curve = lambda *pts: {"curve": [{"step": s, "eval_return": r} for s, r in pts], "sps_steady": 0.0}
    assert return_at(curve((0, 0.0), (40e6, 400.0), (60e6, 500.0))["curve"], 30e6) == 300.0
    results = {
        "ours": {"s0": dict(curve((0, 0), (60e6, 600)), sps_steady=90.0), "s1": dict(curve((0, 0), (60e6, 300)), sps_steady=110.0),
                 "s2": dict(curve((0, 0), (60e6, 900)), sps_steady=100.0)},
        "brax": {"s0": dict(curve((0, 0), (60e6, 400)), sps_steady=50.0), "s1": dict(curve((0, 0), (60e6, 600)), sps_steady=50.0),
                 "s2": dict(curve((0, 0), (60e6, 500)), sps_steady=50.0)},
    }
    s = summarize(results, "cpu", 60_000_000)
    assert s["return_ratio_60M"] == 600 / 500 and s["return_ratio_30M"] == 300 / 250 and s["sps_ratio"] == 2.0
