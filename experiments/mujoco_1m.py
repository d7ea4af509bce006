"""The paper's MuJoCo protocol on MJX: O2V vs PPO vs DAC vs PPOC vs AHP, 1M steps, seeds vmapped.

    python -m experiments.mujoco_1m                                 # first batch (configs/mujoco_1m.json)
    python -m experiments.mujoco_1m --tasks reacher --algos o2v ppo --seeds 10
    python -m experiments.mujoco_1m --params-only                   # parameter counts, no training
    python -m experiments.mujoco_1m --report                        # tables + plots from the JSON
    python -m experiments.mujoco_1m --todo                          # pairs still missing, and their commands
    python -m experiments.mujoco_1m --merge side.json               # add another run's --out, then report
    python -m experiments.mujoco_1m --tasks walker2d --algos o2v --set max_action_std=1   # an ablation

One process per call; each (task, algo) pair trains all its seeds in one jitted, vmapped run
(`o2v_jax.presets.paper`), then a deterministic evaluation. Results go to
experiments/results/mujoco_1m.json after every pair, so a call cut off by a time limit keeps
what it finished and the next call continues (pairs already there with the same config and
device are skipped; the pair that was cut off resumes from the checkpoint its SIGTERM wrote in
--runs-dir, if that is still there and holds the same config). The report (experiments/README.md
section between the RESULTS markers, and PNG learning curves) is rebuilt from the JSON.

Final return (per seed): the mean return of the training episodes that finished in the last
10% of the steps. The authors averaged their last 20 episodes; with hundreds of parallel envs
whose episodes end together, "the last 20" would be 20 arbitrary envs of one step, so the
window is in steps instead (hundreds of episodes per seed).
"""

import argparse
import functools
import json
import math
import sys
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).parent
PROTOCOL = json.loads((HERE / "configs" / "mujoco_1m.json").read_text())
RESULTS = HERE / "results" / "mujoco_1m.json"

# REFERENCE.md: the authors' final returns (gym MuJoCo v2, 1M steps, mean over ~10 runs).
AUTHORS = {
    "halfcheetah": {"o2v": 3448.7, "ppo": 2858.4, "dac": 1828.0, "ahp": 1696.8, "ppoc": 1438.5},
    "swimmer": {"o2v": 107.8, "ppo": 75.9, "dac": 85.1, "ahp": 86.7, "ppoc": 43.7},
    "humanoidstandup": {"o2v": 91490.8, "ppo": 84796.0, "dac": 38975.1, "ahp": 38692.3, "ppoc": 39843.0},
    "reacher": {"o2v": -6.5, "ppo": -5.5, "dac": -8.1, "ahp": -7.4, "ppoc": -10.0},
    "walker2d": {"o2v": 1849.9, "ppo": 2278.1, "dac": 1961.5, "ahp": 1495.0, "ppoc": 758.3},
    "hopper": {"o2v": 1957.5, "ppo": 1690.8, "dac": 1705.6, "ahp": 1978.1, "ppoc": 1315.4},
    "inverted_pendulum": {"o2v": 907.8, "ppo": 943.6, "dac": 945.6, "ahp": 936.4, "ppoc": 936.4},
    "inverted_double_pendulum": {"o2v": 6906.9, "ppo": 7170.8, "dac": 5903.7, "ahp": 7210.1, "ppoc": 7140.9},
    "ant": {"o2v": 911.9, "ppo": 1666.8, "dac": 988.9, "ahp": 1371.9, "ppoc": 423.9},
    "humanoid": {"o2v": 509.3, "ppo": 638.6, "dac": 478.8, "ahp": 549.6, "ppoc": 480.8},
}
ALGOS = ("o2v", "ppo", "dac", "ppoc", "ahp")


@functools.lru_cache(maxsize=None)
def _env_sizes(task: str) -> tuple[int, int]:
    from o2v_jax.envs import make_env, observation_size

    env = make_env(task)  # building an MJX model takes a second: once per task
    return observation_size(env), env.action_size


def count_params(config) -> int:
    import jax

    from o2v_jax.agents import make_agent

    agent = make_agent(config, *_env_sizes(config.env))
    shapes = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(shapes)))


def in_window(step: int, total_steps: int, window: float) -> bool:
    """Whether a log step lies in the last `window` of a run's `total_steps`: the final return's window."""
    return step > (1 - window) * total_steps


def final_returns(records: list[dict], total_steps: int, window: float) -> list[float | None]:
    """Per seed: the episode-count-weighted mean return of the log points in the last `window`
    of the run (widened back to the last log point with finished episodes if it has none)."""
    num_seeds = len(records[-1]["episode_return_per_seed"])
    out = []
    for s in range(num_seeds):
        pts = [(r["step"], r["episode_return_per_seed"][s], r["episode_count_per_seed"][s]) for r in records
               if r["episode_return_per_seed"][s] is not None and r["episode_count_per_seed"][s] > 0]
        recent = [p for p in pts if in_window(p[0], total_steps, window)] or pts[-1:]
        count = sum(p[2] for p in recent)
        out.append(sum(p[1] * p[2] for p in recent) / count if count else None)
    return out


def early_final_step(curve: dict, start: int, steps: int, window: float) -> int | None:
    """The log step a final return was taken at where that is before its window (the last `window`
    of the `steps` after `start`), else None. 256 envs' synchronised 1,000-step episodes all end every
    ~262k steps, so a 1M-step GPU row has none in its last 10% and `final_returns` falls back to the
    episodes that ended at 786k: such a row compares with another at that step, not with a final
    return from the window. Over seeds, the earliest of each seed's last log point with an episode."""
    last = []
    for returns in curve["return_per_seed"]:
        ended = [t for t, v in zip(curve["step"], returns) if v is not None and start < t <= start + steps]
        if ended:
            last.append(max(ended))
    if not last or in_window(min(last) - start, steps, window):
        return None
    return int(min(last))


def early_of(row: dict) -> dict:
    """A row's `early_final_step` (None for a row with no curve to tell)."""
    curve = row.get("curve")
    steps = row.get("steps", PROTOCOL["steps"])
    return {"early_final_step": None if curve is None else early_final_step(curve, 0, steps, PROTOCOL["final_window"])}


