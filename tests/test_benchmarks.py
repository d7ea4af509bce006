"""The benchmark helpers that must be right for their numbers to mean anything."""

import json

import pytest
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


def test_parity_file_continues_only_with_the_same_settings(tmp_path):
    from benchmarks.brax_parity import load_earlier, save

    out = tmp_path / "parity.json"
    curve = {"curve": [{"step": 0, "eval_return": 0.0}, {"step": 100, "eval_return": 5.0}], "sps_steady": 10.0}
    record = {"env": "ant", "steps": 100, "device": "H100", "brax_settings": {"num_envs": 4096},
              "results": {"ours": {"seed_0": curve}, "brax": {}}}
    save(record, out)
    assert "summary" not in record and not out.with_suffix(".md").exists()  # one trainer only: no ratio yet
    assert load_earlier(out, dict(record, results={})) == {"ours": {"seed_0": curve}, "brax": {}}
    for change in ({"steps": 200}, {"device": "H200"}, {"brax_settings": {"num_envs": 1024}}):
        assert load_earlier(out, dict(record, **change)) is None
    record["results"]["brax"]["seed_0"] = dict(curve, sps_steady=5.0)
    save(record, out)
    assert record["summary"]["sps_ratio"] == 2.0 and out.with_suffix(".md").exists()


def test_parity_report_has_one_return_column_per_distinct_step(tmp_path):
    from benchmarks.brax_parity import save

    curve = lambda end: {"curve": [{"step": 0, "eval_return": 0.0}, {"step": end, "eval_return": 600.0}],
                         "sps_steady": 10.0}
    for steps, header in ((100, "| return @0.0001M | final"), (60_000_000, "| return @30M | return @60M | final")):
        out = tmp_path / f"parity_{steps}.json"
        record = {"env": "ant", "steps": steps, "device": "H100", "brax_settings": {},
                  "results": {"ours": {"seed_0": curve(steps)}, "brax": {"seed_0": curve(steps)}}}
        save(record, out)
        table = out.with_suffix(".md").read_text().splitlines()
        assert header in table[2]
        assert table[3].count("---") == table[2].count("|") - 1  # separator matches the columns
        row = table[4].split(" | ")
        assert row[2:-2] == (["600.0"] if steps == 100 else ["300.0", "600.0"])  # interpolated at 30M


def test_parity_reruns_ours_when_our_config_changed_and_keeps_brax(tmp_path):
    from benchmarks.brax_parity import load_earlier, save

    out = tmp_path / "parity.json"
    curve = {"curve": [{"step": 0, "eval_return": 0.0}, {"step": 100, "eval_return": 5.0}], "sps_steady": 10.0}
    record = {"env": "ant", "steps": 100, "device": "H100", "brax_settings": {"num_envs": 4096},
              "ours_config": {"kernel_init": "orthogonal"},
              "results": {"ours": {"seed_0": curve}, "brax": {"seed_0": curve}}}
    save(record, out)
    same = dict(record, results={})
    assert load_earlier(out, same) == record["results"] and same["superseded"] == []
    changed = dict(record, ours_config={"kernel_init": "lecun_uniform"}, results={})
    assert load_earlier(out, changed) == {"ours": {}, "brax": {"seed_0": curve}}
    assert changed["superseded"][0]["ours_config"] == {"kernel_init": "orthogonal"}
    assert changed["superseded"][0]["ours"] == {"seed_0": curve}


