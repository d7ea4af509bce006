"""Brax scale on the GPU: ant, halfcheetah and humanoid with thousands of envs and tens of
millions of steps, for o2v, our ppo and Brax's own PPO.

    python -m experiments.brax_scale                                  # all envs x algos, 1 seed
    python -m experiments.brax_scale --envs ant --algos o2v brax --seeds 3
    python -m experiments.brax_scale --steps halfcheetah=10000000     # another budget for one env
    python -m experiments.brax_scale --report                         # README table and curves from the JSON
    python -m experiments.brax_scale --envs halfcheetah --algos ppo_gpu           # a control: PPO at O2V's preset
    python -m experiments.brax_scale --envs halfcheetah --algos o2v --set discount=0.99   # an ablation

Settings come from one place, `o2v_jax.presets`: our ppo is `--preset brax` (Brax's networks and
its published per-task PPO settings), Brax's trainer gets the same settings translated by
`benchmarks.brax_parity.brax_settings_for`, and o2v runs its GPU preset (same sizes, envs and
hyperparameters, the option agent). Two kinds of run tell a gap's causes apart and sit beside the
three agents under their own keys: the control `ppo_gpu` (our ppo at O2V's GPU preset, so only the
agent differs from o2v's run) and `--set FIELD=VALUE` ablations of our agents. Every run is one
process-local training of one seed with a Brax-style evaluation (128 stochastic episodes) at 10
points after the first (halfcheetah: 4); experiments/results/brax_scale.json is rewritten after
every run, and runs already there with the same steps are skipped, so a call cut off by its time
limit loses only the run it was in. Each eval point is printed as it comes and saved as the run's
`cut` curve until it ends, so a run the limit kills still says how far it got, and `--budget-s`
reads its last eval time as the least such a run takes. `--budget-s S` starts
no run that, at the longest wall time of a recorded run of its env, would end past S seconds from
the start, so a 10-minute call does not spend its tail on a run it cannot finish. Each env's runs
are one device's (the first that runs that env), so every ratio of an env is a same-device ratio,
while the envs of one record may have run on different cards (`devices`); a call that would add
another device's runs to an env is refused before it trains unless `--out` names another file.

Default budgets fit one run per 10-minute GPU call (raw MJX stepping per batched step on an H100:
ant 3.0 ms at 4096 envs, halfcheetah ~25 ms): ant 60M, humanoid 50M, halfcheetah 20M (Brax's
halfcheetah setting is 50M: about 20 minutes of physics alone). Halfcheetah's eval is 1,000
sequential ~20 ms steps, so ten of them would cost ~200 s beside ~205 s of training physics at
2,048 envs: session 56's o2v run at ten did not finish inside a 540 s call on an H200.
"""

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
RESULTS = HERE / "results" / "brax_scale.json"
ENVS = ("ant", "halfcheetah", "humanoid")
ALGOS = ("o2v", "ppo", "brax")
# controls, run only when named, each the agent it trains at O2V's own GPU preset: ppo_gpu (the same config but the
# agent) tells the options' share of a gap to Brax from the presets'
CONTROLS = {"ppo_gpu": "ppo"}
DEFAULT_STEPS = {"ant": 60_000_000, "halfcheetah": 20_000_000, "humanoid": 50_000_000}
EVAL_ENVS = 128
# eval points after the first, per env: an eval episode is 1,000 sequential steps, the cost of ~6 training
# iterations' physics on halfcheetah, so it gets fewer
EVALS = {"ant": 10, "halfcheetah": 4, "humanoid": 10}


# The runs the record should hold, in the order a card takes them: halfcheetah's control at our agents' preset (the
# H100's env since session 61), humanoid's three agents (no card's yet: the first to run one owns the env), then ant's
# discount ablation (the H200's env since session 54; ant's preset has Brax's 0.97, and halfcheetah's 0.95 held our
# agents to a third of Brax's PPO, session 63).
WANTED = (("halfcheetah", ("o2v", "brax", "ppo", "ppo_gpu")), ("humanoid", ("o2v", "brax", "ppo")),
          ("ant", ("o2v", "brax", "ppo", "o2v discount=0.99")))