def steps_to_fraction(curve_steps, curve_returns, final: float, first: float, fraction: float = 0.9):
    """First logged step at which the return has covered `fraction` of the way from the first
    logged return to the final return (None if never)."""
    target = first + fraction * (final - first)
    for step, ret in zip(curve_steps, curve_returns):
        if ret is not None and (ret >= target if final >= first else ret <= target):
            return int(step)
    return None


def resumable(config, out: Path) -> bool:
    """Whether `out` holds a cut-off run of exactly `config` (its config.json, as the trainer
    writes it, and at least one checkpoint) that can be continued instead of redone."""
    from o2v_jax import checkpoint
    from o2v_jax.config import to_dict
    from o2v_jax.run import written_config

    try:
        earlier = checkpoint.load_config(out)
    except checkpoint.CheckpointError:
        return False
    return to_dict(earlier) == to_dict(written_config(config)) and bool(checkpoint.available_steps(out))


def train_or_resume(config, out: Path, **options) -> tuple[dict, list[dict]]:
    """Train `config` into `out`; (summary, log records). A run of the same config that an
    earlier call left cut off there (a SIGTERM at a time limit writes a checkpoint) is resumed
    from its last checkpoint; anything else in `out` is removed first."""
    import shutil

    from o2v_jax.run import RunOptions, train

    resume = resumable(config, out)
    if out.exists() and not resume:
        shutil.rmtree(out)
    summary = train(config, out, RunOptions(progress=False, quiet=True, tensorboard=False, keep_checkpoints=1,
                                            resume=resume, **options))
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return summary, records


def cut_off(key: str, err) -> int:
    """A pair stopped by SIGINT/SIGTERM (a time limit): say how to go on, exit 128 + signal."""
    print(f"{key}: {err}. The same command resumes it (pairs before it are saved).", file=sys.stderr, flush=True)
    return err.exit_code


def failed(key: str, err) -> int:
    """A pair whose training went non-finite: one line, exit 3 as the train command (its last good
    checkpoint is kept; the pairs before it are saved)."""
    print(f"error: {key}: {err} (the pairs before it are saved)", file=sys.stderr, flush=True)
    return 3


def run_dir(runs_dir, task: str, algo: str, changes: tuple[str, ...] = ()) -> Path:
    """Where a pair's run lives (its checkpoints and metrics; --re-eval reads it back); an
    ablation's (`--set` changes) beside the protocol's, never in its place."""
    return Path(runs_dir) / "-".join((task, algo) + tuple(sorted(changes)))


def pair_key(task: str, algo: str, changes: tuple[str, ...] = ()) -> str:
    """A pair's key in the results file: 'task/algo', and for an ablation its `--set` changes
    after a space ('swimmer/o2v actor_activation=relu'), kept under `ablations`."""
    return " ".join((f"{task}/{algo}",) + tuple(sorted(changes)))


def protocol_envs(device: str) -> int:
    """The protocol's envs per seed on `device` (a row's `device`): a CPU pays per env, an
    accelerator per sequential step."""
    return PROTOCOL["num_envs_cpu"] if device_class(device) == "cpu" else PROTOCOL["num_envs_gpu"]


def shape_changes(num_envs: int | None, device: str) -> tuple[str, ...]:
    """A run's envs per seed as a change of the protocol ('num_envs=256') where it is not the
    protocol's on its device, so a CPU row at the GPU's 256 x 32 split sits beside the 64 x 128
    row as an ablation, never in its place; () where it is, or unknown (the oldest rows)."""
    return () if num_envs is None or num_envs == protocol_envs(device) else (f"num_envs={num_envs}",)


def set_changes(row: dict, key: str | None = None) -> list[str]:
    """A stored row's `--set` changes: its `set`, or for the oldest rows, which name them only in
    their `key`, the key's (a row's envs per seed is no `--set`)."""
    return list(row.get("set") or [c for c in (key or "").split(" ")[1:] if not c.startswith("num_envs=")])


def device_class(device: str) -> str:
    """'cpu' or 'gpu': the two kinds of machine the protocol has a shape for (an H100's row and an
    H200's are one protocol's)."""
    return "cpu" if device.lower() == "cpu" else "gpu"


def device_aside(row: dict) -> tuple[str, ...]:
    """('device=cpu',) for a protocol row moved aside by another device's protocol row
    (retire_replaced), so it keys as an ablation beside its replacement; () for any other."""
    return (f"device={device_class(row['device'])}",) if row.get("other_device") else ()


def row_changes(row: dict, key: str | None = None) -> tuple[str, ...]:
    """What a stored row changed of the protocol, sorted: its `set_changes`, its `shape_changes`
    and its `device_aside`."""
    return tuple(sorted(set(set_changes(row, key)) | set(shape_changes(row.get("num_envs"), row.get("device", "")))
                        | set(device_aside(row))))


def row_key(row: dict, key: str | None = None) -> str:
    """The key a stored row belongs under: `pair_key` of its task, algo and `row_changes`."""
    return pair_key(row["task"], row["algo"], row_changes(row, key))


def keyed(record: dict) -> dict:
    """`record` with each row under its `row_key`: in `pairs` if it changes nothing of the
    protocol, else in `ablations`. Files written before session 49 left a row's envs per seed
    out of its key, so a CPU row of 256 envs took the 64-env row's. ValueError where two rows
    would share a key (nothing is dropped)."""
    tables = {"pairs": {}, "ablations": {}}
    for name in tables:
        for key, row in record.get(name, {}).items():
            changes = row_changes(row, key)
            new_key, table = pair_key(row["task"], row["algo"], changes), tables["ablations" if changes else "pairs"]
            if new_key in table:
                raise ValueError(f"{name}[{key!r}] and another row both belong under {new_key!r}")
            table[new_key] = row
    if not tables["ablations"] and "ablations" not in record:
        del tables["ablations"]
    return {**record, **tables}


def init_changes(changes) -> list[str]:
    """The `o2v_init=...` entries of an ablation's changes."""
    return [c for c in changes if c.startswith("o2v_init=")]


def o2v_init_of(row: dict) -> str | None:
    """The head init an O2V result row trained with (None for the other algos): its ablation's
    `--set o2v_init=...`, its `o2v_init`, or for rows written before the field existed (sessions
    1-20, when it was the default) Flax's LeCun normal."""
    if row["algo"] != "o2v":
        return None
    for change in init_changes(row.get("set", [])):
        return change.split("=", 1)[1]
    return row.get("o2v_init", "lecun_normal")