def test_parity_fields_added_later_count_as_their_defaults(tmp_path):
    """A run recorded before TrainConfig gained a field is the same program as one whose config
    has that field at its default, and a different one when the field is set off it."""
    from benchmarks.brax_parity import load_earlier, save

    out = tmp_path / "parity.json"
    curve = {"curve": [{"step": 0, "eval_return": 0.0}, {"step": 100, "eval_return": 5.0}], "sps_steady": 10.0}
    old_config = {"kernel_init": "lecun_uniform", "hparams": {"learning_rate": 3e-4}}
    record = {"env": "ant", "steps": 100, "device": "H100", "brax_settings": {"num_envs": 4096},
              "ours_config": old_config, "results": {"ours": {"seed_0": curve}, "brax": {"seed_0": curve}}}
    save(record, out)
    later = {"kernel_init": "lecun_uniform", "update_carry": "flat", "hparams": {"learning_rate": 3e-4, "clip_eps": 0.2}}
    kept = dict(record, ours_config=later, results={})
    assert load_earlier(out, kept) == record["results"] and kept["superseded"] == []
    for change in ({"advantage": "brax"}, {"update_carry": "tree"}):
        moved = dict(record, ours_config=dict(later, **change), results={})
        assert load_earlier(out, moved) == {"ours": {}, "brax": {"seed_0": curve}}, change
        assert moved["superseded"][0]["ours_config"] == old_config
    lr = dict(record, ours_config=dict(later, hparams={"learning_rate": 1e-3}), results={})
    assert load_earlier(out, lr)["ours"] == {}


def test_brax_settings_for_our_brax_preset_are_brax_published_ant_settings():
    """Brax's trainer gets our `--preset brax` config translated; on ant that must be Brax's
    published ant PPO settings (brax/training/learner), written out here by hand. Ablations of
    ours (--ours-set) must leave Brax's settings alone."""
    from benchmarks.brax_parity import brax_settings, build_args, our_config

    published = dict(num_timesteps=60_000_000, num_evals=11, reward_scaling=10.0, episode_length=1000,
                     normalize_observations=True, action_repeat=1, unroll_length=5, num_minibatches=32,
                     num_updates_per_batch=4, discounting=0.97, learning_rate=3e-4, entropy_cost=1e-2,
                     num_envs=4096, batch_size=2048, num_eval_envs=128)
    assert brax_settings(build_args([])) == published
    ablation = build_args(["--ours-set", "num_epochs=8"])
    assert brax_settings(ablation) == published and our_config(ablation, 0).num_epochs == 8


