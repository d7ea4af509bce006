"""The reproduction script's statistics, against hand-computed values."""

import json
from dataclasses import replace

import numpy as np
import pytest

from experiments.mujoco_1m import final_returns, mean_se, steps_to_fraction


def _rec(step, returns, counts):
    return {"step": step, "episode_return_per_seed": returns, "episode_count_per_seed": counts}


def test_final_return_weights_the_last_window_by_episode_count():
    records = [_rec(100, [1.0, 5.0], [4, 4]), _rec(900, [10.0, None], [1, 0]), _rec(1000, [20.0, 7.0], [3, 2])]
    # Seed 0: steps > 900 only -> 20. Seed 1: the window has (1000: 7 x 2) -> 7.
    assert final_returns(records, 1000, 0.1) == [20.0, 7.0]
    # A 20% window takes step 900 too: (10 x 1 + 20 x 3) / 4 = 17.5; seed 1's None at 900 is skipped.
    assert final_returns(records, 1000, 0.2) == [17.5, 7.0]


def test_final_return_falls_back_to_the_last_point_with_episodes():
    records = [_rec(100, [3.0], [2]), _rec(1000, [None], [0])]
    assert final_returns(records, 1000, 0.1) == [3.0]


def test_a_final_return_taken_before_its_window_says_at_which_step():
    """256 synchronised envs end their 1,000-step episodes every ~262k steps, none in a 1M run's last
    10%: the step the final return falls back to is named; a row with episodes in the window names none."""
    from experiments.mujoco_1m import early_final_step

    gpu = {"step": [262144, 524288, 786432, 1015808], "return_per_seed": [[1.0, 2.0, 3.0, None]] * 2}
    assert early_final_step(gpu, 0, 10 ** 6, 0.1) == 786432
    assert early_final_step(gpu, 0, 10 ** 6, 0.3) is None  # a 30% window (from 700k) holds 786k
    cpu = {"step": [786432, 983040], "return_per_seed": [[3.0, 4.0], [3.0, None]]}
    # one seed's last episode ended in the window, the other's at 786k: the earlier one is named
    assert early_final_step(cpu, 0, 10 ** 6, 0.1) == 786432
    cpu["return_per_seed"][1][1] = 5.0
    assert early_final_step(cpu, 0, 10 ** 6, 0.1) is None
    # task 2 of a transfer run: steps after the switch only, the window the last 10% of task 2
    two = {"step": [786432, 1048576, 1802240, 2031616], "return_per_seed": [[1.0, None, 3.0, None]]}
    assert early_final_step(two, 0, 1048576, 0.1) == 786432
    assert early_final_step(two, 1048576, 1048576, 0.1) == 1802240
    two["return_per_seed"][0][3] = 4.0
    assert early_final_step(two, 1048576, 1048576, 0.1) is None
    assert early_final_step({"step": [1], "return_per_seed": [[None]]}, 0, 10, 0.1) is None


def test_both_tables_mark_a_return_taken_before_its_window_and_a_ratio_across_steps(tmp_path):
    from experiments import mujoco_1m, transfer

    early = {"step": [524288, 786432, 1015808], "return_per_seed": [[1.0, 2.0, None]]}
    late = {"step": [786432, 983040], "return_per_seed": [[1.0, 2.0]]}
    record = {"pairs": {"halfcheetah/o2v": _row("halfcheetah", "o2v", [2000.0], curve=late, o2v_init="orthogonal"),
                        "halfcheetah/ppo": _row("halfcheetah", "ppo", [1000.0], curve=early),
                        "swimmer/o2v": _row("swimmer", "o2v", [30.0], curve=early, o2v_init="orthogonal"),
                        "swimmer/ppo": _row("swimmer", "ppo", [20.0], curve=early)},
              "param_counts": {}}
    readme = tmp_path / "README.md"
    mujoco_1m.report(record, readme, tmp_path)
    text = readme.read_text()
    assert "| halfcheetah | 2,000.0 ± — (1) | 1,000.0 ± — (1) @786k |  |  |  | 2.00 ‡ | 1.21 | cpu |" in text
    assert "| swimmer | 30.0 ± — (1) @786k | 20.0 ± — (1) @786k |  |  |  | 1.50 | 1.42 | cpu |" in text
    assert "@S: no episode ended in the row's last 10% of steps" in text

    # Once the main table has no early row, an early ablation still needs the key to its mark.
    for key in ("halfcheetah/ppo", "swimmer/o2v", "swimmer/ppo"):
        record["pairs"][key]["curve"] = late
    record["ablations"] = {"halfcheetah/o2v device=cpu": _row("halfcheetah", "o2v", [900.0], curve=early,
                                                                 o2v_init="orthogonal")}
    mujoco_1m.report(record, readme, tmp_path)
    text = readme.read_text()
    assert "| halfcheetah/o2v device=cpu | 900.0 ± — (1) @786k |" in text
    assert "@S: no episode ended in the row's last 10% of steps" in text

    switch = 1048576
    row = {"pair": "cheetah", "algo": "dac", "freeze_embeddings": False, "seeds": 1, "steps_per_task": switch,
           "task1_return": [300.0], "task2_return": [150.0]}
    gpu = dict(row, device="NVIDIA H200", num_envs=256,
               curve={"step": [786432, 1802240, 2031616], "return_per_seed": [[300.0, 150.0, None]]})
    cpu = dict(row, device="cpu", num_envs=64, curve={"step": [1015808, 2031616], "return_per_seed": [[300.0, 150.0]]})
    table = transfer.report({"device": "cpu", "pairs": {"cheetah/dac": cpu, "cheetah/dac@gpu": gpu}})
    assert "| cheetah | dac | 300.0 -> 150.0 ± — (n=1, 64 envs) | cpu |" in table
    assert "| cheetah | dac@gpu | 300.0 -> 150.0 ± — (n=1, 256 envs; task 1 @0.79M, task 2 @1.80M) | NVIDIA H200 |" in table
    assert "`task k @S`: no episode ended in that task's last 10%" in table
    assert transfer.summarize({"cheetah/dac@gpu": gpu})["cheetah"]["dac@gpu"]["task2_early_step"] == 1802240


def test_steps_to_fraction_for_rising_and_falling_curves():
    steps = [0, 100, 200, 300]
    assert steps_to_fraction(steps, [0.0, 50.0, 95.0, 100.0], final=100.0, first=0.0) == 200
    # Reacher-like negative returns (target -50 + 0.9 x 44 = -10.4), a falling curve (target 1)
    # and a falling curve that never gets there.
    assert steps_to_fraction(steps, [-50.0, -20.0, -8.0, -6.0], final=-6.0, first=-50.0) == 200
    assert steps_to_fraction(steps, [10.0, 8.0, 2.0, 1.0], final=0.0, first=10.0) == 300
    assert steps_to_fraction(steps, [10.0, 8.0, 2.0, 1.5], final=0.0, first=10.0) is None


def test_mean_and_standard_error():
    s = mean_se([1.0, 2.0, 3.0, None])
    assert s["mean"] == 2.0 and s["n"] == 3
    assert s["se"] == pytest.approx(1.0 / 3 ** 0.5)


def _run(final, sps):
    return {"curve": [{"step": 0, "eval_return": 0.0}, {"step": 10, "eval_return": final}], "sps_steady": sps}


def test_brax_scale_summary_and_continuation(tmp_path):
    from experiments import brax_scale

    results = {"ant": {"o2v": {"seed_0": _run(1000.0, 5.0), "seed_1": _run(2000.0, 7.0), "seed_2": _run(3000.0, 6.0)},
                       "brax": {"seed_0": _run(4000.0, 9.0)}}}
    s = brax_scale.summarize(results)["ant"]
    assert s["o2v"] == {"mean": 2000.0, "se": pytest.approx(1000.0 / 3 ** 0.5), "n": 3, "sps_steady": 6.0}
    assert s["brax"]["se"] is None and s["brax"]["n"] == 1
    out = tmp_path / "scale.json"
    # a record from before session 60 names one device for all its envs; it is read as that device's per env
    brax_scale.save({"device": "H100", "steps": {"ant": 60}, "versions": {"jax": "1"}, "results": results}, out)
    steps = {"ant": 60, "halfcheetah": 20, "humanoid": 50}
    again = brax_scale.load(out, "H100", steps)
    assert again["results"] == results and again["devices"] == {"ant": "H100"}  # same device and steps: continue
    assert again["provenance"] == {"ant": {"versions": {"jax": "1"}}}
    assert brax_scale.load(out, "H100", dict(steps, ant=30))["results"] == {}  # another budget: run again
    # another device's runs of an env are refused, not written over, before anything trains (a CPU here)
    with pytest.raises(ValueError, match="holds ant runs on H100, not this H200"):
        brax_scale.load(out, "H200", steps)
    # but that device may run the other envs into the same record, which keeps ant's runs, steps and device
    other = brax_scale.load(out, "H200", dict(steps, ant=30), envs=("halfcheetah",))
    assert other["results"] == results and other["steps"] == {"ant": 60} and other["devices"] == {"ant": "H100"}
    other["results"]["halfcheetah"] = {"o2v": {"seed_0": _run(500.0, 3.0)}}
    other["devices"]["halfcheetah"], other["steps"]["halfcheetah"] = "H200", 20
    brax_scale.save(other, out)
    both = brax_scale.load(out, "H200", steps, envs=("halfcheetah",))
    assert both["devices"] == {"ant": "H100", "halfcheetah": "H200"} and set(both["results"]) == {"ant", "halfcheetah"}
    with pytest.raises(ValueError, match="holds ant runs on H100"):
        brax_scale.load(out, "H200", steps, envs=("halfcheetah", "ant"))
    before = out.read_text()
    argv = ["--envs", "ant", "--algos", "ppo", "--out", str(out)]
    assert brax_scale.main(argv) == 2 and out.read_text() == before
    for bad in ("{not json", "[1, 2]"):
        out.write_text(bad)
        assert brax_scale.main(argv) == 2 and out.read_text() == bad