def init_record(config) -> dict:
    """What a result row records of its config's O2V head init (nothing for the other algos)."""
    return {"o2v_init": config.o2v_init} if config.algo == "o2v" else {}


def same_init(row: dict, config) -> bool:
    """Whether a stored row (this script's or experiments/transfer.py's) has the O2V head init
    `config` would train with; always for the other algos."""
    return o2v_init_of(row) == init_record(config).get("o2v_init")


def config_record(config) -> dict:
    """A result row's whole config, so that a later change of any default finds the row stale."""
    from o2v_jax.config import to_dict

    return {"config": to_dict(config)}


def provenance_record(summary: dict) -> dict:
    """The package versions and host of the run behind a row (absent from runs before session 27),
    since a rerun on another host or stack is a fresh draw, not a replay."""
    return {key: summary[key] for key in ("versions", "host") if key in summary}


def same_config(row: dict, config) -> bool:
    """Whether a stored row trained `config`, its step budget aside (`up_to_date` lets a longer
    run answer a shorter one). Rows written before rows recorded their config (sessions 1-21)
    know only their O2V head init, the one default that changed while they were written."""
    return not stale_fields(row, config)


def up_to_date(old: dict | None, config, device: str) -> bool:
    """Whether a stored row (this script's or experiments/transfer.py's) answers this call: same
    device, seed count and envs, the same config (for rows without one, the same O2V head init),
    and at least the steps; a transfer row must switch task at the same step (the run's, rounded
    up to whole chunks; rows record that one), since a longer first task is another experiment,
    not a longer run."""
    if not old or old["device"] != device or old["seeds"] != config.num_seeds \
            or old.get("num_envs", config.num_envs) != config.num_envs:
        return False
    if "steps_per_task" in old:
        long_enough = old["steps_per_task"] == config.switch_step
    else:
        long_enough = old["steps"] >= config.total_steps
    return long_enough and same_config(old, config)


def ablation_base(record: dict, row: dict) -> dict | None:
    """The row an ablation changed one thing of. For one that also names an O2V init
    (`... o2v_init=lecun_normal`: run before the orthogonal default), the row of that init alone,
    itself an ablation, where there is one; else an ablation with one change fewer (so
    `... num_envs=256 solver_ls_iterations=8` sits beside `... solver_ls_iterations=8`);
    else the task's protocol row (None where neither exists). Of these, the first on the row's
    own device, where one is: a CPU row beside a CPU row, not the GPU's row of its init. Once the
    protocol row has moved to the other device, its old row (`... device=cpu`) is the base on this one."""
    changes = list(row_changes(row))
    ablations = record.get("ablations", {})
    inits, candidates = init_changes(changes), []
    if inits and len(changes) > len(inits):
        candidates.append(ablations.get(pair_key(row["task"], row["algo"], tuple(inits))))
    if len(changes) > 1:
        candidates += [ablations.get(pair_key(row["task"], row["algo"], tuple(c for c in changes if c != dropped)))
                       for dropped in changes]
    aside = f"device={device_class(row.get('device', ''))}"
    if aside not in changes:
        candidates.append(ablations.get(pair_key(row["task"], row["algo"], (aside,))))
    candidates = [c for c in candidates + [record["pairs"].get(pair_key(row["task"], row["algo"]))] if c is not None]
    same_device = [c for c in candidates if c.get("device") == row.get("device")]
    return (same_device or candidates or [None])[0]


def retire_replaced(pairs: dict, ablations: dict, key: str, row: dict) -> None:
    """Before `row` takes the protocol key `key` of `pairs`: move the row there to `ablations` where
    it measured something `row` does not repeat, so that a rerun, here or merged from a GPU call,
    keeps it beside its replacement:
    - an O2V row of another head init (the LeCun rows from before session 21) goes under that init
      ('humanoidstandup/o2v o2v_init=lecun_normal');
    - a row of the other kind of device (a CPU row replaced by a GPU row, each at its device's
      protocol shape, or the reverse) goes under its device ('halfcheetah/o2v device=cpu'), so a
      task's agents can all move to one device without losing a measured row.
    Another row of the same init and device kind is a rerun and just replaces. ValueError, nothing
    moved, where a row is already under the new key."""
    old = pairs.get(key)
    if old is None:
        return
    init = o2v_init_of(old)
    other_init = init is not None and init != o2v_init_of(row)
    other_device = device_class(old["device"]) != device_class(row["device"])
    if not (other_init or other_device):
        return
    moved = dict(old)
    if other_init:
        moved.update(set=sorted(set_changes(old) + [f"o2v_init={init}"]), o2v_init=init)
    if other_device:
        moved["other_device"] = True
    moved_key = row_key(moved)
    if moved_key in ablations:
        what = f"its {init} row" if other_init else "its row"
        raise ValueError(f"{key}'s {what} would move to the ablation {moved_key!r}, which holds a row already")
    ablations[moved_key] = moved


def promote(record: dict, change: str) -> list[str]:
    """The protocol's O2V init became `change` ('o2v_init=orthogonal'): each ablation row run with
    it takes the place of its task's protocol row, which moves to the ablations under the init it
    ran with, and every other O2V ablation of another init gets that init in its key and `set`
    ('swimmer/o2v dropout=0.2 o2v_init=lecun_normal'), so no measured row is lost or read as the
    new protocol's. Returns the tasks promoted."""
    field, _, value = change.partition("=")
    if field != "o2v_init":
        raise ValueError(f"--promote knows only o2v_init=VALUE (the one field rows record), got {change!r}")
    ablations, done = record.setdefault("ablations", {}), []
    for key in [k for k, r in ablations.items() if row_changes(r, k) == (change,)]:
        row = ablations.pop(key)
        protocol_key = pair_key(row["task"], row["algo"])
        new = dict({k: v for k, v in row.items() if k != "set"}, o2v_init=value)
        retire_replaced(record["pairs"], ablations, protocol_key, new)
        record["pairs"][protocol_key] = new
        done.append(row["task"])
    for key in list(ablations):
        row = ablations[key]
        named = set_changes(row, key)
        init = o2v_init_of(dict(row, set=named))
        if init is None or init == value or init_changes(named):
            continue
        moved = dict(row, set=sorted(named + [f"o2v_init={init}"]), o2v_init=init)
        new_key = row_key(moved)
        if new_key in ablations:
            raise ValueError(f"--promote would overwrite the ablation {new_key!r} with {key!r}; nothing written")
        del ablations[key]
        ablations[new_key] = moved
    return done