def test_parity_runs_the_seeds_from_first_seed_and_skips_those_it_has(monkeypatch, tmp_path, capsys):
    """--first-seed 2 --seeds 2 runs seeds 2 and 3 of both trainers, ours then Brax's per seed,
    and a second call with --seeds 3 adds seed 4 only; bad counts fail before any run."""
    from benchmarks import brax_parity

    calls = []
    fake = lambda who: lambda args, seed: calls.append((who, seed)) or {
        "curve": [{"step": 0, "eval_return": 1.0}, {"step": args.steps, "eval_return": 2.0 + seed}],
        "sps_steady": 10.0, "wall_s": 1.0}
    monkeypatch.setattr(brax_parity, "run_ours", fake("ours"))
    monkeypatch.setattr(brax_parity, "run_brax", fake("brax"))
    out = tmp_path / "p.json"
    small = ["--steps", "1000", "--num-envs", "16", "--batch-size", "8", "--num-minibatches", "4",
             "--evals", "1", "--out", str(out)]
    assert brax_parity.main(small + ["--first-seed", "2", "--seeds", "2"]) == 0
    assert calls == [("ours", 2), ("brax", 2), ("ours", 3), ("brax", 3)]
    calls.clear()
    assert brax_parity.main(small + ["--first-seed", "2", "--seeds", "3"]) == 0
    assert calls == [("ours", 4), ("brax", 4)]
    assert sorted(json.loads(out.read_text())["results"]["brax"]) == ["seed_2", "seed_3", "seed_4"]
    # --rerun-undiagnosed runs again only the seeds whose curves lack `train`, keeping the old runs
    record = json.loads(out.read_text())
    record["results"]["brax"]["seed_3"]["curve"][1]["train"] = {"action_std": 0.5}
    out.write_text(json.dumps(record))
    calls.clear()
    assert brax_parity.main(small + ["--first-seed", "2", "--seeds", "3", "--only", "brax",
                                     "--rerun-undiagnosed"]) == 0
    assert calls == [("brax", 2), ("brax", 4)]
    superseded = json.loads(out.read_text())["superseded"]
    assert [sorted(e["brax"]) for e in superseded] == [["seed_2"], ["seed_4"]]
    assert all(e["reason"] == "no training diagnostics" for e in superseded)
    assert brax_parity.main(small + ["--seeds", "0"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err
    assert brax_parity.main(small + ["--first-seed", "-1"]) == 2


def test_throughput_rejects_bad_sizes_and_envs_before_compiling(capsys):
    from benchmarks import throughput

    assert throughput.main(["--sweep", "options", "--options", "4", "0"]) == 2
    assert "positive integers" in capsys.readouterr().err
    assert throughput.main(["--sweep", "seeds", "--seed-envs", "0"]) == 2
    assert "positive integers" in capsys.readouterr().err
    assert throughput.main(["--env", "no_such_env"]) == 2
    assert "unknown env" in capsys.readouterr().err


def test_throughput_options_sweep_runs_the_chosen_algorithms_in_order(monkeypatch, tmp_path):
    """--options-algos dac runs DAC's K curve alone (O2V's is the default's first)."""
    from benchmarks import throughput

    calls = []
    monkeypatch.setattr(throughput, "measure_ours",
                        lambda algo, env, n, k, seeds, sizes, **kw: calls.append((algo, k)) or {"name": algo})
    monkeypatch.setattr(throughput, "write", lambda rows, out_dir: tmp_path / "t.json")
    args = ["--sweep", "options", "--options", "64", "4", "--no-brax", "--out-dir", str(tmp_path)]
    assert throughput.main(args + ["--options-algos", "dac"]) == 0
    assert calls == [("dac", 64), ("dac", 4)]
    calls.clear()
    assert throughput.main(args) == 0
    assert calls == [("o2v", 64), ("o2v", 4), ("dac", 64), ("dac", 4)]


def test_throughput_base_sweep_measures_o2v_with_each_update_carry(monkeypatch, tmp_path):
    """o2vtree: the same O2V row with update_carry='tree', for a flat vs tree comparison in one process."""
    from benchmarks import throughput

    calls = []
    monkeypatch.setattr(throughput, "measure_ours", lambda algo, env, n, k, seeds, sizes, **kw: calls.append(
        (algo, kw.get("update_carry", "flat"), kw.get("update_unroll"))) or {"name": algo})
    monkeypatch.setattr(throughput, "measure_env", lambda *a, **kw: {"name": "env"})
    monkeypatch.setattr(throughput, "write", lambda rows, out_dir: tmp_path / "t.json")
    assert throughput.main(["--algos", "o2v", "o2vtree", "--no-brax", "--out-dir", str(tmp_path)]) == 0
    # None: the preset's unroll (the GPU preset's 2 since session 62)
    assert calls == [("o2v", "flat", None), ("o2v", "tree", None)]
    assert throughput.preset_unroll("ant") == 2
    # o2vunroll: one O2V row per --update-unroll, each under its own name, so --missing tells them apart
    calls.clear()
    args = ["--algos", "o2v", "o2vunroll", "--update-unroll", "1", "8", "--no-brax", "--out-dir", str(tmp_path)]
    assert throughput.main(args) == 0
    assert calls == [("o2v", "flat", None), ("o2v", "flat", 1), ("o2v", "flat", 8)]
    # a name says an unroll other than the preset's, so the preset's rows keep their name across its change
    names = [throughput.ours_row_name("o2v", update_unroll=n, preset_unroll=2) for n in (None, 1, 2, 8)]
    assert names == ["ours_o2v", "ours_o2v_unroll1", "ours_o2v", "ours_o2v_unroll8"]
    # o2vtreeunroll: both changes at once, so that o2v, o2vtree, o2vunroll and it are a 2 x 2 in one process
    calls.clear()
    assert throughput.main(["--algos", "o2v", "o2vtree", "o2vunroll", "o2vtreeunroll", "--update-unroll", "1",
                            "--no-brax", "--out-dir", str(tmp_path)]) == 0
    assert calls == [("o2v", "flat", None), ("o2v", "tree", None), ("o2v", "flat", 1), ("o2v", "tree", 1)]
    assert throughput.ours_row_name("o2v", update_carry="tree", update_unroll=1, preset_unroll=2) == \
        "ours_o2v_tree_unroll1"
    assert throughput.main(args[:4] + ["0", "--out-dir", str(tmp_path)]) == 2
    # the preset's own unroll as an o2vunroll row would be the o2v row twice under one name
    assert throughput.main(args[:4] + ["2", "--out-dir", str(tmp_path)]) == 2


def test_brax_rollout_times_brax_ppos_own_rollout_and_the_brax_row_splits_its_iteration(monkeypatch):
    """Brax's rollout alone (its training step's scan of generate_unroll with its default policy), so that Brax's
    iteration splits into rollout and update as ours does: it must step batch x minibatches x unroll env steps,
    compile at most twice (the reset/step weak-type retrace) and refuse sizes that do not divide before compiling."""
    from brax.training.agents.ppo import train as brax_ppo

    from benchmarks import throughput

    out = throughput.brax_rollout("point_goals", num_envs=8, batch_size=4, num_minibatches=4, unroll_length=5,
                                  repeats=2)
    assert out["steps"] == 4 * 4 * 5 and out["rollout_ms"] > 0 and 1 <= out["compiles"] <= 2
    with pytest.raises(ValueError, match="must be a multiple of num_envs"):
        throughput.brax_rollout("point_goals", num_envs=6, batch_size=4, num_minibatches=4)

    def fake_train(progress_fn, num_timesteps, **settings):
        for epoch, sps in enumerate((100.0, 200.0, 400.0, 400.0)):
            progress_fn(epoch, {"training/sps": sps})

    monkeypatch.setattr(brax_ppo, "train", fake_train)
    seen = []
    monkeypatch.setattr(throughput, "brax_rollout", lambda env, n, batch: seen.append((env, n, batch)) or
                        {"rollout_ms": 3.0})
    sizes = {"chunk_iterations": 1, "chunks": 4, "eval_envs": 4}
    row = throughput.measure_brax("point_goals", 16, sizes)
    # 16 envs: Brax's ant batch scaled to 8 unrolls of 5 per minibatch, 32 minibatches: 1,280 steps an iteration
    assert seen == [("point_goals", 16, 8)] and row["rollout_ms"] == 3.0
    assert row["iteration_ms"] == pytest.approx(1e3 * 8 * 32 * 5 / 400.0)
    assert throughput.measure_brax("point_goals", 16, sizes, breakdown=False)["rollout_ms"] is None and len(seen) == 1


def test_throughput_missing_measures_only_what_the_record_lacks_in_the_sweeps_order(monkeypatch, tmp_path, capsys):
    """--missing: a sweep cut by a call's time limit goes on from the rows this device's record already has."""
    from benchmarks import throughput

    calls = []
    monkeypatch.setattr(throughput, "measure_ours", lambda algo, env, n, k, seeds, sizes, **kw: calls.append(
        (algo, n, k, seeds)) or {"name": algo})
    monkeypatch.setattr(throughput, "measure_env", lambda env, n, steps, random_actions: calls.append(
        ("raw", n)) or {"name": "raw"})
    monkeypatch.setattr(throughput, "write", lambda rows, out_dir: tmp_path / "t.json")
    # recorded: o2v at 8 envs, DAC's K=64 at the base size (128 on a CPU), raw stepping at 16 envs, 16 seeds of 4 envs;
    # the same configurations at other sizes (o2v K=64 at 8 envs, 2 seeds) do not count
    recorded = [("ours_o2v", 8, 4, 1), ("ours_dac", 128, 64, 1), ("mjx_random", 16, 0, 1), ("ours_o2v", 4, 4, 16),
                ("ours_o2v", 8, 64, 1), ("ours_o2v", 4, 4, 2)]
    record = [{"name": n, "env": "ant", "num_envs": e, "num_options": k, "num_seeds": s} for n, e, k, s in recorded]
    record.append({"name": "ours_o2v", "env": "hopper", "num_envs": 16, "num_options": 4, "num_seeds": 1})
    throughput.device_path(tmp_path, "throughput", throughput.device_info()[0]).write_text(json.dumps(record))
    args = ["--cpu-sizes", "--no-brax", "--out-dir", str(tmp_path), "--sweep", "seeds", "options", "envs",
            "--seeds", "1", "16", "--seed-envs", "4", "--options", "4", "64", "--envs", "8", "16"]
    assert throughput.main(args + ["--missing"]) == 0
    assert calls == [("o2v", 4, 4, 1),  # the seeds sweep first, as asked
                     ("o2v", 128, 4, 1), ("o2v", 128, 64, 1), ("dac", 128, 4, 1),
                     ("raw", 8), ("o2v", 16, 4, 1)]  # hopper's row is another env's
    # --plan-for lists those rows for another card's record in the same order, measuring nothing on this one
    throughput.device_path(tmp_path, "throughput", "Other Card 9").write_text(json.dumps(record))
    calls.clear()
    capsys.readouterr()
    assert throughput.main(args + ["--plan-for", "Other Card 9"]) == 0 and calls == []
    planned = capsys.readouterr().out.splitlines()
    assert planned == ["ours_o2v env=ant envs=4 K=4 seeds=1", "ours_o2v env=ant envs=128 K=4 seeds=1",
                       "ours_o2v env=ant envs=128 K=64 seeds=1", "ours_dac env=ant envs=128 K=4 seeds=1",
                       "mjx_random env=ant envs=8 K=0 seeds=1", "ours_o2v env=ant envs=16 K=4 seeds=1",
                       f"6 rows lacking in {tmp_path / 'throughput-other-card-9.json'}"]
    assert throughput.main(args) == 0  # without --missing every row is measured again
    assert len(calls) == 2 + 4 + 4
    calls.clear()
    for row in [("ours_o2v", 4, 4, 1), ("ours_o2v", 128, 4, 1), ("ours_o2v", 128, 64, 1), ("ours_dac", 128, 4, 1),
                ("mjx_random", 8, 0, 1), ("ours_o2v", 16, 4, 1)]:
        record.append(dict(zip(("name", "num_envs", "num_options", "num_seeds"), row), env="ant"))
    throughput.device_path(tmp_path, "throughput", throughput.device_info()[0]).write_text(json.dumps(record))
    assert throughput.main(args + ["--missing"]) == 0 and calls == []  # nothing left: no write of no rows


def test_throughput_file_merges_rows_by_configuration(tmp_path):
    from benchmarks.throughput import write

    def r(name, k, sps):
        return {"name": name, "algo": "o2v", "env": "ant", "num_envs": 8, "num_options": k, "num_seeds": 1,
                "compile_s": 1.0, "sps_steady": sps, "sps_overall": sps / 2, "peak_mem_bytes": None,
                "device": "Test Device 1", "jax_version": "0"}

    write([r("ours_o2v", 4, 100.0), r("ours_o2v", 64, 90.0)], tmp_path)
    path = write([r("ours_o2v", 4, 120.0)], tmp_path)  # a later call re-measures K=4 only
    assert path.name == "throughput-test-device-1.json"
    rows = {row["num_options"]: row["sps_steady"] for row in json.loads(path.read_text())}
    assert rows == {4: 120.0, 64: 90.0}
    assert path.with_suffix(".md").read_text().count("| ours_o2v |") == 2


def test_step_cost_counts_the_entry_computations_launching_instructions():
    from benchmarks.step_cost import entry_ops, launched

    hlo = """HloModule m

%fused_computation (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %n = f32[4]{0} negate(f32[4]{0} %p)
}

ENTRY %main (a: f32[4], b: f32[4,4]) -> (f32[4], f32[4]) {
  %a = f32[4]{0} parameter(0)
  %b = f32[4,4]{1,0} parameter(1)
  %fusion = f32[4]{0} fusion(f32[4]{0} %a), kind=kLoop, calls=%fused_computation
  %dot.1 = f32[4]{0} dot(f32[4,4]{1,0} %b, f32[4]{0} %fusion), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  %bitcast.2 = f32[4]{0} bitcast(f32[4]{0} %dot.1)
  %custom-call.3 = (f32[4]{0}, s8[16]{0}) custom-call(f32[4]{0} %bitcast.2), custom_call_target="__cublas$gemm"
  %get-tuple-element.4 = f32[4]{0} get-tuple-element((f32[4]{0}, s8[16]{0}) %custom-call.3), index=0
  ROOT %tuple = (f32[4]{0}, f32[4]{0}) tuple(f32[4]{0} %fusion, f32[4]{0} %get-tuple-element.4)
}
"""
    counts = entry_ops(hlo)
    assert counts == {"parameter": 2, "fusion": 1, "dot": 1, "bitcast": 1, "custom-call": 1,
                      "get-tuple-element": 1, "tuple": 1}  # the fused computation's negate is not counted
    assert launched(counts) == 3


def test_step_cost_rejects_bad_input_before_any_compile(capsys):
    from benchmarks.step_cost import main

    assert main(["--algos", "sac"]) == 2 and "unknown algo" in capsys.readouterr().err
    assert main(["--env", "pong"]) == 2 and "unknown env pong" in capsys.readouterr().err
    assert main(["--minibatch", "0"]) == 2 and "must be positive" in capsys.readouterr().err


def test_parity_curve_of_ours_carries_training_diagnostics():
    """Each of our eval points after the first holds the chunk's training metrics, JSON-safe."""
    import json
    from dataclasses import replace

    from benchmarks.brax_parity import TRAIN_DIAGNOSTICS, train_ours
    from o2v_jax.presets import preset

    config = replace(preset("point_goals", accelerator=False), algo="ppo", num_envs=8, unroll_length=16,
                     num_minibatches=2, num_epochs=1, total_steps=8 * 16 * 4, iterations_per_chunk=2,
                     hidden=(16,), critic_hidden=(16,))
    result = train_ours(config, eval_envs=4, seed=0)
    curve = result["curve"]
    assert [p["step"] for p in curve] == [0, 256, 512] and "train" not in curve[0]
    for point in curve[1:]:
        assert set(point["train"]) == set(TRAIN_DIAGNOSTICS)
        assert point["train"]["action_std"] > 0 and point["train"]["grad_norm"] > 0
    json.loads(json.dumps(curve, allow_nan=False))


def test_brax_training_losses_map_to_our_diagnostics_by_hand():
    """Brax logs entropy_loss = -cost * entropy and v_loss = 0.25 * MSE; ours are the entropy
    and 0.5 * MSE. Values picked so each conversion is checkable by hand."""
    from benchmarks.brax_parity import brax_training_diagnostics

    metrics = {"training/sps": 9e5, "training/entropy_loss": 0.03, "training/v_loss": 200.0,
               "training/policy_dist_mean_std": 0.4, "training/kl_mean": 0.02, "training/policy_loss": -0.1,
               "training/total_loss": 199.93, "eval/episode_reward": 1000.0}
    out = brax_training_diagnostics(metrics, entropy_cost=1e-2)
    assert out == {"action_entropy": -3.0, "action_value_loss": 400.0, "action_std": 0.4, "kl_mean": 0.02,
                   "policy_loss": -0.1, "total_loss": 199.93}
    assert brax_training_diagnostics({"eval/episode_reward": 0.0}, entropy_cost=1e-2) == {}
    assert brax_training_diagnostics({"training/v_loss": float("nan")}, 1e-2) == {"action_value_loss": None}


def test_train_brax_records_each_eval_point_and_passes_it_to_progress(monkeypatch):
    """Brax's trainer, faked: train_brax must turn its progress_fn calls into the curve, the
    per-epoch SPS and one `progress(point)` call per eval point. Session 57's first GPU call
    died here on a name clash (the inner callback shadowed the `progress` argument)."""
    from brax.training.agents.ppo import train as brax_ppo

    from benchmarks.brax_parity import train_brax

    def fake_train(environment, seed, progress_fn, **settings):
        assert settings == {"entropy_cost": 1e-2, "num_timesteps": 20}
        progress_fn(0, {"eval/episode_reward": -1.0})  # Brax evaluates before any training
        for epoch in (1, 2, 3):
            progress_fn(10 * epoch, {"training/sps": 100.0 * epoch})
            progress_fn(10 * epoch, {"eval/episode_reward": 5.0 * epoch, "training/v_loss": 2.0})

    monkeypatch.setattr(brax_ppo, "train", fake_train)
    seen = []
    out = train_brax("point_goals", {"entropy_cost": 1e-2, "num_timesteps": 20}, 0, seen.append)
    assert [p["step"] for p in out["curve"]] == [0, 10, 20, 30]
    assert [p["eval_return"] for p in out["curve"]] == [-1.0, 5.0, 10.0, 15.0]
    assert "train" not in out["curve"][0] and out["curve"][1]["train"] == {"action_value_loss": 4.0}
    assert seen == [{k: p[k] for k in ("step", "eval_return", "wall_s")} for p in out["curve"]]
    assert out["sps_per_epoch"] == [100.0, 200.0, 300.0] and out["sps_steady"] == 300.0  # from the third epoch
    assert train_brax("point_goals", {"entropy_cost": 1e-2, "num_timesteps": 20}, 0)["curve"][-1]["step"] == 30


def test_recompute_cost_compares_both_bootstrap_paths_and_restores_the_shortcut(capsys):
    """The benchmark's next-value program must do less work than the general one (fewer FLOPs by
    XLA's count), both must time, and the engine's switch must be back afterwards; bad sizes and
    envs fail before any compile."""
    from benchmarks import recompute_cost
    from o2v_jax.engine import Trainer

    before = Trainer.bootstraps_from_next_values
    out = recompute_cost.measure("point_goals", num_envs=16, iterations=1, reps=1)
    assert Trainer.bootstraps_from_next_values is before
    assert 0 < out["next_value"]["update_gflop"] < out["full"]["update_gflop"]
    assert out["full"]["sps"] > 0 and out["next_value"]["sps"] > 0 and len(out["full"]["times"]) == 1
    assert recompute_cost.main(["--num-envs", "0"]) == 2
    assert "must be positive" in capsys.readouterr().err
    assert recompute_cost.main(["--env", "no_such_env"]) == 2
    assert "unknown env" in capsys.readouterr().err


def test_physics_digest_matches_a_plain_loop_and_flags_a_changed_rollout(tmp_path, capsys):
    from benchmarks import physics_digest
    from o2v_jax.envs.registry import make_env

    row = physics_digest.digest("point_goals", 12)
    env = make_env("point_goals")
    state, total = env.reset(jax.random.PRNGKey(0)), 0.0
    actions = jax.random.uniform(jax.random.PRNGKey(1), (12, env.action_size), minval=-1.0, maxval=1.0)
    for action in actions:  # the same rollout, one eager step at a time
        state = env.step(state, action)
        total += float(state.reward)
    np.testing.assert_allclose(row["sum_reward"], total, rtol=1e-5)
    assert row["finite"] and row["versions"]["jax"] == jax.__version__

    same = tmp_path / "same.jsonl"
    same.write_text(json.dumps(row) + "\n")
    assert physics_digest.main(["--envs", "point_goals", "--steps", "12", "--expect", str(same)]) == 0
    moved = tmp_path / "moved.jsonl"
    moved.write_text(json.dumps(dict(row, obs_sha1="0" * 40)) + "\n")
    assert physics_digest.main(["--envs", "point_goals", "--steps", "12", "--expect", str(moved)]) == 1
    assert "point_goals: sum_reward" in capsys.readouterr().err
    assert physics_digest.differences([row], [dict(row, steps=13)]) == ["point_goals: no expected row at 12 steps"]
    # a reference from another CPU (or one that names none) is flagged as such, one from this host is not
    from o2v_jax.provenance import host
    assert row["host"] == host()
    elsewhere = dict(row, obs_sha1="0" * 40, host=dict(row["host"], cpu="Some Other CPU"))
    assert "another host (Some Other CPU ->" in physics_digest.differences([row], [elsewhere])[0]
    unnamed = {k: v for k, v in dict(row, obs_sha1="0" * 40).items() if k != "host"}
    assert "another host (not recorded ->" in physics_digest.differences([row], [unnamed])[0]
    assert "another host" not in physics_digest.differences([row], [dict(row, obs_sha1="0" * 40)])[0]


def test_physics_digest_rejects_bad_input_before_any_compile(capsys):
    from benchmarks import physics_digest

    for argv in (["--envs", "antt"], ["--steps", "0"], ["--expect", "/nonexistent/digest.jsonl"]):
        with pytest.raises(SystemExit):
            physics_digest.main(argv)
    err = capsys.readouterr().err
    assert "unknown env(s) antt" in err and "--steps must be >= 1" in err and "/nonexistent/digest.jsonl" in err


def test_physics_cost_replaces_only_the_measured_tasks_row(tmp_path, monkeypatch):
    from benchmarks import physics_cost

    path = tmp_path / f"physics-{jax.devices()[0].device_kind.lower()}.json"
    old = [{"env": "ant", "num_envs": 64, "steps": 100, "default_ms_per_step": 10.8},
           {"env": "hopper", "num_envs": 64, "steps": 100, "default_ms_per_step": 12.8},
           {"env": "hopper", "num_envs": 4096, "steps": 200, "default_ms_per_step": 14.6}]
    path.write_text(json.dumps(old))
    monkeypatch.setattr(physics_cost, "measure", lambda name, n, steps, repeats, budget, stability: {
        "env": name, "default_ms_per_step": 1.0, "cheap_iterations": budget[0], "cheap_ls_iterations": budget[1]})
    assert physics_cost.main(["--envs", "hopper", "humanoid", "--num-envs", "64", "--steps", "100",
                              "--out-dir", str(tmp_path)]) == 0
    rows = json.loads(path.read_text())
    assert [(r["env"], r["num_envs"], r["default_ms_per_step"]) for r in rows] == [
        ("ant", 64, 10.8), ("hopper", 4096, 14.6), ("hopper", 64, 1.0), ("humanoid", 64, 1.0)]
    assert rows[-1]["versions"]["jax"] == jax.__version__
    # another budget is another row: Brax's 1 / 4 row of hopper stays
    assert physics_cost.main(["--envs", "hopper", "--num-envs", "64", "--steps", "100", "--budget", "4", "8",
                              "--out-dir", str(tmp_path)]) == 0
    rows = json.loads(path.read_text())
    assert [(r["env"], r["num_envs"], r["cheap_iterations"]) for r in rows if "cheap_iterations" in r] == [
        ("hopper", 64, 1), ("humanoid", 64, 1), ("hopper", 64, 4)]


def test_physics_cost_counts_the_envs_whose_state_goes_non_finite():
    from benchmarks.physics_cost import nonfinite_envs
    from o2v_jax.envs import make_env

    env = make_env("swimmer")  # no contacts: the cheapest MJX task to step
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 3))
    assert nonfinite_envs(env, state, steps=4) == 0
    poisoned = state.replace(pipeline_state=state.pipeline_state.replace(
        qvel=state.pipeline_state.qvel.at[1, 0].set(jnp.nan)))  # env 1 diverges on its first step
    assert nonfinite_envs(env, poisoned, steps=4) == 1


def test_parity_plot_names_a_trainer_whose_first_seed_lacks_a_diagnostic(tmp_path, monkeypatch):
    """A Brax seed rerun with diagnostics beside an older one without: the diagnostic panel still names Brax."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from benchmarks.brax_parity import save

    point = lambda step, std=None: {"step": step, "eval_return": step / 10,
                                    **({"train": {"action_std": std}} if std is not None else {})}
    run = lambda *points: {"curve": list(points), "sps_steady": 10.0}
    record = {"env": "ant", "steps": 100, "device": "H100", "results": {
        "ours": {"seed_0": run(point(0, 1.0), point(100, 0.5))},
        "brax": {"seed_0": run(point(0), point(100)), "seed_1": run(point(0, 1.0), point(100, 0.6))}}}
    figures = []
    monkeypatch.setattr(plt, "close", figures.append)  # keep the figure to read its legends
    save(record, tmp_path / "parity.json")
    (fig,) = figures
    legends = {ax.get_ylabel(): [t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes}
    assert legends["eval return"] == ["ours PPO", "brax PPO"]
    std_panel = [v for k, v in legends.items() if "std" in k]
    assert std_panel == [["ours PPO", "brax PPO"]]