def next_runs(record: dict, device: str) -> tuple[str, list[str], tuple[str, ...]] | None:
    """(env, agents, --set changes) of the first WANTED runs the record lacks that `device` may run (its env has no
    card yet or is this one's), with every agent of that env that lacks a run under the same changes; None: none."""
    devices = env_devices(record)
    for env, keys in WANTED:
        if devices.get(env, device) != device:
            continue
        have = record.get("results", {}).get(env, {})
        missing = [split_key(key) for key in keys if key not in have]
        if missing:
            changes = missing[0][1]
            return env, [algo for algo, rest in missing if rest == changes], changes
    return None


def run_config(env: str, algo: str, steps: int, seed: int, changes: tuple[str, ...] = ()):
    """Our TrainConfig for (env, algo) with `--set` changes (FIELD=VALUE); for "brax" the config
    whose settings Brax's trainer gets; "ppo_gpu" is O2V's GPU preset with flat PPO as the agent."""
    from o2v_jax import presets
    from o2v_jax.config import with_overrides

    if algo == "o2v" or algo in CONTROLS:
        base = replace(presets.preset(env, accelerator=True), algo=CONTROLS.get(algo, algo))
    else:
        base = presets.brax_ppo(env)
    config = with_overrides(replace(base, total_steps=steps, seed=seed), list(changes))
    # EVALS[env] chunks, rounded up as Brax's trainer rounds its epochs (ceil(steps / (evals x iteration))): the same
    # eval steps and the same last step as Brax's run. Rounding down (until session 61) gave a chunk more, past the
    # budget: halfcheetah's 20M ran to 24.6M, a fifth longer than Brax's 21.0M
    return replace(config, iterations_per_chunk=-(-config.num_iterations // EVALS[env]))


def run_key(algo: str, changes: tuple[str, ...] = ()) -> str:
    """A run's key in the record: the agent, then its `--set` changes (an ablation, kept apart)."""
    return " ".join((algo, *changes))


def split_key(key: str) -> tuple[str, tuple[str, ...]]:
    """run_key's inverse: (agent, changes)."""
    algo, *changes = key.split(" ")
    return algo, tuple(changes)


def run_one(env: str, algo: str, steps: int, seed: int, changes: tuple[str, ...] = (), on_point=None) -> dict:
    """One run's result; `on_point(point)` sees each eval point as it comes (main keeps them as the run's
    cut curve, so a run that a call's time limit kills still says how far it got)."""
    from benchmarks.brax_parity import brax_settings_for, train_brax, train_ours

    config = run_config(env, algo, steps, seed, changes)

    def progress(point):
        print(f"  {env} {run_key(algo, changes)} seed {seed}: step {point['step']:,}, "
              f"eval return {point['eval_return']:.1f}, {point['wall_s']:.0f}s", flush=True)
        if on_point is not None:
            on_point(point)

    if algo == "brax":
        return train_brax(env, brax_settings_for(config, EVALS[env], EVAL_ENVS), seed, progress)
    return train_ours(config, EVAL_ENVS, seed, progress)


def longest_run_s(record: dict, env: str) -> float | None:
    """The longest wall time of any recorded run of `env` (None before the first): what the next one
    is expected to take. A cut run's last eval time counts too: a run of that env takes at least as long."""
    walls = [r["wall_s"] for runs in record["results"].get(env, {}).values() for r in runs.values() if "wall_s" in r]
    walls += [r["curve"][-1]["wall_s"] for runs in record.get("cut", {}).get(env, {}).values() for r in runs.values()
              if r["curve"]]
    return max(walls) if walls else None


def keep_cut_point(record: dict, env: str, key: str, seed: int, point: dict) -> None:
    """Add an eval point to the run's cut curve: what the record keeps of a run until it finishes."""
    runs = record.setdefault("cut", {}).setdefault(env, {}).setdefault(key, {})
    runs.setdefault(f"seed_{seed}", {"curve": []})["curve"].append(point)


def drop_cut(record: dict, env: str, key: str, seed: int) -> None:
    """A finished run's cut curve goes: its result holds the whole curve."""
    cut = record.get("cut", {})
    cut.get(env, {}).get(key, {}).pop(f"seed_{seed}", None)
    for table in (cut.get(env, {}), cut):
        for name in [k for k, v in table.items() if not v]:
            del table[name]


def promote(record: dict, env: str, change: str, before: str) -> list[tuple[str, str]]:
    """Our agents' GPU preset for `env` took `change` (FIELD=VALUE) where it had `before` (FIELD=OLD): each run of
    O2V or a control keyed with `change` becomes the agent's own, and each one that sets no FIELD gets `before` in
    its key, so that no run reads as the new preset's that did not run it. Brax's PPO and our ppo (both on Brax's
    settings, `presets.brax_ppo`) keep their keys. Finished and cut runs alike; ValueError, with the record
    unchanged, where a key would land on another. Returns the (old key, new key) moves."""
    field, sep, value = change.partition("=")
    old_field, old_sep, old_value = before.partition("=")
    if not (sep and old_sep and field and field == old_field and value != old_value):
        raise ValueError(f"--promote takes ENV FIELD=NEW FIELD=OLD (one field, two values), got {change!r} {before!r}")
    moves = []
    for key in {k for table in ("results", "cut") for k in record.get(table, {}).get(env, {})}:
        algo, changes = split_key(key)
        if algo != "o2v" and algo not in CONTROLS:
            continue
        if change in changes:
            moved = tuple(c for c in changes if c != change)
        elif all(c.partition("=")[0] != field for c in changes):
            moved = changes + (before,)
        else:
            continue
        moves.append((key, run_key(algo, moved)))
    moving = {old for old, _ in moves}
    for table in ("results", "cut"):
        runs = record.get(table, {}).get(env, {})
        landing = [new for old, new in moves if old in runs]
        clash = [new for new in landing if new in runs and new not in moving]
        if clash or len(set(landing)) < len(landing):
            raise ValueError(f"--promote would write {env}'s {table} {clash or landing} over another run; "
                             "nothing changed")
    for table in ("results", "cut"):
        runs = record.get(table, {}).get(env, {})
        taken = {old: runs.pop(old) for old, _ in moves if old in runs}
        runs.update({new: taken[old] for old, new in moves if old in taken})
    if moves:
        record.setdefault("promoted", []).append({"env": env, "change": change, "before": before,
                                                  "date": time.strftime("%Y-%m-%d")})
    return sorted(moves)


def summarize(results: dict) -> dict:
    """{env: {algo: final eval return mean / s.e. / n, median steady SPS}} over seeds."""
    out = {}
    for env, algos in results.items():
        for algo, seeds in algos.items():
            finals = [r["curve"][-1]["eval_return"] for r in seeds.values()]
            if not finals:
                continue
            n = len(finals)
            se = float(np.std(finals, ddof=1) / np.sqrt(n)) if n > 1 else None
            out.setdefault(env, {})[algo] = {"mean": float(np.mean(finals)), "se": se, "n": n,
                                             "sps_steady": float(np.median([r["sps_steady"] for r in seeds.values()]))}
    return out


def env_devices(record: dict) -> dict:
    """{env: the device its runs ran on}; a record from before session 60 names one `device` for all."""
    if "devices" in record:
        return dict(record["devices"])
    return {env: record["device"] for env in record.get("results", {}) if "device" in record}


def env_provenance(record: dict) -> dict:
    """{env: {"versions", "host"}} of the call that ran the env's runs (before session 60: the record's)."""
    if "provenance" in record:
        return dict(record["provenance"])
    return {env: {k: record[k] for k in ("versions", "host") if k in record} for env in record.get("results", {})}


def load(path: Path, device: str, steps: dict, envs=ENVS) -> dict:
    """The record to continue: the earlier one at `path`. An env's runs are one device's, so that
    every ratio of an env is a same-device ratio: ValueError (before anything trains) where one of
    `envs` (this call's) has runs on another device, or `path` cannot be read, rather than writing
    over them. This call's envs keep their runs only at the same steps; the other envs keep theirs."""
    record = {"devices": {}, "provenance": {}, "steps": {}, "results": {}, "cut": {}}
    if not path.exists():
        return record
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not a results file ({err}); move it away or pass another --out") from None
    if not isinstance(old, dict):
        raise ValueError(f"{path} is not a results file (no record in it); move it away or pass another --out")
    devices, provenance = env_devices(old), env_provenance(old)
    for env, runs in old.get("results", {}).items():
        if env in envs and devices.get(env) not in (None, device):
            raise ValueError(f"{path} holds {env} runs on {devices[env]}, not this {device}; run another env here "
                             "or pass --out FILE to start this device's record")
        if env not in envs or old["steps"].get(env) == steps.get(env):
            record["results"][env], record["steps"][env] = runs, old["steps"][env]
            for key, table in (("devices", devices), ("provenance", provenance)):
                if env in table:
                    record[key][env] = table[env]
    # cut curves (runs a call's limit killed) stay beside their env's runs; an env with only cut runs keeps them
    # where they say something about this call's: the same steps on the same device (or another env's)
    for env, cut in old.get("cut", {}).items():
        same = old["steps"].get(env) == steps.get(env) and devices.get(env) == device
        if env in record["results"] or env not in envs or same:
            record["cut"][env] = cut
            for key, table in (("steps", old["steps"]), ("devices", devices), ("provenance", provenance)):
                if env in table:
                    record[key].setdefault(env, table[env])
    return record


def save(record: dict, path: Path) -> None:
    record["summary"] = summarize(record["results"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))


def curve_means(seeds: dict) -> tuple[list, list]:
    """(steps, mean eval return over seeds) at each log point the seeds share. The seeds of one
    (env, algo) run one config, so their points fall on the same steps; a seed cut short
    shortens the curve to its length rather than averaging fewer seeds at the end."""
    curves = [r["curve"] for r in seeds.values()]
    n = min(len(c) for c in curves)
    steps = [curves[0][i]["step"] for i in range(n)]
    return steps, [float(np.mean([c[i]["eval_return"] for c in curves])) for i in range(n)]


def plot_curves(record: dict, path: Path) -> bool:
    """Eval return against env steps, one panel per env, one line per algo; False without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    envs = [e for e in ENVS if record.get("results", {}).get(e)]
    if not envs:
        return False
    # legends go below the panels, so that a long ablation label never hides a curve; the figure grows with them
    most_runs = max(sum(1 for runs in record["results"][e].values() if runs) for e in envs)
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.4 + 0.22 * most_runs), squeeze=False)
    labels = {"o2v": "O2V", "ppo": "PPO (ours)", "brax": "Brax PPO", "ppo_gpu": "PPO at O2V's preset"}
    # one colour per agent in every panel, whichever agents an env has run so far
    colours = {algo: f"C{i}" for i, algo in enumerate(ALGOS)}
    for ax, env in zip(axes[0], envs):
        # the three agents first, in their colours; controls and ablations after them, dashed
        runs = record["results"][env]
        keys = [a for a in ALGOS if runs.get(a)] + sorted(k for k in runs if k not in ALGOS and runs[k])
        for i, key in enumerate(keys):
            steps, means = curve_means(runs[key])
            ax.plot(np.array(steps) / 1e6, means, marker=".", color=colours.get(key, f"C{i + len(ALGOS)}"),
                    linestyle="-" if key in ALGOS else "--", label=f"{labels.get(key, key)} ({len(runs[key])})")
        ax.set(title=f"{env} ({env_devices(record).get(env, '?')})", xlabel="env steps (M)", ylabel="eval return")
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.suptitle("Brax scale: mean over seeds (n)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def report(record: dict, readme: Path, plots_dir: Path | None = None) -> None:
    devices = env_devices(record)
    lines = ["Final = stochastic eval return (128 episodes) at the end, mean ± s.e. over seeds (n); SPS = steady "
             "training env steps per second. Each env's runs ran on one device (the device column).", "",
             "| env | device | steps | o2v | ppo (ours) | Brax PPO | o2v SPS | ppo SPS | Brax SPS |",
             "|---|---|---|---|---|---|---|---|---|"]
    score = lambda s: "" if s is None else (f"{s['mean']:.0f}" + (f" ± {s['se']:.0f}" if s["se"] is not None else "")
                                            + f" ({s['n']})")
    speed = lambda s: "" if s is None else f"{s['sps_steady']:,.0f}"
    for env, algos in record.get("summary", {}).items():
        row = [algos.get(a) for a in ("o2v", "ppo", "brax")]
        lines.append(f"| {env} | {devices.get(env, '?')} | {record['steps'][env]:,} | " + " | ".join(map(score, row)) + " | "
                     + " | ".join(map(speed, row)) + " |")
    # Each trainer rounds the budget up to whole iterations of its own size, so say where each stopped.
    ends = [f"{env} {algo} {seeds[min(seeds)]['curve'][-1]['step'] / 1e6:.1f}M"
            for env, algos in record.get("results", {}).items() for algo, seeds in algos.items() if seeds]
    if ends:
        lines += ["", "Last eval (seed 0's step; the budget rounded up to whole iterations): " + ", ".join(ends) + "."]
    # controls (ppo_gpu: O2V's preset with PPO) and `--set` ablations, each beside its env's three agents
    others = [(env, key, s) for env, algos in record.get("summary", {}).items() for key, s in algos.items()
              if key not in ALGOS]
    if others:
        lines += ["", "Controls and ablations (ppo_gpu: our PPO at O2V's GPU preset; `--set FIELD=VALUE`: that "
                  "agent with the change):", "", "| env | run | final | SPS |", "|---|---|---|---|"]
        lines += [f"| {env} | {key} | {score(s)} | {speed(s)} |" for env, key, s in others]
    for p in record.get("promoted", []):
        lines += ["", f"{p['env']}: our agents' GPU preset took {p['change']} on {p['date']} (was {p['before']}), so "
                  f"its earlier runs of O2V and the controls carry {p['before']} in their keys."]
    last_points = [(f"{env} {key} {seed}", r["curve"][-1]) for env, keys in record.get("cut", {}).items()
                   for key, seeds in keys.items() for seed, r in seeds.items() if r["curve"]]
    cut = [f"{run} at {p['step'] / 1e6:.1f}M steps (eval {p['eval_return']:.0f}, {p['wall_s']:.0f} s)"
           for run, p in last_points]
    if cut:
        lines += ["", "Cut by a call's time limit before their end (no final; `cut` in the record): " + ", ".join(cut)
                  + "."]
    if plots_dir is not None and plot_curves(record, plots_dir / "brax_scale_curves.png"):
        lines += ["", "![eval return against steps, mean over seeds](results/brax_scale_curves.png)"]
    start, end = "<!-- RESULTS:brax_scale -->", "<!-- /RESULTS:brax_scale -->"
    text = readme.read_text()
    if start not in text:
        raise SystemExit(f"{readme} has no {start} marker")
    head, rest = text.split(start, 1)
    readme.write_text(head + start + "\n" + "\n".join(lines) + "\n" + end + rest.split(end, 1)[1])


def parse_steps(items: list[str]) -> dict:
    steps = dict(DEFAULT_STEPS)
    for item in items:
        env, sep, value = item.partition("=")
        if not sep or env not in DEFAULT_STEPS or not value.isdigit():
            raise ValueError(f"--steps takes ENV=STEPS with ENV in {', '.join(ENVS)}, got {item!r}")
        steps[env] = int(value)
    return steps


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.brax_scale", description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", choices=ENVS, default=list(ENVS))
    p.add_argument("--algos", nargs="+", choices=ALGOS + tuple(CONTROLS), default=list(ALGOS),
                   help="agents to run (ppo_gpu: our ppo at O2V's GPU preset, a control; not run by default)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change a TrainConfig or HParams field of our agents (repeatable): an ablation, kept in "
                        "the record under its own key (e.g. 'o2v discount=0.99') beside the agents' runs")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--steps", nargs="*", default=[], metavar="ENV=STEPS")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--budget-s", type=float, default=None, metavar="S",
                   help="start no run expected (from its env's longest recorded run) to end past S seconds")
    p.add_argument("--report", action="store_true", help="only rebuild the README table from --out")
    p.add_argument("--next", metavar="DEVICE", help="only print the next runs (ENV;AGENTS;CHANGES) that --out lacks "
                   "and DEVICE may run (WANTED's order), or nothing; experiments/gpu_steps.sh auto reads it")
    p.add_argument("--promote", nargs=3, metavar=("ENV", "FIELD=NEW", "FIELD=OLD"),
                   help="only re-key --out's runs after our agents' GPU preset for ENV changed FIELD from OLD to "
                        "NEW: the ablation 'o2v FIELD=NEW' becomes 'o2v', 'o2v' becomes 'o2v FIELD=OLD'")
    args = p.parse_args(argv)
    start = time.monotonic()
    out = Path(args.out)
    if args.report:
        report(json.loads(out.read_text()), HERE / "README.md", HERE / "results")
        return 0
    if args.next:
        try:
            record = json.loads(out.read_text()) if out.exists() else {}
        except json.JSONDecodeError as err:
            print(f"error: {out} is not a results file ({err})", file=sys.stderr)
            return 2
        runs = next_runs(record, args.next)
        if runs is not None:
            env, algos, changes = runs
            print(f"{env};{' '.join(algos)};{' '.join(changes)}")
        return 0
    if args.promote:
        env, change, before = args.promote
        try:
            record = json.loads(out.read_text())
            moves = promote(record, env, change, before)
        except (OSError, json.JSONDecodeError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        save(record, out)
        print("\n".join(f"{env}: {old!r} -> {new!r}" for old, new in moves) or f"{env}: nothing to move")
        return 0
    try:
        steps = parse_steps(args.steps)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from o2v_jax.config import ConfigError, to_dict, validate

    changes = tuple(args.set)
    owned = {"total_steps": "--steps ENV=STEPS", "iterations_per_chunk": "EVALS (the eval points)"}
    for item in changes:
        field = item.partition("=")[0].strip()
        if field in owned:
            print(f"error: --set {item}: brax_scale sets that field itself, from {owned[field]}", file=sys.stderr)
            return 2
    if changes and "brax" in args.algos:
        print("error: --set changes our agents' configs; Brax's trainer takes only the settings brax_settings_for "
              "translates, so run brax without it", file=sys.stderr)
        return 2
    try:
        for env in args.envs:
            for algo in args.algos:
                validate(run_config(env, algo, steps[env], 0, changes))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import jax

    from o2v_jax.provenance import host, versions

    try:
        device = jax.devices()[0].device_kind
        record = load(out, device, steps, args.envs)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    provenance = {"versions": versions(), "host": host()}
    # one flat queue of the runs the record lacks, so that the budget's stop and the end share one exit
    todo = [(seed, env, algo) for seed in range(args.seeds) for env in args.envs for algo in args.algos
            if f"seed_{seed}" not in record["results"].get(env, {}).get(run_key(algo, changes), {})]
    for seed, env, algo in todo:
        expected, elapsed = longest_run_s(record, env), time.monotonic() - start
        if args.budget_s is not None and expected is not None and elapsed + expected > args.budget_s:
            print(f"stopping before {env} {run_key(algo, changes)} seed {seed}: a run of {env} took up to "
                  f"{expected:.0f}s, and {args.budget_s - elapsed:.0f}s of --budget-s are left", flush=True)
            break
        record["steps"][env], record["devices"][env], record["provenance"][env] = steps[env], device, provenance
        key = run_key(algo, changes)
        drop_cut(record, env, key, seed)  # an earlier call's cut curve of this run: this one starts it again

        def on_point(point, env=env, key=key, seed=seed):
            keep_cut_point(record, env, key, seed, point)
            save(record, out)

        r = run_one(env, algo, steps[env], seed, changes, on_point=on_point)
        # the settings it ran with, so a later change of the presets can tell which runs it leaves behind
        r["config"] = to_dict(run_config(env, algo, steps[env], seed, changes))
        drop_cut(record, env, key, seed)
        record["results"].setdefault(env, {}).setdefault(key, {})[f"seed_{seed}"] = r
        print(f"{env} {run_key(algo, changes)} seed {seed}: final eval return {r['curve'][-1]['eval_return']:.1f}, "
              f"steady SPS {r['sps_steady']:,.0f}, wall {r['wall_s']:.0f}s", flush=True)
        save(record, out)
    save(record, out)
    print(json.dumps(record["summary"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