def pair_config(task: str, algo: str, args):
    """The protocol's config for one pair, with the ablation's `--set` changes."""
    from o2v_jax import presets
    from o2v_jax.config import with_overrides

    config = replace(presets.paper(task, algo, args.num_envs), num_seeds=args.seeds,
                     first_seed=getattr(args, "first_seed", 0), total_steps=args.steps)
    return with_overrides(config, args.set)


def run_pair(task: str, algo: str, args, runs_dir: Path) -> dict:
    import jax

    from o2v_jax.evaluate import evaluate

    config = pair_config(task, algo, args)
    device = jax.devices()[0].device_kind
    # seeds 5-9 never resume the checkpoint of seeds 0-4, nor 256 envs one of 64
    out = run_dir(runs_dir, task, algo, tuple(args.set) + shape_changes(config.num_envs, device)
                  + ((f"first_seed={config.first_seed}",) if config.first_seed else ()))
    t0 = time.perf_counter()
    summary, records = train_or_resume(config, out)
    finals = final_returns(records, config.steps_total, PROTOCOL["final_window"])
    ev = evaluate(out, episodes=args.eval_episodes, deterministic=True, write=True)
    steps = [r["step"] for r in records]
    per_seed_curves = [[r["episode_return_per_seed"][s] for r in records] for s in range(args.seeds)]
    to90 = []
    for s, curve in enumerate(per_seed_curves):
        valid = [c for c in curve if c is not None]
        to90.append(None if not valid or finals[s] is None else steps_to_fraction(steps, curve, finals[s], valid[0]))
    return {
        "task": task, "algo": algo, "seeds": args.seeds, "steps": config.steps_total, "num_envs": config.num_envs,
        "unroll_length": config.unroll_length, "device": device,
        "final_return": finals, "eval_return": ev["mean_return_per_seed"], "steps_to_90pct": to90,
        "curve": {"step": steps, "return_per_seed": per_seed_curves},
        "params": count_params(config), "wall_s": round(time.perf_counter() - t0, 1),
        # wall_s times this call only; a resumed run's training wall over all its parts is the run's own
        "resumed_from_step": summary["resumed_from_step"], "train_wall_s": summary["wall_time_s"],
        "compile_s": summary["compile_s"], "sps_train": summary["sps_train"],
        **({"set": sorted(args.set)} if args.set else {}),
        **({"first_seed": config.first_seed} if config.first_seed else {}),
        **init_record(config), **config_record(config), **provenance_record(summary),
    }


def stale_fields(row: dict, config) -> list[str]:
    """The config fields (`hparams.x` for HParams) on which a stored row differs from `config`,
    the step budget aside. Rows without a recorded config (before session 22) know their O2V head init
    and, as they predate it, that their episodes were not staggered (`stagger_episodes`)."""
    if "config" not in row:
        return ([] if same_init(row, config) else ["o2v_init"]) + (["stagger_episodes"] if config.stagger_episodes else [])
    from o2v_jax.config import from_dict, to_dict

    def flat(config_dict):
        hparams = config_dict.pop("hparams", {})
        return {**config_dict, **{f"hparams.{k}": v for k, v in hparams.items()}}

    # Through from_dict, so a field added after the row was written takes its default (adding a
    # field keeps the old behaviour as the default), as a run's config.json does on reload.
    stored, wanted = flat(to_dict(from_dict(row["config"]))), flat(to_dict(config))
    return sorted(k for k in stored.keys() | wanted.keys() if k != "total_steps" and stored.get(k) != wanted.get(k))


def todo(record: dict, tasks, algos, seeds: int, steps: int) -> list[dict]:
    """What the protocol still lacks, task by task: each (task, algo) pair with no row, fewer
    seeds or steps than asked, or a config the protocol no longer trains (its differing fields),
    judged against the protocol's config at the row's own envs per seed (GPU rows have 256, CPU
    rows 64: both are the protocol). Rows that answer it are left out."""
    missing = []
    for task in tasks:
        for algo in algos:
            row = record["pairs"].get(pair_key(task, algo))
            if row is None:
                missing.append({"key": pair_key(task, algo), "task": task, "algo": algo, "why": "no row"})
                continue
            # the seed count is judged on its own (a 5-seed row is short, not another config)
            config = pair_config(task, algo, argparse.Namespace(
                num_envs=row.get("num_envs", PROTOCOL["num_envs_cpu"]), seeds=row["seeds"], steps=steps, set=[]))
            why = seed_shortfall(row, seeds)
            if row["steps"] < steps:
                why.append(f"{row['steps']:,} of {steps:,} steps")
            stale = stale_fields(row, config)
            if stale:
                why.append("config differs: " + ", ".join(stale))
            if why:
                missing.append({"key": pair_key(task, algo), "task": task, "algo": algo, "why": "; ".join(why),
                                "device": row["device"], **extension(row, seeds, why)})
    return missing


def print_todo(missing: list[dict], seeds: int, command: str = "python -m experiments.mujoco_1m --tasks",
               group: str = "task", kind: str = "") -> None:
    """The missing rows (this script's `todo` or experiments/transfer.py's) and, per `group`
    (task or pair; one process each), the `command` that fills them on a machine of `kind`."""
    on = f" on a {kind}" if kind else ""
    if not missing:
        print(f"nothing to do: every pair has a row of the protocol{on}", flush=True)
        return
    for m in missing:
        print(f"{m['key']}: {m['why']}" + (f" (row: {m['device']})" if "device" in m else ""))
    print(f"\ncommands{on} (a row short only of seeds gets the rest with --first-seed; --merge appends them):")
    for name, first in dict.fromkeys((m[group], m.get("first_seed", 0)) for m in missing):
        algos = " ".join(m["algo"] for m in missing if (m[group], m.get("first_seed", 0)) == (name, first))
        more = f" --first-seed {first} --seeds {seeds - first}" if first else f" --seeds {seeds}"
        print(f"  {command} {name} --algos {algos}{more}", flush=True)


def mean_se(values) -> dict:
    v = np.array([x for x in values if x is not None], float)
    if v.size == 0:
        return {"mean": None, "se": None, "std": None, "n": 0}
    se = float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else None
    std = float(v.std(ddof=1)) if v.size > 1 else None
    return {"mean": float(v.mean()), "se": se, "std": std, "n": int(v.size)}