def test_brax_scale_steps_and_configs():
    from experiments import brax_scale

    assert brax_scale.parse_steps(["halfcheetah=1000"])["halfcheetah"] == 1000
    for bad in (["walker2d=5"], ["ant=lots"], ["ant"]):
        with pytest.raises(ValueError):
            brax_scale.parse_steps(bad)
    o2v, ppo = (brax_scale.run_config("humanoid", a, 50_000_000, 0) for a in ("o2v", "ppo"))
    assert (o2v.algo, ppo.algo, ppo.kernel_init) == ("o2v", "ppo", "lecun_uniform")
    assert (o2v.num_envs, o2v.unroll_length, o2v.hparams) == (ppo.num_envs, ppo.unroll_length, ppo.hparams)
    # 50M / (2048 envs x 160 steps) -> 153 iterations, 16 per chunk -> 10 chunks (eval points after the first)
    assert (ppo.num_iterations, ppo.chunk_iterations, ppo.num_chunks) == (153, 16, 10)
    # halfcheetah's 1,000-step evals cost as much as ~6 iterations of its physics: 4 after the first, not 10
    # (20M / 327,680 -> 62 iterations, 16 per chunk -> 4 chunks)
    hc = brax_scale.run_config("halfcheetah", "o2v", 20_000_000, 0)
    assert (hc.num_iterations, hc.chunk_iterations, hc.num_chunks) == (62, 16, 4)
    # whole chunks run (benchmarks.brax_parity.train_ours), so each env's eval steps are those of Brax's trainer,
    # which takes ceil(steps / (evals x steps per iteration)) iterations an epoch: 21.0M and 62.3M at the end
    from benchmarks.brax_parity import brax_settings_for

    for env, steps, brax_end in (("halfcheetah", 20_000_000, 20_971_520), ("ant", 60_000_000, 62_259_200)):
        config = brax_scale.run_config(env, "ppo", steps, 0)
        settings = brax_settings_for(config, brax_scale.EVALS[env], brax_scale.EVAL_ENVS)
        per_iteration = settings["batch_size"] * settings["num_minibatches"] * settings["unroll_length"]
        assert per_iteration == config.steps_per_iteration
        brax_epoch = -(-settings["num_timesteps"] // ((settings["num_evals"] - 1) * per_iteration))
        assert config.chunk_iterations == brax_epoch
        assert config.num_chunks * config.chunk_iterations * config.steps_per_iteration == brax_end
    # the control: O2V's config to the last field but the agent
    control = brax_scale.run_config("halfcheetah", "ppo_gpu", 20_000_000, 0)
    assert control.algo == "ppo" and replace(control, algo="o2v") == hc and control.hidden != ppo.hidden
    # our agents' halfcheetah preset parts from Brax's published discount (session 63); Brax's PPO, in this engine
    # and in Brax's trainer, keeps it
    brax_hc = brax_scale.run_config("halfcheetah", "brax", 20_000_000, 0)
    assert (hc.hparams.discount, control.hparams.discount, brax_hc.hparams.discount) == (0.99, 0.99, 0.95)
    assert brax_settings_for(brax_hc, brax_scale.EVALS["halfcheetah"], brax_scale.EVAL_ENVS)["discounting"] == 0.95
    assert replace(hc.hparams, discount=0.95) == brax_hc.hparams
    # an ablation: the --set change and nothing else; its runs are keyed apart from the agent's
    ablation = brax_scale.run_config("halfcheetah", "o2v", 20_000_000, 0, ("discount=0.95", "clip_eps=0.2"))
    assert (ablation.hparams.discount, ablation.hparams.clip_eps, hc.hparams.discount) == (0.95, 0.2, 0.99)
    assert replace(ablation, hparams=hc.hparams) == hc
    assert brax_scale.run_key("o2v", ("discount=0.99", "clip_eps=0.2")) == "o2v discount=0.99 clip_eps=0.2"
    assert brax_scale.run_key("o2v") == "o2v"


def test_brax_scale_starts_no_run_that_would_end_past_its_budget(tmp_path, monkeypatch, capsys):
    from experiments import brax_scale

    clock = [0.0]
    monkeypatch.setattr(brax_scale.time, "monotonic", lambda: clock[0])

    def fake_run(env, algo, steps, seed, changes=(), on_point=None):  # each run takes 300 s of the fake clock
        clock[0] += 300.0
        return dict(_run(100.0 + len(changes), 5.0), wall_s=300.0)

    monkeypatch.setattr(brax_scale, "run_one", fake_run)
    out = tmp_path / "scale.json"
    argv = ["--envs", "ant", "--algos", "o2v", "brax", "ppo", "--out", str(out)]
    # the first run has no estimate and starts; at 300 s, another 300 s run would end past 500
    assert brax_scale.main(argv + ["--budget-s", "500"]) == 0
    assert list(json.loads(out.read_text())["results"]["ant"]) == ["o2v"]
    assert "stopping before ant brax seed 0: a run of ant took up to 300s, and 200s of --budget-s are left" in \
        capsys.readouterr().out
    # the next call continues the record; with room for two runs it does both
    clock[0] = 0.0
    assert brax_scale.main(argv + ["--budget-s", "650"]) == 0
    assert list(json.loads(out.read_text())["results"]["ant"]) == ["o2v", "brax", "ppo"]
    # the control and an ablation go in under their own keys; the agents' runs are not run again
    clock[0] = 0.0
    control = ["--envs", "ant", "--algos", "o2v", "ppo_gpu", "--set", "discount=0.9", "--out", str(out)]
    assert brax_scale.main(control) == 0
    runs = json.loads(out.read_text())["results"]["ant"]
    assert list(runs) == ["o2v", "brax", "ppo", "o2v discount=0.9", "ppo_gpu discount=0.9"] and clock[0] == 600.0
    assert runs["o2v discount=0.9"]["seed_0"]["curve"][-1]["eval_return"] == 101.0  # the change reached run_one
    # each run records the settings it ran with, so a later preset change can tell which runs it leaves behind
    stamped = runs["ppo_gpu discount=0.9"]["seed_0"]["config"]
    assert (stamped["algo"], stamped["hparams"]["discount"], runs["o2v"]["seed_0"]["config"]["algo"]) == \
        ("ppo", 0.9, "o2v")
    # Brax's trainer takes only translated settings: --set with brax is refused before anything runs
    before = out.read_text()
    assert brax_scale.main(["--envs", "ant", "--algos", "brax", "--set", "discount=0.9", "--out", str(out)]) == 2
    assert brax_scale.main(["--envs", "ant", "--algos", "o2v", "--set", "nonsense=1", "--out", str(out)]) == 2
    # the budget and the eval points are brax_scale's own: the record's steps would not say what ran
    for owned in ("total_steps=1000", "iterations_per_chunk=3"):
        assert brax_scale.main(["--envs", "ant", "--algos", "o2v", "--set", owned, "--out", str(out)]) == 2
    assert out.read_text() == before and clock[0] == 600.0


def test_brax_scale_next_runs_follow_the_wanted_order_and_each_envs_card(tmp_path, capsys):
    """gpu_steps auto's choice: the first wanted runs the record lacks on an env that is this card's or no card's, with
    every agent of that env missing under the same changes; an env another card owns is skipped."""
    from experiments import brax_scale

    h100, h200 = "NVIDIA H100 80GB HBM3", "NVIDIA H200"
    runs = lambda *keys: {key: {"seed_0": _run(1.0, 1.0)} for key in keys}
    record = {"devices": {"halfcheetah": h100, "ant": h200},
              "results": {"halfcheetah": runs("o2v", "brax", "ppo"), "ant": runs("o2v", "brax", "ppo")}}
    assert brax_scale.next_runs(record, h100) == ("halfcheetah", ["ppo_gpu"], ())
    assert brax_scale.next_runs(record, h200) == ("humanoid", ["o2v", "brax", "ppo"], ())
    # once the H100 has its control it takes humanoid, which no card has yet; once it owns humanoid the H200 goes on
    # to ant's ablation
    record["results"]["halfcheetah"].update(runs("ppo_gpu"))
    assert brax_scale.next_runs(record, h100) == ("humanoid", ["o2v", "brax", "ppo"], ())
    record["devices"]["humanoid"], record["results"]["humanoid"] = h100, runs("o2v")
    assert brax_scale.next_runs(record, h100) == ("humanoid", ["brax", "ppo"], ())
    assert brax_scale.next_runs(record, h200) == ("ant", ["o2v"], ("discount=0.99",))
    record["results"]["ant"].update(runs("o2v discount=0.99"))
    assert brax_scale.next_runs(record, h200) is None
    assert brax_scale.next_runs({}, "NVIDIA B200") == ("halfcheetah", ["o2v", "brax", "ppo", "ppo_gpu"], ())
    out = tmp_path / "scale.json"
    out.write_text(json.dumps(record))
    assert brax_scale.main(["--next", h100, "--out", str(out)]) == 0
    assert capsys.readouterr().out == "humanoid;brax ppo;\n"
    assert brax_scale.main(["--next", h200, "--out", str(out)]) == 0 and capsys.readouterr().out == ""
    out.write_text("{broken")
    assert brax_scale.main(["--next", h200, "--out", str(out)]) == 2


def test_brax_scale_promote_rekeys_our_agents_runs_after_a_preset_change(tmp_path, capsys):
    """halfcheetah's preset took discount 0.99 (session 63): the ablation run with it becomes O2V's own row, the old
    preset's runs of O2V and the control carry discount=0.95, an ablation that set the discount otherwise keeps its
    key, and Brax's PPO and our ppo (Brax's settings, which did not change) keep theirs. Cut runs move alike."""
    from experiments import brax_scale

    runs = {key: {"seed_0": _run(final, 1.0)} for key, final in (
        ("o2v", 2000.0), ("brax", 6000.0), ("ppo", 6900.0), ("ppo_gpu", 2100.0), ("o2v discount=0.99", 5500.0),
        ("o2v discount=0.99 clip_eps=0.2", 5200.0), ("o2v discount=0.9", 900.0), ("o2v clip_eps=0.1", 1800.0))}
    record = {"devices": {"halfcheetah": "H", "ant": "H"}, "steps": {"halfcheetah": 10, "ant": 10},
              "results": {"halfcheetah": runs, "ant": {"o2v": {"seed_0": _run(3000.0, 1.0)}}},
              "cut": {"halfcheetah": {"ppo_gpu discount=0.99": {"seed_0": {"curve": [{"step": 5, "eval_return": 1.0,
                                                                                     "wall_s": 9.0}]}}}}}
    out = tmp_path / "scale.json"
    out.write_text(json.dumps(record))
    assert brax_scale.main(["--promote", "halfcheetah", "discount=0.99", "discount=0.95", "--out", str(out)]) == 0
    after = json.loads(out.read_text())
    finals = {k: r["seed_0"]["curve"][-1]["eval_return"] for k, r in after["results"]["halfcheetah"].items()}
    assert finals == {"o2v": 5500.0, "o2v discount=0.95": 2000.0, "brax": 6000.0, "ppo": 6900.0,
                      "ppo_gpu discount=0.95": 2100.0, "o2v clip_eps=0.2": 5200.0, "o2v discount=0.9": 900.0,
                      "o2v clip_eps=0.1 discount=0.95": 1800.0}
    assert list(after["cut"]["halfcheetah"]) == ["ppo_gpu"] and after["results"]["ant"] == record["results"]["ant"]
    assert after["summary"]["halfcheetah"]["o2v"]["mean"] == 5500.0
    assert after["promoted"][0]["change"] == "discount=0.99"
    assert "'o2v discount=0.99' -> 'o2v'" in capsys.readouterr().out
    report = tmp_path / "README.md"
    report.write_text("<!-- RESULTS:brax_scale -->\n<!-- /RESULTS:brax_scale -->\n")
    brax_scale.report(after, report)
    assert "halfcheetah: our agents' GPU preset took discount=0.99" in report.read_text()
    # a promotion that would land a run on another (the old preset's 'o2v' on an ablation that set the old value) is
    # refused, the record unchanged; so are malformed ones
    before = out.read_text()
    out.write_text(json.dumps(dict(record, results=dict(halfcheetah=dict(runs, **{"o2v discount=0.95": runs["o2v"]})))))
    clashing = out.read_text()
    assert brax_scale.main(["--promote", "halfcheetah", "discount=0.99", "discount=0.95", "--out", str(out)]) == 2
    assert out.read_text() == clashing and "over another run" in capsys.readouterr().err
    out.write_text(before)
    for bad in (("discount=0.99", "clip_eps=0.2"), ("discount=0.99", "discount=0.99"), ("discount", "discount=1")):
        assert brax_scale.main(["--promote", "halfcheetah", *bad, "--out", str(out)]) == 2
    assert out.read_text() == before
    assert brax_scale.main(["--promote", "halfcheetah", "discount=0.9", "discount=0.8",
                            "--out", str(tmp_path / "missing.json")]) == 2


def test_brax_scale_keeps_a_cut_runs_curve_and_budgets_by_it(tmp_path, monkeypatch, capsys):
    """A call's time limit kills the process mid-run: the eval points it reached stay in the record (`cut`), the
    report names them, and --budget-s counts the run as at least that long (session 61: humanoid's first run
    would otherwise record nothing, and the next call would start it again blind)."""
    from experiments import brax_scale

    clock = [0.0]
    monkeypatch.setattr(brax_scale.time, "monotonic", lambda: clock[0])

    class Killed(BaseException):  # the limit's signal: nothing after it runs
        pass

    def killed_run(env, algo, steps, seed, changes=(), on_point=None):
        for step, wall in ((0, 60.0), (5, 400.0)):
            on_point({"step": step, "eval_return": 7.0 + step, "wall_s": wall})
        raise Killed  # what the file holds when the limit's signal ends the process here

    monkeypatch.setattr(brax_scale, "run_one", killed_run)
    out = tmp_path / "scale.json"
    argv = ["--envs", "humanoid", "--algos", "o2v", "--out", str(out)]
    with pytest.raises(Killed):
        brax_scale.main(argv + ["--budget-s", "540"])
    record = json.loads(out.read_text())
    assert record["results"] == {} and record["summary"] == {}  # no final: nothing in the table
    assert [p["step"] for p in record["cut"]["humanoid"]["o2v"]["seed_0"]["curve"]] == [0, 5]
    assert brax_scale.longest_run_s(record, "humanoid") == 400.0
    # a cut curve says how long a run takes on its own card at its steps, nowhere else
    here, steps = record["devices"]["humanoid"], brax_scale.parse_steps([])
    assert brax_scale.load(out, here, steps)["cut"] == record["cut"]
    assert brax_scale.load(out, "another card", steps)["cut"] == {}
    assert brax_scale.load(out, here, dict(steps, humanoid=10))["cut"] == {}
    readme = tmp_path / "README.md"
    readme.write_text("<!-- RESULTS:brax_scale -->\n<!-- /RESULTS:brax_scale -->\n")
    brax_scale.report(record, readme)
    assert "humanoid o2v seed_0 at 0.0M steps (eval 12, 400 s)" in readme.read_text()
    # the next call knows the run takes over 400 s: with 300 s of budget it starts nothing
    capsys.readouterr()
    assert brax_scale.main(argv + ["--budget-s", "300"]) == 0
    assert "stopping before humanoid o2v seed 0: a run of humanoid took up to 400s" in capsys.readouterr().out
    # a run that ends replaces its cut curve with its result
    monkeypatch.setattr(brax_scale, "run_one", lambda *a, on_point=None, **kw: (on_point(
        {"step": 0, "eval_return": 1.0, "wall_s": 1.0}), dict(_run(900.0, 5.0), wall_s=450.0))[1])
    assert brax_scale.main(argv) == 0
    record = json.loads(out.read_text())
    assert record["cut"] == {} and record["results"]["humanoid"]["o2v"]["seed_0"]["wall_s"] == 450.0


def test_brax_scale_report_table(tmp_path):
    from experiments import brax_scale

    readme = tmp_path / "README.md"
    readme.write_text("head\n<!-- RESULTS:brax_scale -->\nold\n<!-- /RESULTS:brax_scale -->\ntail\n")
    results = {"ant": {"o2v": {"seed_0": _run(1000.0, 5.0), "seed_1": _run(3000.0, 7.0)},
                       "brax": {"seed_0": _run(4000.0, 900_000.0)}}}
    record = {"device": "H100", "steps": {"ant": 60}, "results": results}
    brax_scale.save(record, tmp_path / "r.json")
    brax_scale.report(record, readme)
    text = readme.read_text()
    assert "| ant | H100 | 60 | 2000 ± 1000 (2) |  | 4000 (1) | 6 |  | 900,000 |" in text
    assert "Controls and ablations" not in text  # none run: no table
    with_control = dict(record, results=dict(ant=dict(results["ant"], ppo_gpu={"seed_0": _run(1500.0, 8.0)})))
    brax_scale.save(with_control, tmp_path / "r.json")
    brax_scale.report(with_control, readme, tmp_path / "control_plots")  # its curve drawn dashed beside the agents'
    assert "| ant | ppo_gpu | 1500 (1) | 8 |" in readme.read_text()
    assert (tmp_path / "control_plots" / "brax_scale_curves.png").stat().st_size > 1000
    brax_scale.report(record, readme)
    text = readme.read_text()
    assert text.startswith("head\n") and text.endswith("tail\n") and "old" not in text
    assert "brax_scale_curves.png" not in text  # no plots_dir, no plot
    assert "Last eval (seed 0's step; the budget rounded up to whole iterations): ant o2v 0.0M, ant brax 0.0M." in text

    # the curve is the seeds' mean at each shared point; a seed cut short shortens it
    short = {"curve": [{"step": 0, "eval_return": 4.0}]}
    assert brax_scale.curve_means(results["ant"]["o2v"]) == ([0, 10], [0.0, 2000.0])
    assert brax_scale.curve_means({"a": _run(1000.0, 1.0), "b": short}) == ([0], [2.0])
    brax_scale.report(record, readme, tmp_path / "plots")
    assert (tmp_path / "plots" / "brax_scale_curves.png").stat().st_size > 1000
    assert "![eval return against steps, mean over seeds](results/brax_scale_curves.png)" in readme.read_text()


def test_mujoco_1m_report_names_each_tasks_device(tmp_path):
    """Rows measured on different machines share one table: each row says where it ran, and
    the O2V/PPO ratio is that of the two means."""
    from experiments import mujoco_1m

    def pair(task, algo, device, finals):
        return {"task": task, "algo": algo, "device": device, "final_return": finals, "eval_return": finals,
                "steps_to_90pct": [None] * len(finals), "params": 10,
                "curve": {"step": [10 ** 6], "return_per_seed": [[f] for f in finals]}}

    record = {"pairs": {"swimmer/o2v": pair("swimmer", "o2v", "cpu", [60.0, 40.0]),
                        "swimmer/ppo": pair("swimmer", "ppo", "cpu", [40.0, 40.0]),
                        "halfcheetah/o2v": pair("halfcheetah", "o2v", "NVIDIA H200", [2000.0]),
                        "reacher/ppo": pair("reacher", "ppo", "cpu", [-10.0])},  # a task without O2V
              "param_counts": {}}
    mujoco_1m.save(record, tmp_path / "r.json")
    readme = tmp_path / "README.md"
    mujoco_1m.report(record, readme, tmp_path)
    lines = {line.split(" | ")[0]: line for line in readme.read_text().splitlines() if line.startswith("| ")}
    assert lines["| swimmer"].endswith("| 1.25 | 1.42 | cpu |")
    assert lines["| halfcheetah"].endswith("| — | 1.21 | NVIDIA H200 |")
    assert lines["| reacher"].startswith("| reacher |  | -10.0 ± — (1) |")
    assert record["device"] == "NVIDIA H200, cpu"


def test_mujoco_1m_set_runs_an_ablation_beside_the_protocol_row_not_in_its_place(tmp_path, monkeypatch):
    """`--set FIELD=VALUE` trains the protocol's config with that change, into its own run
    directory, and files the result under `ablations`; the protocol's row stays, and the
    report lists the ablation beside it."""
    from experiments import mujoco_1m

    seen = {}

    def fake_run_pair(task, algo, args, runs_dir):
        seen["config"] = mujoco_1m.pair_config(task, algo, args)
        seen["dir"] = mujoco_1m.run_dir(runs_dir, task, algo, tuple(args.set))
        return {"task": task, "algo": algo, "seeds": args.seeds, "steps": args.steps, "device": "cpu",
                "final_return": [30.0, 50.0], "eval_return": [60.0, 60.0], "steps_to_90pct": [None, None],
                "params": 10, "curve": {"step": [args.steps], "return_per_seed": [[30.0], [50.0]]}, "wall_s": 1.0,
                "sps_train": 1.0, "set": sorted(args.set), "o2v_init": "orthogonal"}

    protocol_row = {"task": "hopper", "algo": "o2v", "seeds": 2, "steps": 10 ** 6, "device": "cpu", "o2v_init": "orthogonal",
                    "final_return": [10.0, 20.0], "eval_return": [15.0, 15.0], "steps_to_90pct": [None, None],
                    "params": 10, "curve": {"step": [10 ** 6], "return_per_seed": [[10.0], [20.0]]}}
    out = tmp_path / "m.json"
    out.write_text(json.dumps({"pairs": {"hopper/o2v": protocol_row}, "param_counts": {}}))
    monkeypatch.setattr(mujoco_1m, "run_pair", fake_run_pair)
    argv = ["--tasks", "hopper", "--algos", "o2v", "--seeds", "2", "--num-envs", "64", "--out", str(out),
            "--runs-dir", str(tmp_path / "runs"), "--set", "max_action_std=1", "--set", "num_epochs=5"]
    assert mujoco_1m.main(argv) == 0
    assert seen["config"].max_action_std == 1.0 and seen["config"].num_epochs == 5
    assert seen["config"].num_seeds == 2 and seen["config"].env == "hopper"
    assert seen["dir"] == tmp_path / "runs" / "hopper-o2v-max_action_std=1-num_epochs=5"
    record = json.loads(out.read_text())
    assert record["pairs"]["hopper/o2v"]["final_return"] == [10.0, 20.0]  # the protocol's row, untouched
    assert record["summary"]["hopper"]["o2v"]["mean"] == 15.0
    assert list(record["ablations"]) == ["hopper/o2v max_action_std=1 num_epochs=5"]
    table = (tmp_path / "m.md").read_text()
    assert "| hopper/o2v max_action_std=1 num_epochs=5 | 40.0 ± 10.0 (2) | 60.0 | 15.0 ± 5.0 (2) | cpu |" in table


def _row(task, algo, finals, **extra):
    return {"task": task, "algo": algo, "seeds": len(finals), "steps": 10 ** 6, "device": "cpu",
            "final_return": finals, "eval_return": finals, "steps_to_90pct": [None] * len(finals), "params": 10,
            "curve": {"step": [10 ** 6], "return_per_seed": [[f] for f in finals]}, **extra}


def test_promote_makes_the_new_init_rows_the_protocol_and_keeps_the_old_ones_as_ablations(tmp_path, capsys):
    """`--promote o2v_init=orthogonal` after the default changed: the orthogonal ablation becomes
    the task's O2V row, the LeCun row it replaces becomes the `o2v_init=lecun_normal` ablation,
    other algos stay, an older ablation gets its init in its key and is shown beside the row of
    that init, the init ablation beside the protocol row; a protocol row the default no longer
    describes is marked and is not taken as up to date."""
    from experiments import mujoco_1m
    from o2v_jax import presets

    lecun = _row("hopper", "o2v", [10.0, 20.0])  # written before rows recorded their init
    orth = _row("hopper", "o2v", [30.0, 50.0], set=["o2v_init=orthogonal"])
    old_dropout = _row("hopper", "o2v", [12.0, 12.0])  # the oldest rows name their change only in the key
    ppo = _row("hopper", "ppo", [40.0, 40.0])
    out = tmp_path / "m.json"
    out.write_text(json.dumps({"pairs": {"hopper/o2v": lecun, "hopper/ppo": ppo, "halfcheetah/o2v":
                                         _row("halfcheetah", "o2v", [7.0])},
                               "ablations": {"hopper/o2v o2v_init=orthogonal": orth,
                                             "hopper/o2v dropout=0.2": old_dropout}, "param_counts": {}}))
    config = replace(presets.paper("hopper", "o2v", 64), num_seeds=2)
    assert config.o2v_init == "orthogonal"
    assert not mujoco_1m.up_to_date(lecun, config, "cpu")  # the protocol's row is rerun, not skipped
    assert mujoco_1m.up_to_date(dict(lecun, o2v_init="orthogonal"), config, "cpu")
    assert mujoco_1m.up_to_date(ppo, replace(config, algo="ppo"), "cpu")

    assert mujoco_1m.main(["--out", str(out), "--promote", "o2v_init=orthogonal"]) == 0
    assert "promoted: hopper" in capsys.readouterr().out
    record = json.loads(out.read_text())
    new = record["pairs"]["hopper/o2v"]
    assert new["final_return"] == [30.0, 50.0] and new["o2v_init"] == "orthogonal" and "set" not in new
    assert record["pairs"]["hopper/ppo"] == ppo
    assert sorted(record["ablations"]) == ["hopper/o2v dropout=0.2 o2v_init=lecun_normal",
                                           "hopper/o2v o2v_init=lecun_normal"]
    assert record["ablations"]["hopper/o2v dropout=0.2 o2v_init=lecun_normal"]["set"] == [
        "dropout=0.2", "o2v_init=lecun_normal"]
    moved = record["ablations"]["hopper/o2v o2v_init=lecun_normal"]
    assert moved["final_return"] == [10.0, 20.0] and mujoco_1m.o2v_init_of(moved) == "lecun_normal"
    assert record["summary"]["hopper"]["o2v"]["mean"] == 40.0
    table = (tmp_path / "m.md").read_text()
    assert "| hopper/o2v o2v_init=lecun_normal | 15.0 ± 5.0 (2) | 15.0 | 40.0 ± 10.0 (2) | cpu |" in table
    # The older ablation sits beside the LeCun row it changed, not the new protocol row.
    assert "| hopper/o2v dropout=0.2 o2v_init=lecun_normal | 12.0 ± 0.0 (2) | 12.0 | 15.0 ± 5.0 (2) | cpu |" in table
    assert "| halfcheetah | 7.0 ± — (1) † |" in table and "| hopper | 40.0 ± 10.0 (2) | 40.0" in table

    assert mujoco_1m.main(["--out", str(out), "--promote", "dropout=0.2"]) == 2
    assert "only o2v_init" in capsys.readouterr().err
    # A rekeyed row that would land on a measured one is refused, not written over it.
    clash = {"pairs": {}, "ablations": {"hopper/o2v dropout=0.2": old_dropout,
                                        "hopper/o2v dropout=0.2 o2v_init=lecun_normal": lecun}}
    with pytest.raises(ValueError, match="overwrite"):
        mujoco_1m.promote(clash, "o2v_init=orthogonal")


def test_a_row_records_its_config_and_is_rerun_once_any_field_of_it_differs(tmp_path, monkeypatch):
    """The row `run_pair` writes holds its whole config: it answers the same call after a trip
    through JSON, and not one that differs in any field (a default that changed, a scalar
    hyperparameter, a width); a longer run answers a shorter call; a field added after the row was
    written takes its default. A row without a config (sessions 1-21) is judged by its O2V init."""
    import argparse

    import o2v_jax.evaluate
    from experiments import mujoco_1m

    monkeypatch.setattr(mujoco_1m, "train_or_resume", lambda config, out: (
        {"resumed_from_step": 0, "wall_time_s": 3.5, "compile_s": 1.0, "sps_train": 1.0, "versions": {"mujoco-mjx": "9.9"},
         "host": {"cpu": "Test CPU"}},
        [{"step": config.total_steps, "episode_return_per_seed": [1.0, 2.0], "episode_count_per_seed": [1, 1]}]))
    monkeypatch.setattr(o2v_jax.evaluate, "evaluate", lambda *a, **k: {"mean_return_per_seed": [1.0, 2.0]})
    monkeypatch.setattr(mujoco_1m, "count_params", lambda config: 10)
    args = argparse.Namespace(num_envs=64, seeds=2, steps=10 ** 6, set=[], eval_episodes=1)
    row = json.loads(json.dumps(mujoco_1m.run_pair("hopper", "ppo", args, tmp_path)))
    assert row["versions"] == {"mujoco-mjx": "9.9"} and row["host"] == {"cpu": "Test CPU"}
    assert row["train_wall_s"] == 3.5  # the run's own wall over all its parts, not this call's
    assert mujoco_1m.provenance_record({"compile_s": 1.0}) == {}  # a run from before session 27
    config = mujoco_1m.pair_config("hopper", "ppo", args)
    assert row["config"]["obs_clip"] == 10.0 and row["config"]["hparams"]["discount"] == 0.99
    assert mujoco_1m.up_to_date(row, config, "cpu")
    assert not mujoco_1m.up_to_date(row, replace(config, obs_clip=5.0), "cpu")
    assert not mujoco_1m.up_to_date(row, replace(config, hparams=config.hparams.replace(discount=0.97)), "cpu")
    assert not mujoco_1m.up_to_date(row, replace(config, hidden=(32, 32)), "cpu")
    assert mujoco_1m.up_to_date(row, replace(config, total_steps=config.total_steps // 2), "cpu")
    assert not mujoco_1m.up_to_date(row, replace(config, total_steps=2 * config.total_steps), "cpu")
    older = json.loads(json.dumps(row))
    del older["config"]["update_carry"]
    assert mujoco_1m.up_to_date(older, config, "cpu")
    assert not mujoco_1m.up_to_date(older, replace(config, update_carry="tree"), "cpu")
    del older["config"]
    assert mujoco_1m.up_to_date(older, replace(config, obs_clip=5.0), "cpu")  # all it knows is its (absent) init
    o2v = replace(config, algo="o2v")
    assert not mujoco_1m.up_to_date(dict(older, algo="o2v"), o2v, "cpu")  # a LeCun row: rerun
    assert mujoco_1m.up_to_date(dict(older, algo="o2v", o2v_init="orthogonal"), o2v, "cpu")


@pytest.mark.parametrize("change, message", [("nope=1", "--set takes FIELD=VALUE"),
                                              ("max_action_std=-1", "max_action_std must be >= 0"),
                                              ("num_epochs=many", "--set num_epochs takes int")])
def test_mujoco_1m_rejects_a_bad_ablation_change_before_any_compile(change, message, tmp_path, monkeypatch, capsys):
    from experiments import mujoco_1m

    monkeypatch.setattr(mujoco_1m, "run_pair", lambda *a: pytest.fail("must not train"))
    argv = ["--tasks", "hopper", "--algos", "o2v", "--out", str(tmp_path / "m.json"), "--set", change]
    assert mujoco_1m.main(argv) == 2
    assert message in capsys.readouterr().err


def test_merge_adds_side_files_pairs_and_refuses_missing_files(tmp_path, capsys):
    """A GPU call's or a second job's --out merges into the results: its pairs replace those of
    the same key, the others stay, and summary and device are rebuilt."""
    from experiments import mujoco_1m, transfer

    def m1m_pair(task, algo, device, finals):
        return {"task": task, "algo": algo, "device": device, "final_return": finals, "eval_return": finals,
                "steps_to_90pct": [None], "params": 10, "curve": {"step": [10 ** 6], "return_per_seed": [finals]}}

    main, side = tmp_path / "m.json", tmp_path / "side.json"
    main.write_text(json.dumps({"pairs": {"swimmer/o2v": m1m_pair("swimmer", "o2v", "cpu", [50.0]),
                                          "ant/o2v": m1m_pair("ant", "o2v", "cpu", [1.0])}, "param_counts": {}}))
    side.write_text(json.dumps({"pairs": {"ant/o2v": m1m_pair("ant", "o2v", "NVIDIA H200", [900.0])},
                                "param_counts": {"ant": {"o2v": 30}}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(main)]) == 0
    merged = json.loads(main.read_text())
    assert merged["summary"]["ant"]["o2v"]["mean"] == 900.0 and merged["summary"]["swimmer"]["o2v"]["mean"] == 50.0
    assert merged["device"] == "NVIDIA H200, cpu" and merged["param_counts"] == {"ant": {"o2v": 30}}
    assert mujoco_1m.main(["--merge", str(tmp_path / "nope.json"), "--out", str(main)]) == 2
    assert "no such file" in capsys.readouterr().err

    def tr_pair(device, t1, t2):
        return {"pair": "fish", "algo": "ppo", "device": device, "task1_return": [t1], "task2_return": [t2],
                "freeze_embeddings": False, "max_action_std": 0.0, "seeds": 1,
                "curve": {"step": [1], "return_per_seed": [[t2]]}}

    out, side = tmp_path / "t.json", tmp_path / "tside.json"
    side.write_text(json.dumps({"pairs": {"fish/ppo": tr_pair("cpu", 500.0, 400.0)}}))
    assert transfer.main(["--merge", str(side), "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["summary"]["fish"]["ppo"]["task2"] == 400.0 and record["device"] == "cpu"
    assert transfer.main(["--merge", str(tmp_path / "nope.json"), "--out", str(out)]) == 2


def test_write_section_replaces_only_between_its_markers(tmp_path):
    from experiments.mujoco_1m import write_section

    readme = tmp_path / "README.md"
    readme.write_text("intro\n<!-- RESULTS:a -->\nold\n<!-- /RESULTS:a -->\noutro\n")
    write_section(readme, "a", "new table")
    assert readme.read_text() == "intro\n<!-- RESULTS:a -->\nnew table\n<!-- /RESULTS:a -->\noutro\n"
    write_section(readme, "b", "other")  # missing markers are appended
    assert readme.read_text().endswith("outro\n\n<!-- RESULTS:b -->\nother\n<!-- /RESULTS:b -->\n")


def test_mean_curve_skips_points_without_episodes():
    from experiments.mujoco_1m import mean_curve

    steps, mean = mean_curve({"step": [1, 2, 3], "return_per_seed": [[1.0, None, 3.0], [3.0, None, None]]})
    np.testing.assert_array_equal(steps, [1, 3])
    np.testing.assert_array_equal(mean, [2.0, 3.0])


def test_transfer_summary_and_report_table():
    from experiments.transfer import report, summarize

    row = {"freeze_embeddings": False, "device": "cpu"}
    pairs = {"cartpole/o2v": dict(row, pair="cartpole", algo="o2v", seeds=2, o2v_init="orthogonal",
                                  task1_return=[800.0, 900.0], task2_return=[100.0, 300.0]),
             "cartpole/o2v+frozen": dict(row, pair="cartpole", algo="o2v", freeze_embeddings=True, seeds=1,
                                         task1_return=[850.0], task2_return=[50.0]),
             "cartpole/o2v+std1": dict(row, pair="cartpole", algo="o2v", max_action_std=1.0, seeds=1, o2v_init="orthogonal",
                                       task1_return=[700.0], task2_return=[600.0]),
             "fish/dac": dict(row, pair="fish", algo="dac", seeds=1, num_envs=64,
                              task1_return=[500.0], task2_return=[400.0]),
             "fish/dac@gpu": dict(row, pair="fish", algo="dac", seeds=2, num_envs=256, device="NVIDIA H100",
                                  task1_return=[600.0, 700.0], task2_return=[500.0, 500.0])}
    summary = summarize(pairs)
    assert summary["cartpole"]["o2v"]["task1"] == 850.0 and summary["cartpole"]["o2v"]["task2_se"] == 100.0
    assert summary["cartpole"]["o2v+lecun+frozen"]["n"] == 1  # no o2v_init: a LeCun row, named so
    assert summary["cartpole"]["o2v+std1"]["task2"] == 600.0  # a capped-std run is its own row
    assert summary["fish"]["dac@gpu"]["task1"] == 650.0 and summary["fish"]["dac"]["task1"] == 500.0
    assert summary["cartpole"]["o2v+std1"]["algo"] == "o2v"  # the authors' column is looked up by it
    table = report({"device": "cpu", "pairs": pairs})
    assert "| cartpole | o2v | 850.0 -> 200.0 ± 100.0 (n=2) | cpu | 857.9 -> 966.2 |" in table
    # A row from before the orthogonal default (no o2v_init) is named so, and the name explained.
    assert "| cartpole | o2v+lecun+frozen | 850.0 -> 50.0 ± — (n=1) | cpu |" in table and "`+lecun`: O2V with Flax's" in table
    assert "| cartpole | o2v+std1 | 700.0 -> 600.0 ± — (n=1) | cpu | 857.9 -> 966.2 |" in table
    assert "| fish | dac | 500.0 -> 400.0 ± — (n=1, 64 envs) | cpu | 670.5 -> 503.9 |" in table  # envs per seed shown
    assert "| fish | dac@gpu | 650.0 -> 500.0 ± 0.0 (n=2, 256 envs) | NVIDIA H100 | 670.5 -> 503.9 |" in table


def test_transfer_merge_keeps_cpu_rows_beside_gpu_rows_of_the_same_pair(tmp_path):
    """A GPU side file keyed the old way ('cartpole/ppo') must not replace the CPU row."""
    import json

    from experiments.transfer import main

    def row(device, seeds, task2):
        return {"pair": "cartpole", "algo": "ppo", "freeze_embeddings": False, "device": device, "seeds": seeds,
                "num_envs": 64 if device == "cpu" else 256, "steps_per_task": 10, "task1_return": [1.0] * seeds,
                "task2_return": [task2] * seeds, "curve": {"step": [10], "return_per_seed": [[1.0]] * seeds}}

    out, side = tmp_path / "t.json", tmp_path / "side.json"
    out.write_text(json.dumps({"pairs": {"cartpole/ppo": row("cpu", 5, 670.0)}}))
    side.write_text(json.dumps({"pairs": {"cartpole/ppo": row("NVIDIA H100 80GB HBM3", 10, 400.0)}}))
    assert main(["--out", str(out), "--merge", str(side)]) == 0
    merged = json.loads(out.read_text())
    assert set(merged["pairs"]) == {"cartpole/ppo", "cartpole/ppo@gpu"}
    assert merged["summary"]["cartpole"]["ppo"]["task2"] == 670.0
    assert merged["summary"]["cartpole"]["ppo@gpu"] == {"algo": "ppo", "task1": 1.0, "task2": 400.0, "task2_se": 0.0, "n": 10,
                                                         "num_envs": 256, "device": "NVIDIA H100 80GB HBM3",
                                                         "task1_early_step": None, "task2_early_step": None}
    assert merged["device"] == "NVIDIA H100 80GB HBM3, cpu"
    assert main(["--out", str(out), "--merge", str(tmp_path / "missing.json")]) == 2

    # An orthogonal O2V rerun keyed 'cartpole/o2v' keeps the LeCun row it would have replaced,
    # which moves to 'cartpole/o2v+lecun'; the stored summary names the init of each.
    lecun = dict(row("cpu", 5, 900.0), algo="o2v")  # written before rows recorded their init
    out.write_text(json.dumps({"pairs": {"cartpole/o2v": lecun}}))
    side.write_text(json.dumps({"pairs": {"cartpole/o2v": dict(row("cpu", 5, 950.0), algo="o2v",
                                                               o2v_init="orthogonal")}}))
    assert main(["--out", str(out), "--merge", str(side)]) == 0
    merged = json.loads(out.read_text())
    assert set(merged["pairs"]) == {"cartpole/o2v", "cartpole/o2v+lecun"}
    assert merged["summary"]["cartpole"]["o2v"]["task2"] == 950.0
    assert merged["summary"]["cartpole"]["o2v+lecun"]["o2v_init"] == "lecun_normal"


def test_a_transfer_row_is_up_to_date_only_at_the_same_switch_step_envs_and_config():
    """transfer.py skips a pair through mujoco_1m's `up_to_date`: a transfer row answers a call
    with the same device, seeds, envs, config and switch step; a longer first task is another
    experiment (not a longer run), even for a row without a config (sessions 1-21)."""
    import argparse

    from experiments.mujoco_1m import config_record, up_to_date
    from experiments.transfer import transfer_config

    args = argparse.Namespace(num_envs=64, seeds=5, steps_per_task=10 ** 6, freeze_embeddings=False, max_action_std=0.0)
    config = transfer_config("cartpole", "ppo", args)
    # the run switches at the first whole chunk (4 iterations x 8192 steps) from 1M: 31 x 32,768
    assert config.switch_step == 1_015_808
    row = dict(config_record(config), pair="cartpole", algo="ppo", device="cpu", seeds=5, num_envs=64,
               steps_per_task=1_015_808)  # what run_pair records: the run's own switch step
    assert up_to_date(row, config, "cpu")
    assert not up_to_date(dict(row, steps_per_task=10 ** 6), config, "cpu")  # another switch step
    assert not up_to_date(row, config, "NVIDIA H100")
    assert not up_to_date(dict(row, seeds=10), config, "cpu")
    assert not up_to_date(dict(row, num_envs=128), config, "cpu")
    longer = transfer_config("cartpole", "ppo", argparse.Namespace(**dict(vars(args), steps_per_task=2 * 10 ** 6)))
    shorter = transfer_config("cartpole", "ppo", argparse.Namespace(**dict(vars(args), steps_per_task=10 ** 5)))
    assert not up_to_date(row, longer, "cpu") and not up_to_date(row, shorter, "cpu")
    capped = transfer_config("cartpole", "ppo", argparse.Namespace(**dict(vars(args), max_action_std=1.0)))
    assert not up_to_date(row, capped, "cpu")
    legacy = {k: v for k, v in row.items() if k != "config"}
    assert up_to_date(legacy, config, "cpu") and not up_to_date(legacy, shorter, "cpu")


def test_transfer_cli_rejects_envs_that_do_not_divide_the_update_before_any_compile(capsys):
    from experiments.transfer import main

    assert main(["--pairs", "cartpole", "--algos", "ppo", "--num-envs", "100", "--out", "/nonexistent/t.json"]) == 2
    assert "--num-envs must divide 8192" in capsys.readouterr().err
    from experiments.mujoco_1m import main as mujoco_1m_main

    # The same check in the MuJoCo script (0 used to raise ZeroDivisionError there).
    assert mujoco_1m_main(["--tasks", "hopper", "--algos", "ppo", "--num-envs", "0", "--out", "/nonexistent/m.json"]) == 2
    assert "--num-envs must divide 8192" in capsys.readouterr().err


def test_transfer_cli_rejects_a_negative_std_cap_before_any_compile(capsys):
    from experiments.transfer import main

    assert main(["--pairs", "cartpole", "--algos", "ppo", "--max-action-std", "-1", "--out", "/nonexistent/t.json"]) == 2
    assert "max_action_std must be >= 0" in capsys.readouterr().err


def test_experiment_runs_resume_a_cut_off_run_of_the_same_config_and_redo_any_other(tmp_path, monkeypatch):
    """A time limit's SIGTERM leaves a checkpoint; the next call of the same pair continues
    from it (what a GPU call that ran out of time needs), a changed config starts afresh."""
    import signal
    from dataclasses import replace

    import pytest

    from experiments.mujoco_1m import resumable, train_or_resume
    from o2v_jax import run
    from o2v_jax.presets import preset

    config = replace(preset("point_goals", accelerator=False), algo="ppo", num_envs=8, unroll_length=8,
                     num_minibatches=2, num_epochs=1, total_steps=8 * 8 * 2 * 3, iterations_per_chunk=2,
                     hidden=(8,), critic_hidden=(8,))
    out = tmp_path / "point_goals-ppo"
    with monkeypatch.context() as m:  # as if SIGTERM had arrived during the first chunk
        m.setattr(run._StopFlag, "__init__", lambda self: setattr(self, "signum", signal.SIGTERM))
        with pytest.raises(run.RunInterrupted):
            train_or_resume(config, out)
    assert resumable(config, out) and not resumable(replace(config, num_epochs=2), out)
    summary, records = train_or_resume(config, out)
    assert summary["resumed_from_step"] == 128 and [r["step"] for r in records] == [128, 256, 384]
    walls = [r["wall_time_s"] for r in records] + [summary["wall_time_s"]]  # the rows' train_wall_s
    assert walls == sorted(walls) and walls[0] > 0, "the training wall must carry over the cut"
    other = replace(config, num_epochs=2)
    summary, records = train_or_resume(other, out)  # not this run's config: redone from scratch
    assert summary["resumed_from_step"] == 0 and [r["step"] for r in records] == [128, 256, 384]
    assert not resumable(config, tmp_path / "nothing-here")


@pytest.mark.parametrize("script", ["mujoco_1m", "transfer"])
def test_a_pair_cut_off_by_a_signal_exits_128_plus_signal_and_says_the_command_resumes(script, tmp_path,
                                                                                        monkeypatch, capsys):
    import importlib
    import signal

    from o2v_jax.run import RunInterrupted

    module = importlib.import_module(f"experiments.{script}")

    def interrupted(*args, **kwargs):
        raise RunInterrupted(signal.SIGTERM, 4096, tmp_path / "run")

    monkeypatch.setattr(module, "run_pair", interrupted)
    argv = ["--tasks", "hopper"] if script == "mujoco_1m" else ["--pairs", "cartpole"]
    assert module.main(argv + ["--algos", "ppo", "--seeds", "1", "--out", str(tmp_path / "r.json")]) == 128 + 15
    err = capsys.readouterr().err
    assert "SIGTERM at step 4,096: checkpoint written" in err and "The same command resumes it" in err
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("script", ["mujoco_1m", "transfer"])
def test_a_pair_that_goes_non_finite_exits_3_with_one_error_line(script, tmp_path, monkeypatch, capsys):
    import importlib

    from o2v_jax.run import NonFiniteError

    module = importlib.import_module(f"experiments.{script}")

    def diverged(*args, **kwargs):
        raise NonFiniteError("the physics diverged at step 32,768 (seed 0); no checkpoint was written")

    monkeypatch.setattr(module, "run_pair", diverged)
    argv = ["--tasks", "hopper"] if script == "mujoco_1m" else ["--pairs", "cartpole"]
    assert module.main(argv + ["--algos", "ppo", "--seeds", "1", "--out", str(tmp_path / "r.json")]) == 3
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "physics diverged at step 32,768" in err and err.count("\n") == 0, err
    assert not (tmp_path / "r.json").exists()


def test_todo_lists_the_pairs_without_a_row_of_the_protocol_and_why(tmp_path, capsys):
    """--todo names each (task, algo) pair that has no row, too few seeds or steps, or a config the
    protocol no longer trains (its differing fields); a row of the protocol at either device's
    envs per seed answers its pair. Nothing trains."""
    from experiments import mujoco_1m
    from o2v_jax import presets
    from o2v_jax.config import to_dict

    def row(task, algo, num_envs=64, seeds=10, steps=10 ** 6, **changes):
        config = replace(presets.paper(task, algo, num_envs), num_seeds=seeds, **changes)
        return {"task": task, "algo": algo, "seeds": seeds, "steps": steps, "num_envs": num_envs,
                "device": "cpu", "config": to_dict(config), **mujoco_1m.init_record(config)}

    lr = replace(presets.paper("ant", "dac", 64).hparams, learning_rate=1e-3)
    pairs = {"hopper/o2v": row("hopper", "o2v"), "hopper/ppo": row("hopper", "ppo", num_envs=256),
             "hopper/dac": row("hopper", "dac", seeds=5), "ant/ppo": row("ant", "ppo", steps=500_000),
             "ant/dac": row("ant", "dac", hparams=lr),
             "ant/o2v": {"task": "ant", "algo": "o2v", "seeds": 10, "steps": 10 ** 6, "device": "gpu"}}  # pre-config, LeCun
    out = tmp_path / "m.json"
    out.write_text(json.dumps({"pairs": pairs, "param_counts": {}}))
    missing = mujoco_1m.todo(json.loads(out.read_text()), ["hopper", "ant"], ["o2v", "ppo", "dac"], 10, 10 ** 6)
    assert {f"{m['task']}/{m['algo']}": m["why"] for m in missing} == {
        "hopper/dac": "5 of 10 seeds", "ant/o2v": "config differs: o2v_init",
        "ant/ppo": "500,000 of 1,000,000 steps", "ant/dac": "config differs: hparams.learning_rate"}
    assert mujoco_1m.main(["--todo", "--tasks", "hopper", "ant", "--algos", "o2v", "ppo", "dac",
                           "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    # the 5-seed row is extended by seeds 5-9, the others trained whole
    assert "--tasks hopper --algos dac --first-seed 5 --seeds 5" in printed
    assert "--tasks ant --algos o2v ppo dac --seeds 10" in printed
    assert mujoco_1m.todo({"pairs": {}}, ["hopper"], ["ppo"], 10, 10 ** 6) == [
        {"key": "hopper/ppo", "task": "hopper", "algo": "ppo", "why": "no row"}]
    # A row from before configs were recorded predates the episode stagger too: at 256 envs, where
    # the protocol now staggers, it is stale; at 64, where it does not, it answers its pair.
    old = {"seeds": 10, "steps": 10 ** 6, "device": "NVIDIA H200"}
    configless = {"ant/ppoc": dict(old, task="ant", algo="ppoc", num_envs=256),
                  "ant/ahp": dict(old, task="ant", algo="ahp", num_envs=64)}
    assert [(m["key"], m["why"]) for m in mujoco_1m.todo({"pairs": configless}, ["ant"], ["ppoc", "ahp"], 10, 10 ** 6)] == [
        ("ant/ppoc", "config differs: stagger_episodes")]


def test_first_seed_rows_extend_the_row_of_the_seeds_before_them(tmp_path, monkeypatch, capsys):
    """A row of seeds N.. (`--first-seed N`) trains in its own run directory and, on --merge or
    in --out, is appended to the pair's row of seeds 0..N-1: per-seed lists and curves joined,
    walls summed, each part's provenance kept. A row it cannot extend (no row, another seed
    count, config, envs) is an error that changes nothing, and in a training call it comes
    before any training."""
    import argparse

    import o2v_jax.evaluate
    from experiments import mujoco_1m

    dirs = []

    def fake_train(config, out):
        dirs.append(out.name)
        returns = [float(config.first_seed + s) for s in range(config.num_seeds)]
        return ({"resumed_from_step": 0, "wall_time_s": 3.0, "compile_s": 1.0, "sps_train": 1.0,
                 "host": {"cpu": f"CPU {config.first_seed}"}},
                [{"step": config.total_steps, "episode_return_per_seed": returns, "episode_count_per_seed": [1, 1]}])

    monkeypatch.setattr(mujoco_1m, "train_or_resume", fake_train)
    monkeypatch.setattr(o2v_jax.evaluate, "evaluate", lambda out, **k: {"mean_return_per_seed": [10.0, 20.0]})
    monkeypatch.setattr(mujoco_1m, "count_params", lambda config: 10)

    def row(first_seed, **changes):
        args = argparse.Namespace(num_envs=64, seeds=2, first_seed=first_seed, steps=10 ** 6, set=[], eval_episodes=1)
        return json.loads(json.dumps(dict(mujoco_1m.run_pair("hopper", "ppo", args, tmp_path), **changes)))

    early, late = row(0), row(2)
    assert dirs == ["hopper-ppo", "hopper-ppo-first_seed=2"] and late["first_seed"] == 2 and "first_seed" not in early
    both = mujoco_1m.extend_row(early, late)
    assert both["seeds"] == 4 and both["final_return"] == [0.0, 1.0, 2.0, 3.0]
    assert both["eval_return"] == [10.0, 20.0, 10.0, 20.0] and len(both["curve"]["return_per_seed"]) == 4
    assert [(p["first_seed"], p["seeds"], p["host"]["cpu"]) for p in both["parts"]] == [(0, 2, "CPU 0"), (2, 2, "CPU 2")]
    assert both["wall_s"] == early["wall_s"] + late["wall_s"] and both["train_wall_s"] == 6.0
    four = argparse.Namespace(num_envs=64, seeds=4, steps=10 ** 6, set=[])
    assert mujoco_1m.stale_fields(both, mujoco_1m.pair_config("hopper", "ppo", four)) == []
    assert mujoco_1m.extend_row(both, dict(row(4), seeds=2))["parts"][-1]["first_seed"] == 4  # a third part
    with pytest.raises(ValueError, match="have a row of 2 seeds"):
        mujoco_1m.extend_row(late, late)  # seeds 2-3 are not the row of seeds 0-1
    table = {"k": late}
    mujoco_1m.put_row(table, "k", late)  # a rerun of the same seeds replaces them
    assert table["k"]["seeds"] == 2
    lr = dict(late, config=dict(late["config"], hparams=dict(late["config"]["hparams"], learning_rate=1.0)))
    for old, new, message in [(None, late, "the results have no row"), (early, row(3), "have a row of 2 seeds"),
                              (early, dict(late, num_envs=128), "differ in num_envs"),
                              (early, lr, "configs differ in hparams.learning_rate")]:
        with pytest.raises(ValueError, match=message):
            mujoco_1m.extend_row(old, new)

    main, side = tmp_path / "m.json", tmp_path / "side.json"
    main.write_text(json.dumps({"pairs": {"hopper/ppo": early}, "param_counts": {}}))
    side.write_text(json.dumps({"pairs": {"hopper/ppo": row(3)}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(main)]) == 2
    assert "nothing merged" in capsys.readouterr().err
    assert json.loads(main.read_text())["pairs"]["hopper/ppo"]["seeds"] == 2
    side.write_text(json.dumps({"pairs": {"hopper/ppo": late}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(main)]) == 0
    merged = json.loads(main.read_text())
    assert merged["pairs"]["hopper/ppo"]["seeds"] == 4 and merged["summary"]["hopper"]["ppo"]["mean"] == 1.5
    record = {"pairs": {}, "ablations": {"hopper/ppo x=1": early}}
    mujoco_1m.merge(record, {"ablations": {"hopper/ppo x=1": late}})  # an ablation's row extends the same way
    assert record["ablations"]["hopper/ppo x=1"]["seeds"] == 4 and record["pairs"] == {}

    monkeypatch.setattr(mujoco_1m, "run_pair", lambda *a: pytest.fail("must not train"))
    argv = ["--tasks", "hopper", "--algos", "ppo", "--num-envs", "64", "--out", str(main)]
    assert mujoco_1m.main(argv + ["--first-seed", "2", "--seeds", "2"]) == 2  # the row has 4 seeds now
    assert "hopper/ppo: seeds from 2 on extend a row of 2 seeds; the results have a row of 4 seeds" in capsys.readouterr().err
    monkeypatch.setattr(mujoco_1m, "run_pair", lambda *a: late if a[2].first_seed == 2 else pytest.fail("seeds 0-1"))
    main.write_text(json.dumps({"pairs": {"hopper/ppo": early}, "param_counts": {}}))
    assert mujoco_1m.main(argv + ["--first-seed", "2", "--seeds", "2"]) == 0  # extends the row in --out
    assert json.loads(main.read_text())["pairs"]["hopper/ppo"]["final_return"] == [0.0, 1.0, 2.0, 3.0]
    # a row of 2 seeds that itself starts at seed 1 cannot take seeds 2.. either: refused before training
    monkeypatch.setattr(mujoco_1m, "run_pair", lambda *a: pytest.fail("must not train"))
    main.write_text(json.dumps({"pairs": {"hopper/ppo": dict(early, first_seed=1)}, "param_counts": {}}))
    assert mujoco_1m.main(argv + ["--first-seed", "2", "--seeds", "2"]) == 2
    assert "the results have a row of 2 seeds from seed 1" in capsys.readouterr().err
    # a row that ran on another device, or trained another config, fails extend_row after training: refused before
    # (the GPU's protocol row is 256 envs per seed, so it holds the key a CPU call of 64 extends)
    gpu = dict(early, device="NVIDIA H200", num_envs=256)
    for base, message in [(gpu, "its row of 2 seeds ran on NVIDIA H200 and this call runs on cpu"),
                          (dict(early, config=dict(early["config"], hparams=lr["config"]["hparams"])),
                           "trained another config (it differs in hparams.learning_rate)")]:
        main.write_text(json.dumps({"pairs": {"hopper/ppo": base}, "param_counts": {}}))
        assert mujoco_1m.main(argv + ["--first-seed", "2", "--seeds", "2"]) == 2
        assert message in capsys.readouterr().err
        assert json.loads(main.read_text())["pairs"]["hopper/ppo"] == base
    # the commonest case: seeds 5.. on an H100 for a row an H200 ran
    config = mujoco_1m.pair_config("hopper", "ppo", argparse.Namespace(num_envs=64, seeds=2, first_seed=2, steps=10 ** 6,
                                                                      set=[]))
    assert "ran on NVIDIA H200" in mujoco_1m.extend_refusal("k", gpu, config, 2, "NVIDIA H100 80GB HBM3")
    assert mujoco_1m.extend_refusal("k", early, config, 2, "cpu") == ""


def test_transfer_first_seed_rows_extend_the_row_of_the_seeds_before_them(tmp_path, monkeypatch, capsys):
    """transfer.py's `--first-seed N` as mujoco_1m's: its own run directory, a row that joins the
    pair's row of seeds 0..N-1 (both tasks' per-seed returns and curves) in --out or on --merge, and
    a row it cannot extend refused with nothing changed (before any training in a training call)."""
    import argparse

    from experiments import transfer

    dirs = []

    def fake_train(config, out):
        dirs.append(out.name)
        seeds = range(config.first_seed, config.first_seed + config.num_seeds)
        at = config.transfer_at
        return ({"transfer": {"switch_step": at}, "resumed_from_step": 0, "wall_time_s": 3.0, "sps_train": 1.0,
                 "host": {"cpu": f"CPU {config.first_seed}"}},
                [_rec(at, [float(s) for s in seeds], [1] * config.num_seeds),
                 _rec(2 * at, [10.0 * s for s in seeds], [1] * config.num_seeds)])

    monkeypatch.setattr(transfer, "train_or_resume", fake_train)

    def row(first_seed, **changes):
        args = argparse.Namespace(num_envs=64, seeds=2, first_seed=first_seed, steps_per_task=65536,
                                  freeze_embeddings=False, max_action_std=changes.pop("max_action_std", 0.0),
                                  runs_dir=str(tmp_path))
        return json.loads(json.dumps(dict(transfer.run_pair("fish", "ppo", args), **changes)))

    early, late = row(0), row(2)
    assert dirs == ["fish-ppo", "fish-ppo-first_seed=2"] and late["first_seed"] == 2 and "first_seed" not in early
    record = {"pairs": {"fish/ppo": early}}
    transfer.merge(record, {"pairs": {"fish/ppo": late}})
    both = record["pairs"]["fish/ppo"]
    assert both["seeds"] == 4 and both["task1_return"] == [0.0, 1.0, 2.0, 3.0]
    assert both["task2_return"] == [0.0, 10.0, 20.0, 30.0] and len(both["curve"]["return_per_seed"]) == 4
    assert [(p["first_seed"], p["host"]["cpu"]) for p in both["parts"]] == [(0, "CPU 0"), (2, "CPU 2")]
    assert transfer.summarize(record["pairs"])["fish"]["ppo"]["n"] == 4
    # a capped row, or one of other envs per seed, is another row, with none here to extend
    for new, message in [(row(3), "have a row of 2 seeds"), (dict(late, num_envs=128), "fish/ppo[+]envs128: .* have no row"),
                         (row(2, max_action_std=1.0), "fish/ppo[+]std1: .* have no row")]:
        with pytest.raises(ValueError, match=message):
            transfer.merge({"pairs": {"fish/ppo": early}}, {"pairs": {"fish/ppo": new}})

    main, side = tmp_path / "t.json", tmp_path / "side.json"
    main.write_text(json.dumps({"pairs": {"fish/ppo": early}}))
    side.write_text(json.dumps({"pairs": {"fish/ppo": row(3)}}))
    assert transfer.main(["--merge", str(side), "--out", str(main)]) == 2
    assert "nothing merged" in capsys.readouterr().err
    assert json.loads(main.read_text())["pairs"]["fish/ppo"]["seeds"] == 2
    side.write_text(json.dumps({"pairs": {"fish/ppo": late}}))
    assert transfer.main(["--merge", str(side), "--out", str(main)]) == 0
    assert json.loads(main.read_text())["summary"]["fish"]["ppo"]["task2"] == 15.0

    argv = ["--pairs", "fish", "--algos", "ppo", "--num-envs", "64", "--steps-per-task", "65536", "--out", str(main),
            "--first-seed", "2", "--seeds", "2"]
    monkeypatch.setattr(transfer, "run_pair", lambda *a: pytest.fail("must not train"))
    assert transfer.main(argv) == 2  # the row has 4 seeds now
    assert "fish/ppo: seeds from 2 on extend a row of 2 seeds; the results have a row of 4 seeds" in capsys.readouterr().err
    monkeypatch.setattr(transfer, "run_pair", lambda pair, algo, args: late if args.first_seed == 2 else pytest.fail())
    main.write_text(json.dumps({"pairs": {"fish/ppo": early}}))
    assert transfer.main(argv) == 0  # extends the row in --out
    assert json.loads(main.read_text())["pairs"]["fish/ppo"]["task1_return"] == [0.0, 1.0, 2.0, 3.0]
    # nor one that switched task at another step (extend_row's curve test, made before training; a GPU's row is
    # keyed `@gpu`, so another device's row meets the check only GPU to GPU, as mujoco_1m's test checks)
    monkeypatch.setattr(transfer, "run_pair", lambda *a: pytest.fail("must not train"))
    base = dict(early, steps_per_task=2 * early["steps_per_task"])
    main.write_text(json.dumps({"pairs": {"fish/ppo": base}}))
    assert transfer.main(argv) == 2
    assert "fish/ppo: its row of 2 seeds ran other envs per seed or steps" in capsys.readouterr().err


def test_ablation_base_is_the_row_it_changed_one_thing_of():
    from experiments.mujoco_1m import ablation_base

    def row(*changes):
        return {"task": "t", "algo": "o2v", "set": list(changes), "final_return": [float(len(changes))]}

    capped, lecun = row("ls=8"), row("o2v_init=lecun_normal")
    record = {"pairs": {"t/o2v": row()}, "ablations": {"t/o2v ls=8": capped}}
    # no init-only row and no one-change-fewer row: the protocol row
    assert ablation_base(record, row("dropout=0.2")) is record["pairs"]["t/o2v"]
    # no init-only row, so the capped row the init changed
    assert ablation_base(record, row("o2v_init=lecun_normal", "ls=8")) is capped
    # a shape change on top of the cap sits beside the cap, whatever order --set gave
    assert ablation_base(record, row("unroll_length=32", "ls=8")) is capped
    # the init-only row wins where it exists (rows run before the orthogonal default)
    record["ablations"]["t/o2v o2v_init=lecun_normal"] = lecun
    assert ablation_base(record, row("ls=8", "o2v_init=lecun_normal")) is lecun
    # a pure init ablation's base stays the protocol row
    assert ablation_base(record, lecun) is record["pairs"]["t/o2v"]
    assert ablation_base({"pairs": {}}, row("x=1")) is None


def _fake_training(monkeypatch, module, dirs):
    """`module.train_or_resume` (mujoco_1m's) records the run directory it is given and returns a
    one-record run of the config's seeds; eval and parameter counts are stubbed too."""
    import o2v_jax.evaluate

    def fake_train(config, out):
        dirs.append(out.name)
        return ({"resumed_from_step": 0, "wall_time_s": 1.0, "compile_s": 0.5, "sps_train": 1.0},
                [{"step": config.total_steps, "episode_return_per_seed": [float(config.num_envs)] * config.num_seeds,
                  "episode_count_per_seed": [1] * config.num_seeds}])

    monkeypatch.setattr(module, "train_or_resume", fake_train)
    monkeypatch.setattr(o2v_jax.evaluate, "evaluate", lambda run, **k: {"mean_return_per_seed": [0.0, 0.0]})
    monkeypatch.setattr(module, "count_params", lambda config: 10)


def test_a_row_at_other_envs_per_seed_is_an_ablation_beside_the_protocol_row(tmp_path, monkeypatch, capsys):
    """A CPU call with --num-envs 256 (the GPU's split) neither replaces the CPU protocol's 64-env
    row nor resumes its run: it is the ablation `num_envs=256`, in its own run directory, and the
    same call finds it done. On a GPU 256 is the protocol. A file from before the envs were in the
    key gets its rows moved on load and on --merge, and --promote keeps the envs in the key."""
    from experiments import mujoco_1m

    assert mujoco_1m.shape_changes(256, "cpu") == ("num_envs=256",) and mujoco_1m.shape_changes(64, "cpu") == ()
    assert mujoco_1m.shape_changes(256, "NVIDIA H100 80GB HBM3") == ()
    assert mujoco_1m.shape_changes(64, "NVIDIA H200") == ("num_envs=64",)
    dirs = []
    _fake_training(monkeypatch, mujoco_1m, dirs)
    out = tmp_path / "m.json"
    argv = ["--tasks", "hopper", "--algos", "ppo", "--seeds", "2", "--out", str(out), "--runs-dir", str(tmp_path / "runs")]
    assert mujoco_1m.main(argv + ["--num-envs", "64"]) == 0
    assert mujoco_1m.main(argv + ["--num-envs", "256"]) == 0
    assert dirs == ["hopper-ppo", "hopper-ppo-num_envs=256"]
    record = json.loads(out.read_text())
    assert record["pairs"]["hopper/ppo"]["num_envs"] == 64 and record["pairs"]["hopper/ppo"]["final_return"] == [64.0] * 2
    wide = record["ablations"]["hopper/ppo num_envs=256"]
    assert wide["num_envs"] == 256 and wide["unroll_length"] == 32 and "set" not in wide
    assert record["summary"]["hopper"]["ppo"]["mean"] == 64.0  # the summary holds the protocol's row only
    capsys.readouterr()
    assert mujoco_1m.main(argv + ["--num-envs", "256"]) == 0 and len(dirs) == 2
    assert "hopper/ppo num_envs=256: already in" in capsys.readouterr().out
    assert mujoco_1m.main(argv + ["--num-envs", "256", "--set", "clip_eps=0.1"]) == 0
    assert dirs[-1] == "hopper-ppo-clip_eps=0.1-num_envs=256"
    assert json.loads(out.read_text())["ablations"]["hopper/ppo clip_eps=0.1 num_envs=256"]["set"] == ["clip_eps=0.1"]
    assert mujoco_1m.main(argv + ["--set", "num_envs=256"]) == 2
    assert "--num-envs N" in capsys.readouterr().err

    # a file from before session 49: the 256-env CPU row under the protocol's key
    protocol, old_wide = record["pairs"]["hopper/ppo"], dict(wide)
    legacy = tmp_path / "legacy.json"
    legacy.write_text(json.dumps({"pairs": {"hopper/ppo": old_wide}, "param_counts": {}}))
    loaded = mujoco_1m.load(legacy)
    assert loaded["pairs"] == {} and loaded["ablations"] == {"hopper/ppo num_envs=256": old_wide}
    merged = {"pairs": {"hopper/ppo": protocol}, "param_counts": {}}
    mujoco_1m.merge(merged, json.loads(legacy.read_text()))
    assert merged["pairs"]["hopper/ppo"] is protocol and merged["ablations"]["hopper/ppo num_envs=256"] == old_wide
    clash = {"pairs": {"hopper/ppo": old_wide}, "ablations": {"hopper/ppo num_envs=256": old_wide}}
    with pytest.raises(ValueError, match="both belong under 'hopper/ppo num_envs=256'"):
        mujoco_1m.keyed(clash)
    legacy.write_text(json.dumps(clash))
    assert mujoco_1m.main(["--report", "--out", str(legacy)]) == 2
    assert "both belong under" in capsys.readouterr().err
    legacy.write_text('{"pairs": ')  # cut off mid-write
    assert mujoco_1m.main(["--report", "--out", str(legacy)]) == 2
    assert "error:" in capsys.readouterr().err

    # --promote: a 256-env row of the new init is no protocol row, and an older ablation keeps its envs
    o2v = dict(old_wide, algo="o2v", set=["o2v_init=orthogonal"], o2v_init="orthogonal")
    lecun = dict(old_wide, algo="o2v", set=["dropout=0.2"], o2v_init="lecun_normal")
    record = {"pairs": {}, "ablations": {"hopper/o2v num_envs=256 o2v_init=orthogonal": o2v,
                                         "hopper/o2v dropout=0.2 num_envs=256": lecun}}
    assert mujoco_1m.promote(record, "o2v_init=orthogonal") == []
    assert record["pairs"] == {}
    assert sorted(record["ablations"]) == ["hopper/o2v dropout=0.2 num_envs=256 o2v_init=lecun_normal",
                                           "hopper/o2v num_envs=256 o2v_init=orthogonal"]
    assert record["ablations"]["hopper/o2v dropout=0.2 num_envs=256 o2v_init=lecun_normal"]["set"] == [
        "dropout=0.2", "o2v_init=lecun_normal"]
    # the wide capped row sits beside the capped row
    capped = dict(protocol, set=["solver_ls_iterations=8"])
    base = {"pairs": {"hopper/ppo": protocol}, "ablations": {"hopper/ppo solver_ls_iterations=8": capped}}
    assert mujoco_1m.ablation_base(base, dict(old_wide, set=["solver_ls_iterations=8"])) is capped


def test_a_transfer_row_at_other_envs_per_seed_is_its_own_row(tmp_path, capsys):
    """transfer.py's keys carry `+envsN` where the envs per seed is not the device's protocol,
    so an older file's 256-env CPU row moves beside the 64-env one; two rows for one key are an
    error, never a silent loss."""
    from experiments import transfer

    assert transfer.envs_tag(256, "cpu") == "+envs256" and transfer.envs_tag(64, "cpu") == ""
    assert transfer.envs_tag(256, "NVIDIA H100 80GB HBM3") == "" and transfer.envs_tag(None, "cpu") == ""
    row = {"pair": "fish", "algo": "ppo", "freeze_embeddings": False, "device": "cpu", "num_envs": 64}
    wide, gpu = dict(row, num_envs=256), dict(row, num_envs=256, device="NVIDIA H100 80GB HBM3")
    assert sorted(transfer.rekeyed({"a": row, "b": wide, "c": gpu})) == ["fish/ppo", "fish/ppo+envs256",
                                                                          "fish/ppo@gpu"]
    with pytest.raises(ValueError, match="both belong under 'fish/ppo'"):
        transfer.rekeyed({"a": row, "b": dict(row)})
    out = tmp_path / "t.json"
    out.write_text(json.dumps({"pairs": {"a": row, "b": dict(row)}}))
    assert transfer.main(["--report", "--out", str(out)]) == 2
    assert "both belong under" in capsys.readouterr().err


def test_transfer_todo_lists_what_each_device_kind_still_lacks(tmp_path, capsys):
    """`transfer --todo` judges the CPU rows or the `@gpu` ones: a pair with no protocol row (a
    `+lecun` O2V row is not one), fewer seeds (extended with --first-seed), or another config or
    switch step is listed, with one command per pair; a complete row is not."""
    import argparse

    from experiments import transfer
    from experiments.mujoco_1m import config_record

    def row(algo, device="cpu", seeds=10, **config_changes):
        envs = 64 if device == "cpu" else 256
        config = transfer.transfer_config("fish", algo, argparse.Namespace(
            num_envs=envs, seeds=seeds, steps_per_task=10 ** 6, freeze_embeddings=False, max_action_std=0.0))
        config = replace(config, **config_changes)
        return dict(config_record(config), pair="fish", algo=algo, device=device, seeds=seeds, num_envs=envs,
                    steps_per_task=config.switch_step, freeze_embeddings=False, max_action_std=0.0,
                    **({"o2v_init": config.o2v_init} if algo == "o2v" else {}))

    gpu, slower = "NVIDIA H100 80GB HBM3", row("dac")
    slower["config"]["hparams"]["learning_rate"] /= 2
    rows = [row("o2v", o2v_init="lecun_normal"), row("ppo", seeds=5), slower,
            row("ppo", gpu), dict(row("dac", gpu), steps_per_task=2 * 10 ** 6)]
    record = {"pairs": transfer.rekeyed({str(i): r for i, r in enumerate(rows)})}
    assert "fish/o2v+lecun" in record["pairs"] and "fish/ppo@gpu" in record["pairs"]
    cpu = {m["key"]: m for m in transfer.todo(record, ["fish"], ["o2v", "ppo", "dac"], 10, 10 ** 6, "cpu")}
    assert cpu["fish/o2v"]["why"] == "no row"
    assert cpu["fish/ppo"]["why"] == "5 of 10 seeds" and cpu["fish/ppo"]["first_seed"] == 5
    assert cpu["fish/dac"]["why"] == "config differs: hparams.learning_rate" and "first_seed" not in cpu["fish/dac"]
    on_gpu = {m["key"]: m["why"] for m in transfer.todo(record, ["fish"], ["o2v", "ppo", "dac"], 10, 10 ** 6, "gpu")}
    assert on_gpu == {"fish/o2v@gpu": "no row", "fish/dac@gpu": "switch at 2,000,000, not 1,015,808"}

    out = tmp_path / "t.json"
    out.write_text(json.dumps(record))
    assert transfer.main(["--todo", "--device", "cpu", "--pairs", "fish", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "python -m experiments.transfer --pairs fish --algos o2v dac --seeds 10" in printed
    assert "python -m experiments.transfer --pairs fish --algos ppo --first-seed 5 --seeds 5" in printed
    assert transfer.main(["--todo", "--device", "gpu", "--pairs", "fish", "--algos", "ppo", "--out", str(out)]) == 0
    assert "nothing to do: every pair has a row of the protocol on a GPU" in capsys.readouterr().out
    assert transfer.main(["--todo", "--algos", "a2c", "--out", str(out)]) == 2
    assert "unknown algo" in capsys.readouterr().err


def test_a_protocol_rerun_at_the_new_init_keeps_the_row_it_replaces_as_an_ablation(tmp_path, monkeypatch, capsys):
    """An orthogonal O2V row that takes a LeCun protocol row's key, merged from a GPU call or
    trained here, moves the LeCun row to `task/o2v o2v_init=lecun_normal`, so neither is lost;
    a row of the same init, or another algo's, just replaces; where that ablation exists already
    the merge is refused with the file unchanged, and the training call before anything trains."""
    from experiments import mujoco_1m

    gpu = "NVIDIA H100 80GB HBM3"
    lecun = _row("humanoidstandup", "o2v", [12.0, 13.0], device=gpu, num_envs=256)  # no o2v_init: before session 21
    ppo = _row("humanoidstandup", "ppo", [16.0, 17.0], device=gpu, num_envs=256)
    out, side = tmp_path / "m.json", tmp_path / "side.json"
    out.write_text(json.dumps({"pairs": {"humanoidstandup/o2v": lecun, "humanoidstandup/ppo": ppo}, "param_counts": {}}))
    orth = _row("humanoidstandup", "o2v", [20.0, 21.0], device="NVIDIA H200", num_envs=256, o2v_init="orthogonal")
    new_ppo = _row("humanoidstandup", "ppo", [18.0, 19.0], device="NVIDIA H200", num_envs=256)
    side.write_text(json.dumps({"pairs": {"humanoidstandup/o2v": orth, "humanoidstandup/ppo": new_ppo}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["pairs"] == {"humanoidstandup/o2v": orth, "humanoidstandup/ppo": new_ppo}
    assert record["ablations"] == {"humanoidstandup/o2v o2v_init=lecun_normal":
                                   dict(lecun, set=["o2v_init=lecun_normal"], o2v_init="lecun_normal")}
    assert record["summary"]["humanoidstandup"]["o2v"]["mean"] == 20.5
    table = (tmp_path / "m.md").read_text()
    assert "| humanoidstandup/o2v o2v_init=lecun_normal | 12.5 ± 0.5 (2) | 12.5 | 20.5 ± 0.5 (2) | NVIDIA H100 80GB HBM3 |" in table
    assert "†" not in table.split("Parameters")[0]  # no LeCun row left in the protocol table
    # the same init again replaces (a rerun), and moves nothing
    again = dict(orth, final_return=[22.0, 22.0])
    side.write_text(json.dumps({"pairs": {"humanoidstandup/o2v": again}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["pairs"]["humanoidstandup/o2v"] == again and len(record["ablations"]) == 1
    # a second LeCun row where the LeCun ablation already is: refused, nothing written
    out.write_text(json.dumps(dict(record, pairs=dict(record["pairs"], **{"humanoidstandup/o2v": lecun}))))
    before = out.read_text()
    side.write_text(json.dumps({"pairs": {"humanoidstandup/o2v": orth}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(out)]) == 2
    assert "holds a row already" in capsys.readouterr().err and out.read_text() == before

    # trained here: a CPU LeCun protocol row is kept when the orthogonal run replaces it
    dirs = []
    _fake_training(monkeypatch, mujoco_1m, dirs)
    cpu = tmp_path / "cpu.json"
    cpu_lecun = _row("hopper", "o2v", [1.0, 2.0], num_envs=64)
    cpu.write_text(json.dumps({"pairs": {"hopper/o2v": cpu_lecun}, "param_counts": {}}))
    argv = ["--tasks", "hopper", "--algos", "o2v", "--seeds", "2", "--out", str(cpu), "--runs-dir", str(tmp_path / "runs")]
    assert mujoco_1m.main(argv) == 0 and dirs == ["hopper-o2v"]
    record = json.loads(cpu.read_text())
    assert record["pairs"]["hopper/o2v"]["o2v_init"] == "orthogonal" and record["pairs"]["hopper/o2v"]["final_return"] == [64.0] * 2
    assert record["ablations"]["hopper/o2v o2v_init=lecun_normal"]["final_return"] == [1.0, 2.0]
    # a LeCun protocol row again, its ablation taken: refused before any training
    cpu.write_text(json.dumps(dict(record, pairs={"hopper/o2v": cpu_lecun})))
    before = cpu.read_text()
    assert mujoco_1m.main(argv) == 2 and dirs == ["hopper-o2v"]
    assert "holds a row already" in capsys.readouterr().err and cpu.read_text() == before


def test_an_ablation_sits_beside_a_row_of_its_own_device_where_there_is_one():
    """A CPU ablation of the init and the physics cap sits beside the CPU capped row (one change
    apart), not the GPU's row of its init (one change apart too, on another device); without a
    CPU row it falls back to the GPU's."""
    from experiments.mujoco_1m import ablation_base

    gpu_lecun = _row("humanoidstandup", "o2v", [12.0], device="NVIDIA H100 80GB HBM3", set=["o2v_init=lecun_normal"])
    capped = _row("humanoidstandup", "o2v", [23.0], set=["solver_ls_iterations=8"])
    both = _row("humanoidstandup", "o2v", [14.0], set=["o2v_init=lecun_normal", "solver_ls_iterations=8"])
    record = {"pairs": {"humanoidstandup/o2v": _row("humanoidstandup", "o2v", [20.0], device="NVIDIA H200")},
              "ablations": {"humanoidstandup/o2v o2v_init=lecun_normal": gpu_lecun,
                            "humanoidstandup/o2v solver_ls_iterations=8": capped}}
    assert ablation_base(record, both) is capped
    del record["ablations"]["humanoidstandup/o2v solver_ls_iterations=8"]
    assert ablation_base(record, both) is gpu_lecun
    assert ablation_base(record, gpu_lecun) is record["pairs"]["humanoidstandup/o2v"]


def test_a_cpu_ablation_sits_beside_the_cpu_row_its_gpu_replacement_moved_aside():
    """Once a task's protocol row is the GPU's, its CPU ablations compare with the CPU protocol row
    (now `task/algo device=cpu`), not across devices; the aside row itself is set beside the GPU row."""
    from experiments.mujoco_1m import ablation_base

    cpu_row = dict(_row("halfcheetah", "o2v", [2756.0]), other_device=True)
    capped = _row("halfcheetah", "o2v", [2631.0], set=["solver_ls_iterations=8"])
    gpu_lecun = _row("halfcheetah", "o2v", [2139.0], device="NVIDIA H200", set=["o2v_init=lecun_normal"])
    record = {"pairs": {"halfcheetah/o2v": _row("halfcheetah", "o2v", [3888.0], device="NVIDIA H200")},
              "ablations": {"halfcheetah/o2v device=cpu": cpu_row,
                            "halfcheetah/o2v solver_ls_iterations=8": capped,
                            "halfcheetah/o2v o2v_init=lecun_normal": gpu_lecun}}
    assert ablation_base(record, capped) is cpu_row
    assert ablation_base(record, cpu_row) is record["pairs"]["halfcheetah/o2v"]
    assert ablation_base(record, gpu_lecun) is record["pairs"]["halfcheetah/o2v"]  # no GPU row aside


def test_a_row_without_a_recorded_config_is_rerun_whole_not_extended(tmp_path, capsys):
    """A 5-seed row from before rows recorded their config (sessions 1-21) cannot be shown to
    train what seeds 5.. would, so `--todo` lists it for all ten seeds afresh, and `--first-seed 5`
    is refused before any training, in both scripts."""
    from experiments import mujoco_1m, transfer

    old = {"pair": "fish", "algo": "ppo", "device": "cpu", "seeds": 5, "num_envs": 64, "steps_per_task": 1015808,
           "freeze_embeddings": False, "max_action_std": 0.0, "task1_return": [1.0] * 5, "task2_return": [1.0] * 5}
    record = {"pairs": {"fish/ppo": old}}
    [m] = transfer.todo(record, ["fish"], ["ppo"], 10, 10 ** 6, "cpu")
    assert m["why"] == "5 of 10 seeds; no config recorded to extend" and "first_seed" not in m
    mujoco_1m.print_todo([m], 10, "python -m experiments.transfer --pairs", "pair")
    assert "--pairs fish --algos ppo --seeds 10" in capsys.readouterr().out
    assert "records no config" in mujoco_1m.not_extendable("fish/ppo", old, 5)
    assert mujoco_1m.not_extendable("fish/ppo", dict(old, config={}), 5) == ""
    out = tmp_path / "t.json"
    out.write_text(json.dumps(record))
    argv = ["--pairs", "fish", "--algos", "ppo", "--first-seed", "5", "--seeds", "5", "--out", str(out),
            "--runs-dir", str(tmp_path / "runs")]
    assert transfer.main(argv) == 2
    assert "records no config" in capsys.readouterr().err and json.loads(out.read_text()) == record
    row = _row("hopper", "ppo", [1.0] * 5)
    m1m = tmp_path / "m.json"
    m1m.write_text(json.dumps({"pairs": {"hopper/ppo": row}, "param_counts": {}}))
    assert mujoco_1m.main(["--tasks", "hopper", "--algos", "ppo", "--first-seed", "5", "--seeds", "5",
                           "--out", str(m1m), "--runs-dir", str(tmp_path / "runs")]) == 2
    assert "records no config" in capsys.readouterr().err
    [m] = mujoco_1m.todo({"pairs": {"hopper/ppo": row}}, ["hopper"], ["ppo"], 10, 10 ** 6)
    assert m["why"] == "5 of 10 seeds; no config recorded to extend" and "first_seed" not in m


def test_a_protocol_row_of_the_other_device_kind_moves_aside_not_away(tmp_path, monkeypatch, capsys):
    """A GPU protocol row that takes a CPU protocol row's key (a task's agents moving to one
    device) moves the CPU row to `task/algo device=cpu`, shown beside its replacement and kept
    there on reload; another GPU's row (H100 for H200) just replaces; an old LeCun CPU row gets
    both changes in its key; with the ablation taken the merge is refused, the file unchanged, and
    a training call here (a CPU row replacing a GPU one) stops before anything trains."""
    from experiments import mujoco_1m

    cpu = _row("halfcheetah", "o2v", [2.0, 4.0], num_envs=64, o2v_init="orthogonal")
    gpu = _row("halfcheetah", "o2v", [5.0, 7.0], device="NVIDIA H200", num_envs=256, o2v_init="orthogonal")
    ppo = _row("halfcheetah", "ppo", [8.0, 8.0], device="NVIDIA H200", num_envs=256)
    out, side = tmp_path / "m.json", tmp_path / "side.json"
    out.write_text(json.dumps({"pairs": {"halfcheetah/o2v": cpu, "halfcheetah/ppo": ppo}, "param_counts": {}}))
    side.write_text(json.dumps({"pairs": {"halfcheetah/o2v": gpu}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["pairs"] == {"halfcheetah/o2v": gpu, "halfcheetah/ppo": ppo}
    assert record["ablations"] == {"halfcheetah/o2v device=cpu": dict(cpu, other_device=True)}
    assert record["summary"]["halfcheetah"]["o2v"]["mean"] == 6.0
    table = (tmp_path / "m.md").read_text()
    assert "| halfcheetah/o2v device=cpu | 3.0 ± 1.0 (2) | 3.0 | 6.0 ± 1.0 (2) | cpu |" in table
    assert "| halfcheetah | 6.0 ± 1.0 (2) | 8.0 ± 0.0 (2) |" in table
    assert mujoco_1m.keyed(record)["ablations"] == record["ablations"]  # a reload keeps it aside

    # another GPU of the same kind is a rerun: it replaces and moves nothing
    h100 = dict(gpu, device="NVIDIA H100 80GB HBM3", final_return=[9.0, 9.0])
    side.write_text(json.dumps({"pairs": {"halfcheetah/o2v": h100}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["pairs"]["halfcheetah/o2v"] == h100 and list(record["ablations"]) == ["halfcheetah/o2v device=cpu"]

    # a CPU protocol row again where `device=cpu` is taken: refused, nothing written
    out.write_text(json.dumps(dict(record, pairs=dict(record["pairs"], **{"halfcheetah/o2v": cpu}))))
    before = out.read_text()
    side.write_text(json.dumps({"pairs": {"halfcheetah/o2v": gpu}}))
    assert mujoco_1m.main(["--merge", str(side), "--out", str(out)]) == 2
    assert "holds a row already" in capsys.readouterr().err and out.read_text() == before

    # a LeCun CPU row replaced by an orthogonal GPU row carries both changes
    lecun = _row("halfcheetah", "dac", [1.0], num_envs=64)
    pairs, ablations = {"halfcheetah/o2v": dict(lecun, algo="o2v")}, {}
    mujoco_1m.retire_replaced(pairs, ablations, "halfcheetah/o2v", gpu)
    assert list(ablations) == ["halfcheetah/o2v device=cpu o2v_init=lecun_normal"]
    assert ablations["halfcheetah/o2v device=cpu o2v_init=lecun_normal"]["set"] == ["o2v_init=lecun_normal"]
    # a non-O2V CPU row replaced by a GPU row moves under its device only; by a CPU row, not at all
    pairs, ablations = {"halfcheetah/dac": lecun}, {}
    mujoco_1m.retire_replaced(pairs, ablations, "halfcheetah/dac", dict(ppo, algo="dac"))
    assert list(ablations) == ["halfcheetah/dac device=cpu"] and "set" not in ablations["halfcheetah/dac device=cpu"]
    ablations = {}
    mujoco_1m.retire_replaced(pairs, ablations, "halfcheetah/dac", dict(lecun, final_return=[3.0]))
    assert ablations == {}

    # trained here (a CPU): the GPU row it replaces moves to `device=gpu`; with that taken, refused before training
    dirs = []
    _fake_training(monkeypatch, mujoco_1m, dirs)
    here = tmp_path / "cpu.json"
    gpu_ppo = _row("hopper", "ppo", [1.0, 2.0], device="NVIDIA H200", num_envs=256)
    here.write_text(json.dumps({"pairs": {"hopper/ppo": gpu_ppo}, "param_counts": {}}))
    argv = ["--tasks", "hopper", "--algos", "ppo", "--seeds", "2", "--out", str(here), "--runs-dir", str(tmp_path / "runs")]
    assert mujoco_1m.main(argv) == 0 and dirs == ["hopper-ppo"]
    record = json.loads(here.read_text())
    assert record["pairs"]["hopper/ppo"]["device"] == "cpu" and record["pairs"]["hopper/ppo"]["final_return"] == [64.0] * 2
    assert record["ablations"] == {"hopper/ppo device=gpu": dict(gpu_ppo, other_device=True)}
    here.write_text(json.dumps(dict(record, pairs={"hopper/ppo": gpu_ppo})))
    before = here.read_text()
    assert mujoco_1m.main(argv) == 2 and dirs == ["hopper-ppo"]
    assert "holds a row already" in capsys.readouterr().err and here.read_text() == before


def run_gpu_steps(tmp_path, device: str, *step: str):
    """experiments/gpu_steps.sh in its dry mode: the commands a call would run on a GPU named `device`."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    if not (bin_dir / "python").exists():  # the script says `python`, which a bare machine may lack
        (bin_dir / "python").symlink_to(sys.executable)
    out = tmp_path / device.replace(" ", "_")
    out.mkdir(exist_ok=True)
    env = {**os.environ, "OUT": str(out), "DRY_DEV": device, "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    done = subprocess.run(["bash", "experiments/gpu_steps.sh", *step], cwd=repo, env=env,
                          capture_output=True, text=True, timeout=60)
    return done, out, repo


def test_gpu_steps_auto_picks_the_work_each_card_still_has(tmp_path):
    from benchmarks.brax_parity import has_diagnostics

    h100, out, repo = run_gpu_steps(tmp_path, "NVIDIA H100 80GB HBM3", "auto")
    assert h100.returncode == 0, h100.stderr
    assert "experiments.transfer" not in h100.stdout and "brax_parity" not in h100.stdout
    # the parity step is done: the H100 record has three seeds a side, Brax's with diagnostics, and a summary
    # (session 58); while it lacked ours, auto on an H100 ran them (session 55 found it running seeds all skipped)
    parity = json.loads((repo / "benchmarks/results/brax_parity.json").read_text())
    assert parity["device"].startswith("NVIDIA H100") and parity["summary"]["device"] == parity["device"]
    assert len(parity["results"]["ours"]) == 3
    assert len(parity["results"]["brax"]) == 3 and all(map(has_diagnostics, parity["results"]["brax"].values()))
    # so is the transfer step: every pair has a staggered GPU row per agent (session 59), read in its tasks' last 10%
    transfer = json.loads((repo / "experiments/results/transfer.json").read_text())
    for pair in ("cartpole", "reacher", "cheetah", "fish", "walker1", "walker2"):
        for algo in ("o2v", "ppo", "dac"):
            row = transfer["summary"][pair][f"{algo}@gpu"]
            assert row["n"] == 10 and row["task1_early_step"] is None and row["task2_early_step"] is None, (pair, algo)
    # so is the H100's throughput base sweep: every base row dated, one day, one process (session 60)
    throughput = json.loads((repo / "benchmarks/results/throughput-nvidia-h100-80gb-hbm3.json").read_text())
    base = {r["name"]: r.get("date") for r in throughput if (r["num_envs"], r["num_seeds"]) == (4096, 1)
            and r["num_options"] in (0, 4) and r["name"] in ("mjx_random", "brax_ppo", "ours_ppo", "ours_o2v", "ours_dac")}
    assert len(base) == 5 and None not in base.values() and len(set(base.values())) == 1, base
    # and the Brax-scale runs: auto runs what the committed record lacks for the card (brax_scale.next_runs). Since
    # session 63 that is halfcheetah's control at our agents' new discount on the H100, humanoid on the H200
    from experiments import brax_scale

    scale = json.loads((repo / "experiments/results/brax_scale.json").read_text())
    assert scale["devices"]["halfcheetah"].startswith("NVIDIA H100")
    assert {"o2v", "brax", "ppo", "ppo_gpu discount=0.95"} <= set(scale["results"]["halfcheetah"])
    env, algos, changes = brax_scale.next_runs(scale, "NVIDIA H100 80GB HBM3")
    assert f"experiments.brax_scale --envs {env} --algos {' '.join(algos)} " \
           + "".join(f"--set {c} " for c in changes) + "--budget-s 540" in h100.stdout
    # a halfcheetah run is ~520 s: no second one starts inside the call's default 560 s limit (session 56)
    assert "--budget-s 540" in h100.stdout
    h200, _, _ = run_gpu_steps(tmp_path, "NVIDIA H200", "auto")
    assert h200.returncode == 0, h200.stderr
    env, algos, changes = brax_scale.next_runs(scale, "NVIDIA H200")
    assert f"experiments.brax_scale --envs {env} --algos {' '.join(algos)} " in h200.stdout
    assert "brax_parity" not in h200.stdout


def test_gpu_steps_bring_back_only_their_own_runs_metrics(tmp_path, monkeypatch):
    # a warm machine's runs dirs still hold earlier calls' runs, and a call brings back at most 8 files: session 58
    # lost a side file (t.json) when the metrics of an earlier pair's runs filled the slots
    runs = tmp_path / "runs"
    for name in ("reacher-o2v", "reacher-o2v-frozen", "reacher-ppo", "reacher-ppoc", "cheetah-o2v", "fish-ppo",
                 "halfcheetah-ppo", "halfcheetah-ppoc", "humanoidstandup-ppoc"):
        (runs / name).mkdir(parents=True)
        (runs / name / "metrics.jsonl").write_text(name)
    monkeypatch.setenv("TRUNS", str(runs))
    monkeypatch.setenv("RUNS", str(runs))

    transfer, out, _ = run_gpu_steps(tmp_path, "NVIDIA H200", "tr", "reacher")
    assert transfer.returncode == 0, transfer.stderr
    assert f"--pairs reacher --algos o2v dac --seeds 10 --out {out}/t.json --runs-dir {runs}" in transfer.stdout
    # its agents' runs and their variants (o2v-frozen), not the pair's other agents' from an earlier call (ppo, ppoc)
    assert sorted(p.name for p in out.iterdir()) == ["reacher-o2v-frozen.metrics.jsonl", "reacher-o2v.metrics.jsonl"]
    assert (out / "reacher-o2v.metrics.jsonl").read_text() == "reacher-o2v"

    # the same for a paper-protocol step: its task's runs of its agents alone (not halfcheetah-ppoc)
    (tmp_path / "m1m").mkdir()
    protocol, out, _ = run_gpu_steps(tmp_path / "m1m", "NVIDIA H200", "hc", "ppo")
    assert protocol.returncode == 0, protocol.stderr
    assert f"--runs-dir {runs} --tasks halfcheetah --algos ppo" in protocol.stdout
    assert sorted(p.name for p in out.iterdir()) == ["halfcheetah-ppo.metrics.jsonl"]


def test_gpu_steps_chained_in_one_call_keep_the_first_steps_results(tmp_path):
    # one call may run two steps into one $OUT (a fill, then a base sweep; two Brax-scale envs): the second seeds
    # $OUT from the committed record only when $OUT has no file yet, or it would overwrite the first step's rows
    card = "NVIDIA H100 80GB HBM3"
    first, out, repo = run_gpu_steps(tmp_path, card, "tp", "fill")
    assert first.returncode == 0, first.stderr
    (tp,) = [p for p in out.iterdir() if p.name.startswith("throughput-")]
    assert tp.read_text() == (repo / "benchmarks/results" / tp.name).read_text()
    tp.write_text("rows of the first step")
    (out / "brax_scale.json").write_text("runs of the first step")
    for step in (("tp", "base"), ("bs", "humanoid")):
        again, _, _ = run_gpu_steps(tmp_path, card, *step)
        assert again.returncode == 0, again.stderr
    assert tp.read_text() == "rows of the first step"
    assert (out / "brax_scale.json").read_text() == "runs of the first step"


def test_gpu_steps_throughput_fill_goes_on_from_the_cards_own_record(tmp_path, capsys, monkeypatch):
    fill, out, repo = run_gpu_steps(tmp_path, "NVIDIA H200", "tp", "fill")
    assert fill.returncode == 0, fill.stderr
    assert "benchmarks.throughput --sweep options seeds envs --seeds 1 4 16 --seed-envs 256 --no-brax --missing" in fill.stdout
    record = repo / "benchmarks/results/throughput-nvidia-h200.json"
    assert (out / record.name).read_text() == record.read_text()  # what --missing reads, so the sweep skips its rows
    # SEED_ENVS: the seeds sweep at another per-seed size (16 x 256 is one 4,096-env seed's work: 10x is out of reach)
    (tmp_path / "s64").mkdir()
    with monkeypatch.context() as env:
        env.setenv("SEED_ENVS", "64")
        small, _, _ = run_gpu_steps(tmp_path / "s64", "NVIDIA H100 80GB HBM3", "tp", "fill")
    assert "--seeds 1 4 16 --seed-envs 64 --no-brax --missing" in small.stdout
    # --plan-for lists, for either card's committed record, the fill's rows that the record lacks (session 60: the
    # H100's 8, the H200's 11), so the next call's work can be read here without a GPU
    from benchmarks.throughput import main as throughput_main

    for card, name in (("NVIDIA H100 80GB HBM3", "throughput-nvidia-h100-80gb-hbm3.json"),
                       ("NVIDIA H200", "throughput-nvidia-h200.json")):
        capsys.readouterr()
        assert throughput_main(["--sweep", "options", "seeds", "envs", "--seeds", "1", "4", "16", "--seed-envs", "256",
                                "--out-dir", str(repo / "benchmarks/results"), "--plan-for", card]) == 0
        *listed, total = capsys.readouterr().out.splitlines()
        assert total == f"{len(listed)} rows lacking in {repo / 'benchmarks/results' / name}"
        recorded = {f"{r['name']} env={r['env']} envs={r['num_envs']} K={r['num_options']} seeds={r['num_seeds']}"
                    for r in json.loads((repo / "benchmarks/results" / name).read_text())}
        assert listed and not recorded & set(listed), card
        assert "ours_o2v env=ant envs=4096 K=4 seeds=1" in recorded  # a fill row the record has is not listed
    (tmp_path / "x").mkdir()
    bad, _, _ = run_gpu_steps(tmp_path / "x", "NVIDIA H200", "tp", "everything")
    assert bad.returncode == 2 and "tp base|fill|unroll|split" in bad.stdout
    # the split step's rows go to a side record: the card's record keeps its base sweep's one-process rows
    (tmp_path / "sp").mkdir()
    split, out, _ = run_gpu_steps(tmp_path / "sp", "NVIDIA H100 80GB HBM3", "tp", "split")
    assert split.returncode == 0, split.stderr
    assert f"benchmarks.throughput --sweep base --algos o2v --out-dir {out}/split" in split.stdout
    (tmp_path / "u").mkdir()
    unroll, out_u, _ = run_gpu_steps(tmp_path / "u", "NVIDIA H100 80GB HBM3", "tp", "unroll")
    assert unroll.returncode == 0, unroll.stderr
    # Brax's PPO in the same process since session 61 (the unrolled O2V's ratio to it is the target's measure), and
    # the carry by unroll 2 x 2: since session 62 the o2v rows run the GPU preset's unroll (2), the o2vunroll rows
    # the rolled loop
    assert (f"benchmarks.throughput --algos o2v o2vtree o2vunroll o2vtreeunroll --update-unroll 1 --out-dir "
            f"{out_u}/unroll" in unroll.stdout)


def test_gpu_steps_pass_the_brax_scale_controls_and_ablations(tmp_path, monkeypatch):
    monkeypatch.setenv("ALGOS", "o2v ppo_gpu")
    monkeypatch.setenv("SET", "discount=0.99 clip_eps=0.2")
    done, out, _ = run_gpu_steps(tmp_path, "NVIDIA H100 80GB HBM3", "bs", "halfcheetah")
    assert done.returncode == 0, done.stderr
    assert (f"experiments.brax_scale --envs halfcheetah --algos o2v ppo_gpu --set discount=0.99 --set clip_eps=0.2 "
            f"--budget-s 540 --out {out}/brax_scale.json") in done.stdout
    monkeypatch.delenv("SET")
    plain, out, _ = run_gpu_steps(tmp_path, "NVIDIA H100 80GB HBM3", "bs", "halfcheetah")
    assert f"--algos o2v ppo_gpu --budget-s 540 --out {out}/brax_scale.json" in plain.stdout
    # SETS: one ablation after another in one call, into the same record
    monkeypatch.setenv("SETS", "discount=0.99;discount=0.99 clip_eps=0.2")
    monkeypatch.setenv("ALGOS", "o2v")
    several, out, _ = run_gpu_steps(tmp_path, "NVIDIA H100 80GB HBM3", "bs", "ant")
    runs = [line for line in several.stdout.splitlines() if "experiments.brax_scale" in line]
    assert runs == [f"python -m experiments.brax_scale --envs ant --algos o2v --set discount=0.99 --budget-s 540 "
                    f"--out {out}/brax_scale.json",
                    f"python -m experiments.brax_scale --envs ant --algos o2v --set discount=0.99 --set clip_eps=0.2 "
                    f"--budget-s 540 --out {out}/brax_scale.json"], several.stdout


def test_gpu_steps_seed_the_brax_scale_record_on_any_card(tmp_path):
    # each env's runs name their card (session 60), so another card continues the record with another env, and
    # brax_scale itself refuses an env that has another card's runs (test_brax_scale_summary_and_continuation)
    for card in ("NVIDIA H200", "NVIDIA H100 80GB HBM3"):
        where = tmp_path / card.split()[1]
        where.mkdir()
        done, out, repo = run_gpu_steps(where, card, "bs", "humanoid")
        assert done.returncode == 0, done.stderr
        assert "experiments.brax_scale --envs humanoid" in done.stdout
        record = json.loads((repo / "experiments/results/brax_scale.json").read_text())
        # humanoid is still to run, halfcheetah is an H100's since session 61
        assert record["devices"] == {"ant": "NVIDIA H200", "halfcheetah": "NVIDIA H100 80GB HBM3"}
        assert json.loads((out / "brax_scale.json").read_text()) == record

    refused, _, _ = run_gpu_steps(tmp_path, "NVIDIA H200", "pbrax")
    assert refused.returncode == 2 and "parity record of an H100" in refused.stdout
    unknown, _, _ = run_gpu_steps(tmp_path, "NVIDIA H200", "nonsense")
    assert unknown.returncode == 2 and "unknown step nonsense" in unknown.stdout