def summarize(pairs: dict) -> dict:
    summary = {}
    for r in pairs.values():
        s = mean_se(r["final_return"])
        s["eval_mean"] = mean_se(r["eval_return"])["mean"]
        steps90 = [x for x in r["steps_to_90pct"] if x is not None]
        s["median_steps_to_90pct"] = float(np.median(steps90)) if steps90 else None
        s["params"] = r["params"]
        s.update(early_of(r))
        summary.setdefault(r["task"], {})[r["algo"]] = s
    return summary


def load(path: Path) -> dict:
    if path.exists():
        return keyed(json.loads(path.read_text()))
    return {"protocol": PROTOCOL, "pairs": {}, "param_counts": {}}


def protocol_num_envs(requested: int | None) -> int | None:
    """Envs per seed for this device (this script's and experiments/transfer.py's `--num-envs`):
    `requested`, or the protocol's default (a CPU pays per env, a GPU per sequential step);
    None, after one error line, if it does not divide the paper's 8192 samples per update."""
    import jax

    if requested is None:
        requested = protocol_envs(jax.default_backend())
    if requested < 1 or 8192 % requested:
        print(f"error: --num-envs must divide 8192 (the paper's samples per update), got {requested}",
              file=sys.stderr)
        return None
    return requested


def configs_valid(configs) -> bool:
    """Validate every config a call will train (this script's or experiments/transfer.py's),
    ablation changes included, before anything compiles; False after one error line."""
    from o2v_jax.config import ConfigError, validate

    try:
        for config in configs:
            validate(config)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return False
    return True


def write_record(record: dict, path: Path, summary: dict) -> None:
    """Write a results file (this script's or experiments/transfer.py's) with its summary and
    the devices its pairs ran on."""
    record["summary"] = summary
    devices = sorted({r["device"] for r in record["pairs"].values()})
    record["device"] = ", ".join(devices) if devices else None
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))


def save(record: dict, path: Path) -> None:
    write_record(record, path, summarize(record["pairs"]))


# what each part of a row extended by `--first-seed` keeps of its own run
PART_FIELDS = ("device", "wall_s", "train_wall_s", "compile_s", "sps_train", "resumed_from_step", "versions", "host")


def seeds_from(row: dict) -> str:
    """' from seed N' for a row of seeds N.. (`--first-seed N`), '' for a row from seed 0."""
    return f" from seed {row['first_seed']}" if row.get("first_seed") else ""


def not_extendable(key: str, old: dict | None, first: int) -> str:
    """Why seeds first.. cannot extend `old` ('' if they can): it must be a row of exactly
    `first` seeds from seed 0. extend_row's first test, and extend_refusal's (main's before training)."""
    if old is not None and old["seeds"] == first and not old.get("first_seed", 0):
        if "config" not in old:
            return (f"{key}: its row of {first} seeds records no config (written before session 22), so seeds "
                    f"from {first} on cannot be checked to train what it trained; run all the seeds again instead")
        return ""
    have = "no row" if old is None else f"a row of {old['seeds']} seeds{seeds_from(old)}"
    return f"{key}: seeds from {first} on extend a row of {first} seeds; the results have {have}"


def seed_shortfall(row: dict, seeds: int) -> list[str]:
    """What `todo` (this script's or experiments/transfer.py's) says of a row with fewer than
    `seeds` seeds: the count, and where the row records no config, that it cannot be extended."""
    if row["seeds"] >= seeds:
        return []
    return [f"{row['seeds']} of {seeds} seeds"] + ([] if "config" in row else ["no config recorded to extend"])


def extension(row: dict, seeds: int, why: list[str]) -> dict:
    """`todo`'s {'first_seed': N} for a row whose only lack (`why`) is seeds, and one that can be
    extended (seed_shortfall says so in one line): its command extends it with --first-seed
    rather than training it again; {} otherwise."""
    shortfall = seed_shortfall(row, seeds)
    return {"first_seed": row["seeds"]} if len(shortfall) == 1 and why == shortfall else {}


def first_seed_refused(table: dict, wanted, first: int, device: str) -> bool:
    """Whether a call for seeds `first`.. (`--first-seed`) on `device` must stop before any training
    (one error line per row) because a row it would extend is one extend_row refuses: of another
    seed count, device, config, envs or steps. `wanted` is (key, config) per row of the call, this
    script's or experiments/transfer.py's."""
    why = [extend_refusal(key, table.get(key), config, first, device) for key, config in wanted
           if first and extends(table.get(key), first, alone_ok=True)]
    for line in filter(None, why):
        print(f"error: --first-seed {first}: {line}", file=sys.stderr)
    return any(why)


def extend_refusal(key: str, old: dict | None, config, first: int, device: str) -> str:
    """Why the row of seeds `first`.. that `config` trains on `device` could not extend `old` ('' if
    it can): the test extend_row makes after the training, made before it."""
    why = not_extendable(key, old, first)
    if why:
        return why
    if old.get("device") != device:
        return (f"{key}: its row of {first} seeds ran on {old.get('device')} and this call runs on {device}; "
                f"a row's seeds share one device, so run seeds {first}.. there (or all the seeds here)")
    base = replace(config, num_seeds=first, first_seed=0)
    stale = stale_fields(old, base)
    if stale:
        return f"{key}: its row of {first} seeds trained another config (it differs in {', '.join(stale)})"
    if not up_to_date(old, base, device):
        return f"{key}: its row of {first} seeds ran other envs per seed or steps than this call"
    return ""


def retire_refused(record: dict, args, device: str) -> bool:
    """Whether a protocol call on `device` must stop before any training (one error line) because
    a row it would replace, of another O2V init or device kind, has nowhere to go (retire_replaced's
    test), so that no trained row is lost to the error."""
    try:
        for task in args.tasks:
            for algo in args.algos:
                retire_replaced(record["pairs"], dict(record.get("ablations", {})), pair_key(task, algo),
                                {"algo": algo, "device": device, **init_record(pair_config(task, algo, args))})
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return True
    return False


def extends(old: dict | None, first: int, alone_ok: bool) -> bool:
    """Whether put_row makes a row of seeds `first`.. extend `old` (extend_row) rather than
    replace it: not for seeds from 0, nor a rerun of the same seeds, nor (alone_ok) where no row is."""
    return bool(first) and not (old is None and alone_ok) and (old is None or old.get("first_seed", 0) != first)


@dataclass(frozen=True)
class RowShape:
    """What extend_row joins and compares of a results file's rows (this script's, or
    experiments/transfer.py's TRANSFER_ROWS)."""

    per_seed: tuple[str, ...]  # per-seed lists, concatenated
    same: tuple[str, ...]  # fields the two parts must agree on


MUJOCO_ROWS = RowShape(per_seed=("final_return", "eval_return", "steps_to_90pct"),
                       same=("device", "num_envs", "steps", "set"))


def extend_row(old: dict | None, new: dict, key: str | None = None, shape: RowShape = MUJOCO_ROWS) -> dict:
    """The row of seeds 0..N-1 with a row of seeds N.. (`--first-seed N`) appended: per-seed
    lists and curves concatenated, wall times summed, each part's own device, timings, versions
    and host under `parts`; `shape` names the per-seed lists and the fields both must share (this
    script's: device, envs, steps, ablation changes; transfer.py's TRANSFER_ROWS). ValueError unless
    `old` has exactly N seeds and agrees on those fields, the log points and the config (for rows
    without a config, the same O2V init). `key` names the row in errors (default: its pair_key)."""
    from o2v_jax.config import from_dict, to_dict

    key = key or row_key(new)
    first = new["first_seed"]
    why = not_extendable(key, old, first)
    if why:
        raise ValueError(why)
    for field in shape.same:
        if old.get(field) != new.get(field):
            raise ValueError(f"{key}: the rows differ in {field} ({old.get(field)!r} vs {new.get(field)!r})")
    if old["curve"]["step"] != new["curve"]["step"]:
        raise ValueError(f"{key}: the rows were logged at different steps")
    stale = stale_fields(old, replace(from_dict(new["config"]), num_seeds=first, first_seed=0))
    if stale:
        raise ValueError(f"{key}: the rows' configs differ in {', '.join(stale)}")

    def part(row, first_seed):
        return {"first_seed": first_seed, "seeds": row["seeds"], **{k: row[k] for k in PART_FIELDS if k in row}}

    seeds = old["seeds"] + new["seeds"]
    merged = dict(old, seeds=seeds, parts=old.get("parts", [part(old, 0)]) + [part(new, first)],
                  wall_s=round(old["wall_s"] + new["wall_s"], 1),
                  curve={"step": old["curve"]["step"],
                         "return_per_seed": old["curve"]["return_per_seed"] + new["curve"]["return_per_seed"]},
                  **{k: old[k] + new[k] for k in shape.per_seed})
    if "train_wall_s" in old and "train_wall_s" in new:
        merged["train_wall_s"] = round(old["train_wall_s"] + new["train_wall_s"], 2)
    else:
        merged.pop("train_wall_s", None)
    if "config" in old:
        merged["config"] = to_dict(replace(from_dict(old["config"]), num_seeds=seeds))
    return merged


def put_row(table: dict, key: str, row: dict, alone_ok: bool = False, shape: RowShape = MUJOCO_ROWS) -> None:
    """Put a result row under `key`: a row of seeds N.. (`--first-seed N`) extends the row of
    seeds 0..N-1 there (extend_row), replaces an earlier row of the same seeds N.. (a rerun) and,
    with `alone_ok` (a side file of these seeds only), stands alone where there is no row; any
    other row replaces its key's."""
    old = table.get(key)
    if extends(old, row.get("first_seed", 0), alone_ok):
        row = extend_row(old, row, key, shape)
    table[key] = row


def merge(record: dict, side: dict) -> None:
    """Add a side file's pairs (another run's --out: a GPU call's, a second CPU job's) to
    `record`, replacing pairs and ablations of the same key (a row of seeds N.. from
    `--first-seed N` extends its row instead), and its parameter counts (mujoco_1m's files).
    ValueError, with `record` unchanged, if a row of seeds N.. has no row of N seeds to extend."""
    side = keyed(side)
    tables = {name: dict(record.get(name, {})) for name in ("pairs", "ablations")}
    for name in tables:
        for key, row in side.get(name, {}).items():
            if name == "pairs":
                retire_replaced(tables["pairs"], tables["ablations"], key, row)
            put_row(tables[name], key, row)
    record.update({name: table for name, table in tables.items() if table or name in record})
    for task, counts in side.get("param_counts", {}).items():
        record.setdefault("param_counts", {}).setdefault(task, {}).update(counts)


def merge_files(record: dict, paths, merge_one=merge) -> bool:
    """`--merge`: merge every side file into `record` (`merge_one(record, side)`: this script's
    `merge` or experiments/transfer.py's); False (one error line, nothing merged) if any is
    missing or cannot be merged."""
    missing = [f for f in paths if not Path(f).is_file()]
    if missing:
        print(f"error: no such file to merge: {', '.join(missing)}", file=sys.stderr)
        return False
    merged = json.loads(json.dumps(record))  # into a copy, so that a failure leaves `record` as it was
    try:
        for f in paths:
            merge_one(merged, json.loads(Path(f).read_text()))
    except ValueError as err:
        print(f"error: {err}; nothing merged", file=sys.stderr)
        return False
    record.clear()
    record.update(merged)
    return True


def fmt(x, digits=1):
    return "—" if x is None else f"{x:,.{digits}f}"


def early_mark(s: dict) -> str:
    """' @786k' for a summary entry whose final return was taken before its window, else ''."""
    step = s.get("early_final_step")
    return "" if step is None else f" @{step // 1000}k"


def write_section(readme: Path, name: str, text: str) -> None:
    """Replace what lies between `<!-- RESULTS:name -->` and its end marker in `readme`
    (appending the markers if they are missing)."""
    start, end = f"<!-- RESULTS:{name} -->", f"<!-- /RESULTS:{name} -->"
    old = readme.read_text() if readme.exists() else f"{start}\n{end}\n"
    if start not in old:
        old += f"\n{start}\n{end}\n"
    head, rest = old.split(start, 1)
    tail = rest.split(end, 1)[1]
    readme.write_text(f"{head}{start}\n{text}\n{end}{tail}")


def mean_curve(curve: dict) -> tuple[np.ndarray, np.ndarray]:
    """(steps, seed-mean return) of a results curve, leaving out log points at which no
    episode of any seed ended (synchronised 1000-step episodes end only every few chunks)."""
    curves = np.array([[np.nan if v is None else v for v in c] for c in curve["return_per_seed"]], float)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(curves, axis=0)
    finite = np.isfinite(mean)
    return np.asarray(curve["step"])[finite], mean[finite]


def report(record: dict, readme: Path, plots_dir: Path) -> None:
    # from the rows, as the stored summary of a file written by older code lacks newer fields
    summary = summarize(record["pairs"])
    lines = [f"Device: {record.get('device')}; {PROTOCOL['steps']:,} steps per seed. Final return = mean "
             "training-episode return over the last 10% of steps, mean ± s.e. over seeds (n).", "",
             "| task | " + " | ".join(ALGOS) + " | O2V/PPO here | O2V/PPO authors | device |",
             "|---|" + "---|" * (len(ALGOS) + 3)]
    for task in AUTHORS:
        if task not in summary:
            continue
        row = summary[task]
        cells = []
        for algo in ALGOS:
            s = row.get(algo)
            stored = record["pairs"].get(pair_key(task, algo))
            mark = " †" if stored is not None and o2v_init_of(stored) == "lecun_normal" else ""
            cells.append("" if s is None else f"{fmt(s['mean'])} ± {fmt(s['se'])} ({s['n']}){mark}{early_mark(s)}")
        here = (row["o2v"]["mean"] / row["ppo"]["mean"]) if "o2v" in row and "ppo" in row and row["ppo"]["mean"] else None
        apart = here is not None and early_mark(row["o2v"]) != early_mark(row["ppo"])
        authors = AUTHORS[task]["o2v"] / AUTHORS[task]["ppo"]
        devices = ", ".join(sorted({r["device"] for r in record["pairs"].values() if r["task"] == task}))
        lines.append(f"| {task} | " + " | ".join(cells) + f" | {fmt(here, 2)}{' ‡' if apart else ''} | "
                     f"{authors:.2f} | {devices} |")
    if any(o2v_init_of(r) == "lecun_normal" for r in record["pairs"].values()):
        lines += ["", "† O2V with Flax's LeCun-normal head init, the default before session 21 (now the "
                  "baselines' orthogonal init, `o2v_init`); a rerun of the protocol replaces these rows."]
    # The ablations table below marks its early rows too, so the key must stay while any of them does.
    if (any(early_mark(s) for row in summary.values() for s in row.values())
            or any(early_mark(early_of(r)) for r in record.get("ablations", {}).values())):
        lines += ["", "@S: no episode ended in the row's last 10% of steps, so its final return is that of the episodes "
                  "that ended at step S (with 256 envs per seed every 1,000-step episode ends on the same step, "
                  "every ~262k steps); set it beside another row at that step (the curves), not beside a final "
                  "return from the last 10%. ‡: O2V's and PPO's final returns come from different steps."]
    lines += ["", "![learning curves, mean over seeds](results/mujoco_1m_curves.png)", "",
              "(Mean over seeds of the training-episode return at each log point, every 32,768 steps, "
              "where episodes ended. On the tasks without early termination every env ends its 1,000-step "
              "episode on the same step, so the GPU rows (256 envs x 32 steps) have a point only every ~260k steps.)"]
    counts = record.get("param_counts", {})
    if counts:
        lines += ["", "Parameters per agent (this engine's networks, the paper's sizes: K=4, d=40, 64-64):", "",
                  "| task | " + " | ".join(ALGOS) + " | O2V / DAC |", "|---|" + "---|" * (len(ALGOS) + 1)]
        for task, c in counts.items():
            ratio = c["o2v"] / c["dac"] if "o2v" in c and "dac" in c else None
            lines.append(f"| {task} | " + " | ".join(f"{c.get(a, 0):,}" for a in ALGOS) + f" | {fmt(ratio, 3)} |")
    ablations = record.get("ablations", {})
    if ablations:
        lines += ["", "Ablations (`--set FIELD=VALUE`: the protocol with config changes; `num_envs=N`: a `--num-envs` "
                  "other than the device's protocol, 64 on a CPU and 256 on a GPU; `device=cpu`: a protocol row "
                  "of the other kind of device, moved here when its task's row was run on this one), each beside "
                  "the row it changed "
                  "one thing of: for one that also names an `o2v_init`, the row of that init; else an ablation with one "
                  "change fewer; else the protocol's row:",
                  "", "| ablation | final return | eval | row it changed | device |", "|---|---|---|---|---|"]
        for key, r in ablations.items():
            s, base_row = mean_se(r["final_return"]), ablation_base(record, r)
            base = None if base_row is None else mean_se(base_row["final_return"])
            base_cell = ("" if base is None else
                         f"{fmt(base['mean'])} ± {fmt(base['se'])} ({base['n']}){early_mark(early_of(base_row))}")
            lines.append(f"| {key} | {fmt(s['mean'])} ± {fmt(s['se'])} ({s['n']}){early_mark(early_of(r))} | "
                         f"{fmt(mean_se(r['eval_return'])['mean'])} | {base_cell} | {r['device']} |")
    write_section(readme, "mujoco_1m", "\n".join(lines))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    tasks = sorted({r["task"] for r in record["pairs"].values()})
    if not tasks:
        return
    cols = min(5, len(tasks))
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.6 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        for algo in ALGOS:
            r = record["pairs"].get(f"{task}/{algo}")
            if r is None:
                continue
            ax.plot(*mean_curve(r["curve"]), label=algo)
        ax.set_title(task, fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=7)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.tight_layout()
    plots_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(plots_dir / "mujoco_1m_curves.png", dpi=100)
    plt.close(fig)  # pyplot keeps every figure open otherwise; the tests write dozens


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.mujoco_1m", description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=None, help="default: the first batch (configs/mujoco_1m.json)")
    p.add_argument("--algos", nargs="+", default=None, help="default: the first batch (configs/mujoco_1m.json)")
    p.add_argument("--seeds", type=int, default=PROTOCOL["seeds"])
    p.add_argument("--steps", type=int, default=PROTOCOL["steps"])
    p.add_argument("--first-seed", type=int, default=0, metavar="N",
                   help="train seeds N..N+SEEDS-1 (e.g. --first-seed 5 --seeds 5 for a five-seed row): the row "
                        "extends the pair's row of N seeds, in --out or on --merge")
    p.add_argument("--num-envs", type=int, default=None,
                   help="envs per seed, each taking 8192/N steps per update (default, the protocol: 256 on a GPU, "
                        "64 on a CPU); another N is an ablation, kept under `ablations` as `num_envs=N`")
    p.add_argument("--eval-episodes", type=int, default=PROTOCOL["eval_episodes"])
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--runs-dir", default="runs/mujoco_1m")
    p.add_argument("--params-only", action="store_true", help="record parameter counts of every task x algo")
    p.add_argument("--report", action="store_true", help="only rebuild the README table and plots")
    p.add_argument("--todo", action="store_true",
                   help="list the pairs of --tasks x --algos (default all ten tasks, all five algos) that have "
                        "no row of the protocol yet, with the commands that fill them; trains nothing")
    p.add_argument("--merge", nargs="+", metavar="FILE", default=None,
                   help="add the pairs of side files (other runs' --out) to --out, then rebuild the report")
    p.add_argument("--promote", metavar="o2v_init=VALUE", default=None,
                   help="the protocol's O2V init is now VALUE: its ablation rows replace the protocol's O2V "
                        "rows, which move to the ablations, then rebuild the report")
    p.add_argument("--re-eval", action="store_true",
                   help="recompute the deterministic eval of pairs already run, from their run directories")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change one TrainConfig or HParams field (repeatable), e.g. max_action_std=1 or "
                        "option_entropy_coef=0: an ablation, "
                        "kept under `ablations` beside the protocol's rows")
    args = p.parse_args(argv)
    if args.tasks is None:
        args.tasks = PROTOCOL["tasks_first"] + (PROTOCOL["tasks_rest"] if args.todo else [])
    if args.algos is None:
        args.algos = list(ALGOS) if args.todo else PROTOCOL["algos_first"]
    from o2v_jax.agents import AGENT_NAMES
    from o2v_jax.envs import ENV_NAMES
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for(args.tasks)  # the tasks share one process, hence one XLA setting
    bad = [t for t in args.tasks if t not in ENV_NAMES] + [a for a in args.algos if a not in AGENT_NAMES]
    if bad:
        print(f"error: unknown task/algo {bad}; tasks: {', '.join(ENV_NAMES)}; algos: {', '.join(AGENT_NAMES)}",
              file=sys.stderr)
        return 2
    try:
        record = load(Path(args.out))
    except ValueError as err:
        print(f"error: {args.out}: {err}", file=sys.stderr)
        return 2
    if args.todo:
        print_todo(todo(record, args.tasks, args.algos, args.seeds, args.steps), args.seeds)
        return 0
    import jax

    if any(item.partition("=")[0].strip() == "num_envs" for item in args.set):
        print("error: give envs per seed with --num-envs N, which keeps the paper's 8192 samples per update "
              "(N envs x 8192/N steps), not --set num_envs", file=sys.stderr)
        return 2
    args.num_envs = protocol_num_envs(args.num_envs)
    if args.num_envs is None:
        return 2
    if not configs_valid(pair_config(task, algo, args) for task in args.tasks for algo in args.algos):
        return 2
    device = jax.devices()[0].device_kind
    # a --num-envs other than this device's protocol is an ablation, keyed apart from the protocol's row
    changes = tuple(args.set) + shape_changes(args.num_envs, device)
    out = Path(args.out)
    readme, plots = HERE / "README.md", HERE / "results"
    if out.resolve() != RESULTS.resolve():  # a side run (another --out) leaves the committed report alone
        readme, plots = out.with_suffix(".md"), out.parent
    if args.merge:
        if not merge_files(record, args.merge):
            return 2
        save(record, out)
    if args.promote:
        try:
            print("promoted:", ", ".join(promote(record, args.promote)) or "nothing", flush=True)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        save(record, out)
    if args.report or args.merge or args.promote:
        report(record, readme, plots)
        return 0
    from o2v_jax import presets

    if args.re_eval:
        from o2v_jax.evaluate import evaluate

        for task in args.tasks:
            for algo in args.algos:
                key, run = pair_key(task, algo, changes), run_dir(args.runs_dir, task, algo, changes)
                table = record.get("ablations", {}) if changes else record["pairs"]
                if key not in table or not run.exists():
                    print(f"{key}: no result or no run directory {run}, skipped", flush=True)
                    continue
                ev = evaluate(run, episodes=args.eval_episodes, deterministic=True, write=True)
                table[key]["eval_return"] = ev["mean_return_per_seed"]
                print(f"{key}: eval {fmt(mean_se(ev['mean_return_per_seed'])['mean'])}", flush=True)
        save(record, out)
        report(record, readme, plots)
        return 0
    if args.params_only:
        for task in args.tasks:
            record["param_counts"][task] = {a: count_params(presets.paper(task, a, args.num_envs)) for a in args.algos}
            print(task, record["param_counts"][task], flush=True)
        save(record, out)
        report(record, readme, plots)
        return 0
    from o2v_jax.run import NonFiniteError, RunInterrupted

    table = record.setdefault("ablations", {}) if changes else record["pairs"]
    wanted = [(pair_key(t, a, changes), pair_config(t, a, args)) for t in args.tasks for a in args.algos]
    if first_seed_refused(table, wanted, args.first_seed, device):
        return 2
    if not changes and retire_refused(record, args, device):
        return 2
    for task in args.tasks:
        for algo in args.algos:
            key = pair_key(task, algo, changes)
            old = table.get(key)
            # a row of seeds N.. answers only a call for seeds N.., never the row of 0..N-1 it extends
            if old is not None and old.get("first_seed", 0) == args.first_seed \
                    and up_to_date(old, pair_config(task, algo, args), device):
                print(f"{key}: already in {out}, skipped", flush=True)
                continue
            try:
                r = run_pair(task, algo, args, Path(args.runs_dir))
            except RunInterrupted as err:
                return cut_off(key, err)
            except NonFiniteError as err:
                return failed(key, err)
            if not changes:
                retire_replaced(table, record.setdefault("ablations", {}), key, r)
            put_row(table, key, r, alone_ok=True)
            s = mean_se(r["final_return"])
            print(f"{key}: final {fmt(s['mean'])} ± {fmt(s['se'])} (n={s['n']}), eval "
                  f"{fmt(mean_se(r['eval_return'])['mean'])}, {r['wall_s']:.0f}s ({r['sps_train']:,.0f} SPS)",
                  flush=True)
            save(record, out)
    report(record, readme, plots)
    return 0


if __name__ == "__main__":
    from o2v_jax.train import run_command

    run_command(main, "; the same command resumes it (pairs before it are saved)")
