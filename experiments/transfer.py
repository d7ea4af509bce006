"""The paper's transfer experiment: six DM Control pairs (MuJoCo Playground on MJX), 1M steps on
task 1, then 1M on task 2 with everything carried over; O2V vs PPO vs DAC, seeds vmapped.

    python -m experiments.transfer                                   # all pairs, o2v ppo dac, 10 seeds (GPU)
    python -m experiments.transfer --pairs cheetah --algos o2v --freeze-embeddings
    python -m experiments.transfer --pairs reacher --max-action-std 1   # action std <= 1
    python -m experiments.transfer --report
    python -m experiments.transfer --todo --device gpu               # what the GPU rows still lack, with commands
    python -m experiments.transfer --merge side.json            # add another run's --out to the results
    python -m experiments.transfer --pairs fish --first-seed 3 --seeds 2   # seeds 3-4, appended to the 3-seed rows

Each (pair, algo) is one `o2v_jax.run.train` call with `transfer_env` set (the paper protocol of
`presets.paper`, 2M steps, switch at 1M). Task-k return = the mean training-episode return over
the last 10% of that task's steps (as in experiments/mujoco_1m.py). Results go to
experiments/results/transfer.json after every pair; pairs already there are skipped, and a pair
cut off by a time limit resumes from its checkpoint in --runs-dir (same config only).
"""

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from experiments.mujoco_1m import (RowShape, config_record, cut_off, device_class, early_final_step, extension, failed,
                                   final_returns, first_seed_refused, fmt, init_record, mean_curve, mean_se, merge_files,
                                   o2v_init_of, print_todo, protocol_envs, provenance_record, put_row, seed_shortfall,
                                   stale_fields, train_or_resume, up_to_date, write_record, write_section)

HERE = Path(__file__).parent
RESULTS = HERE / "results" / "transfer.json"
# REFERENCE.md: the authors' returns at the end of task 1 -> end of task 2.
AUTHORS = {
    "cartpole": {"o2v": (857.9, 966.2), "ppo": (869.3, 826.4), "dac": (899.6, 974.1)},
    "reacher": {"o2v": (694.2, 673.2), "ppo": (528.8, 330.6), "dac": (653.1, 519.0)},
    "cheetah": {"o2v": (285.2, 235.1), "ppo": (290.0, 73.1), "dac": (265.0, 211.3)},
    "fish": {"o2v": (673.3, 570.1), "ppo": (434.4, 287.3), "dac": (670.5, 503.9)},
    "walker1": {"o2v": (928.0, 478.6), "ppo": (743.8, 235.2), "dac": (917.8, 586.6)},
    "walker2": {"o2v": (380.3, 407.8), "ppo": (208.4, 72.6), "dac": (266.1, 360.8)},
}
WINDOW = 0.1
# what a row of seeds N.. (--first-seed N) appends to the pair's row of seeds 0..N-1, and must share with it
TRANSFER_ROWS = RowShape(per_seed=("task1_return", "task2_return"),
                         same=("device", "num_envs", "steps_per_task", "freeze_embeddings", "max_action_std"))


def transfer_config(pair: str, algo: str, args):
    from o2v_jax import presets
    from o2v_jax.envs.dmc import TRANSFER_PAIRS

    first, second = TRANSFER_PAIRS[pair]
    config = presets.paper(first, algo, args.num_envs)
    return replace(config, transfer_env=second, total_steps=2 * args.steps_per_task, transfer_at=args.steps_per_task,
                   num_seeds=args.seeds, first_seed=getattr(args, "first_seed", 0),
                   freeze_embeddings_on_transfer=args.freeze_embeddings,
                   max_action_std=args.max_action_std,
                   # DM Control rewards are in [0, 1] per step, 1000-step episodes without termination.
                   episode_length=1000)


def variant(freeze_embeddings: bool, max_action_std: float, o2v_init: str | None = None) -> str:
    """The suffix naming a run's deviations from the protocol: '+lecun' (an O2V row with the head
    init of before session 21), '+frozen', '+std1', ..."""
    return (("+lecun" if o2v_init == "lecun_normal" else "") + ("+frozen" if freeze_embeddings else "")
            + (f"+std{max_action_std:g}" if max_action_std > 0 else ""))


def envs_tag(num_envs: int | None, device: str) -> str:
    """'+envs256' for a row whose envs per seed is not the protocol's on its device (64 on a CPU,
    256 on a GPU), so that it sits beside the protocol's row instead of replacing it."""
    return "" if num_envs is None or num_envs == protocol_envs(device) else f"+envs{num_envs}"


def row_variant(row: dict) -> str:
    """A stored row's `variant` and `envs_tag`."""
    return (variant(row["freeze_embeddings"], row.get("max_action_std", 0.0), o2v_init_of(row))
            + envs_tag(row.get("num_envs"), row["device"]))


def device_tag(device: str) -> str:
    """'' for CPU rows, '@gpu' for accelerator rows: the two run different envs-per-seed splits
    of the same protocol (64 x 128 on a CPU, 256 x 32 on a GPU) and different seed counts, so
    both stay in the file side by side instead of one replacing the other."""
    return "" if device_class(device) == "cpu" else "@gpu"


def row_key(pair: str, algo: str, tag: str, device: str) -> str:
    """'pair/algo', its `variant` tag and its `device_tag`: 'reacher/o2v+lecun+std1@gpu'."""
    return f"{pair}/{algo}{tag}{device_tag(device)}"


def rekeyed(pairs: dict) -> dict:
    """A results file's rows under the keys `row_key` gives them: files written before the
    device tag keyed GPU rows like CPU ones, and before the orthogonal O2V default (session 21)
    LeCun O2V rows like the orthogonal ones that now sit beside them, and before session 49 a
    CPU row of 256 envs like the 64-env one. ValueError where two rows would share a key."""
    out = {}
    for key, r in pairs.items():
        new_key = row_key(r["pair"], r["algo"], row_variant(r), r["device"])
        if new_key in out:
            raise ValueError(f"the rows {key!r} and another both belong under {new_key!r}")
        out[new_key] = r
    return out


def run_pair(pair: str, algo: str, args) -> dict:
    import jax

    config = transfer_config(pair, algo, args)
    tag = variant(args.freeze_embeddings, args.max_action_std) + envs_tag(config.num_envs, jax.devices()[0].device_kind)
    # seeds 3-4 never resume the checkpoint of seeds 0-2
    first = f"-first_seed={config.first_seed}" if config.first_seed else ""
    out = Path(args.runs_dir) / f"{pair}-{algo}{tag.replace('+', '-')}{first}"
    t0 = time.perf_counter()
    summary, records = train_or_resume(config, out)
    switch = summary["transfer"]["switch_step"]
    task1 = [r for r in records if r["step"] <= switch]
    task2 = [dict(r, step=r["step"] - switch) for r in records if r["step"] > switch]
    return {
        "pair": pair, "algo": algo, "task1_env": config.env, "task2_env": config.transfer_env,
        "freeze_embeddings": args.freeze_embeddings, "max_action_std": args.max_action_std,
        "seeds": args.seeds, "num_envs": config.num_envs, "steps_per_task": switch,
        **({"first_seed": config.first_seed} if config.first_seed else {}),
        "device": jax.devices()[0].device_kind,
        "task1_return": final_returns(task1, switch, WINDOW),
        "task2_return": final_returns(task2, config.steps_total - switch, WINDOW),
        "curve": {"step": [r["step"] for r in records], "return_per_seed":
                  [[r["episode_return_per_seed"][s] for r in records] for s in range(args.seeds)]},
        "wall_s": round(time.perf_counter() - t0, 1), "sps_train": summary["sps_train"],
        "resumed_from_step": summary["resumed_from_step"], "train_wall_s": summary["wall_time_s"],
        **init_record(config), **config_record(config), **provenance_record(summary),
    }


def merge(record: dict, side: dict) -> None:
    """Add a side file's pairs to `record` under `row_key`'s keys, replacing rows of the same key;
    a row of seeds N.. (`--first-seed N`) extends the row of seeds 0..N-1 instead (ValueError if
    there is none to extend)."""
    for key, row in rekeyed(side.get("pairs", {})).items():
        put_row(record["pairs"], key, row, shape=TRANSFER_ROWS)


def early_steps(row: dict) -> dict:
    """Each task's `early_final_step`: where no episode ended in a task's last 10% (the GPU's 256
    synchronised envs), the step its return was taken at instead."""
    if "curve" not in row or "steps_per_task" not in row:
        return {}
    switch = row["steps_per_task"]
    return {"task1_early_step": early_final_step(row["curve"], 0, switch, WINDOW),
            "task2_early_step": early_final_step(row["curve"], switch, switch, WINDOW)}


def at_steps(s: dict) -> str:
    """'; task 1 @0.79M, task 2 @1.80M' for the tasks whose return was taken before their window."""
    early = [f"task {k} @{s[f'task{k}_early_step'] / 1e6:.2f}M" for k in (1, 2) if s.get(f"task{k}_early_step")]
    return "; " + ", ".join(early) if early else ""


def summarize(pairs: dict) -> dict:
    out = {}
    for r in pairs.values():
        key = r["algo"] + row_variant(r) + device_tag(r["device"])
        out.setdefault(r["pair"], {})[key] = {"algo": r["algo"], "task1": mean_se(r["task1_return"])["mean"],
                                              "task2": mean_se(r["task2_return"])["mean"],
                                              "task2_se": mean_se(r["task2_return"])["se"], "n": r["seeds"],
                                              "num_envs": r.get("num_envs"), "device": r["device"],
                                              **early_steps(r),
                                              **({"o2v_init": o2v_init_of(r)} if r["algo"] == "o2v" else {})}
    return out


def save(record: dict, out: Path) -> None:
    write_record(record, out, summarize(record["pairs"]))


def todo(record: dict, pairs, algos, seeds: int, steps_per_task: int, device: str) -> list[dict]:
    """What the protocol still lacks among `device`'s rows ('cpu', or any accelerator: the `@gpu`
    rows): each (pair, algo) with no protocol row (the device's envs per seed, the protocol's O2V
    init, no freezing, no std cap), fewer seeds than asked, another switch step, or a config the
    protocol no longer trains (its differing fields)."""
    missing = []
    for pair in pairs:
        for algo in algos:
            config = transfer_config(pair, algo, argparse.Namespace(
                num_envs=protocol_envs(device), seeds=seeds, steps_per_task=steps_per_task,
                freeze_embeddings=False, max_action_std=0.0))
            key = row_key(pair, algo, variant(False, 0.0, init_record(config).get("o2v_init")), device)
            row = record["pairs"].get(key)
            if row is None:
                missing.append({"key": key, "pair": pair, "algo": algo, "why": "no row"})
                continue
            why = seed_shortfall(row, seeds)
            switched_apart = row["steps_per_task"] != config.switch_step
            if switched_apart:
                why.append(f"switch at {row['steps_per_task']:,}, not {config.switch_step:,}")
            # the seed count is judged on its own (a 5-seed row is short, not another config)
            stale = [f for f in stale_fields(row, replace(config, num_seeds=row["seeds"]))
                     if f != "transfer_at" or not switched_apart]
            if stale:
                why.append("config differs: " + ", ".join(stale))
            if why:
                missing.append({"key": key, "pair": pair, "algo": algo, "why": "; ".join(why),
                                "device": row["device"], **extension(row, seeds, why)})
    return missing


def report(record: dict) -> str:
    lines = [f"Devices: {record.get('device')}. Return at the end of task 1 -> end of task 2 (mean over seeds, "
             "task 2 +- s.e.; n seeds of that many envs each); authors' numbers beside. `@gpu` rows ran on "
             "the named GPU with the seeds vmapped, the others on CPU.", "",
             "| pair | algo | here | device | authors |", "|---|---|---|---|---|"]
    # From the rows, not the file's stored summary, which a file written by older code may lack
    # fields of (or, after --report on rekeyed rows, disagree with).
    summary = summarize(record["pairs"])
    for pair, algos in summary.items():
        for algo, s in algos.items():
            a = AUTHORS.get(pair, {}).get(s["algo"])
            envs = f", {s['num_envs']} envs" if s.get("num_envs") else ""
            lines.append(f"| {pair} | {algo} | {fmt(s['task1'])} -> {fmt(s['task2'])} ± {fmt(s['task2_se'])} "
                         f"(n={s['n']}{envs}{at_steps(s)}) | {s.get('device', '')} | "
                         f"{'' if a is None else f'{a[0]} -> {a[1]}'} |")
    if any(at_steps(s) for algos in summary.values() for s in algos.values()):
        lines += ["", "`task k @S`: no episode ended in that task's last 10% of steps, so its return is that of the "
                  "episodes that ended at step S (256 envs per seed end their 1,000-step episodes together, every "
                  "~262k steps); compare it with another row at that step (the curves), not with a task-end return."]
    if any(s.get("o2v_init") == "lecun_normal" for algos in summary.values() for s in algos.values()):
        lines += ["", "`+lecun`: O2V with Flax's LeCun-normal head init, the default before session 21 (now the "
                  "baselines' orthogonal init, `o2v_init`); an orthogonal rerun is its own row beside it."]
    return "\n".join(lines)


def plot(record: dict, path: Path) -> None:
    """One panel per pair: the seed-mean training return of each algo over both tasks, the
    switch marked."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    pairs = [p for p in AUTHORS if any(r["pair"] == p for r in record["pairs"].values())]
    if not pairs:
        return
    fig, axes = plt.subplots(1, len(pairs), figsize=(3.4 * len(pairs), 2.8), squeeze=False)
    for ax, pair in zip(axes.flat, pairs):
        for key, r in sorted(record["pairs"].items()):
            if r["pair"] == pair:
                ax.plot(*mean_curve(r["curve"]), label=key.split("/", 1)[1])
                switch = r["steps_per_task"]
        ax.axvline(switch, color="grey", lw=0.8, ls="--")
        ax.set_title(f"{pair} (switch at {switch / 1e6:.2g}M)", fontsize=9)
        ax.tick_params(labelsize=7)
    axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)  # pyplot keeps every figure open otherwise; the tests write dozens


def main(argv=None) -> int:
    from o2v_jax.envs.dmc import TRANSFER_PAIRS

    p = argparse.ArgumentParser(prog="python -m experiments.transfer", description=__doc__.splitlines()[0])
    p.add_argument("--pairs", nargs="+", default=list(TRANSFER_PAIRS))
    p.add_argument("--algos", nargs="+", default=["o2v", "ppo", "dac"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0, metavar="N",
                   help="train seeds N..N+SEEDS-1 (e.g. --first-seed 3 --seeds 2): the row extends the pair's "
                        "row of N seeds, in --out or on --merge")
    p.add_argument("--steps-per-task", type=int, default=1_000_000)
    p.add_argument("--num-envs", type=int, default=None,
                   help="envs per seed (default, the protocol: 256 on a GPU, 64 on a CPU); another N is its own "
                        "row, tagged +envsN")
    p.add_argument("--freeze-embeddings", action="store_true")
    p.add_argument("--max-action-std", type=float, default=0.0,
                   help="cap on the policy's action std (0: none, the protocol)")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--runs-dir", default="runs/transfer")
    p.add_argument("--report", action="store_true", help="only print the table from the JSON")
    p.add_argument("--todo", action="store_true",
                   help="list the pairs of --pairs x --algos that have no row of the protocol (or too few seeds) "
                        "on --device, with the commands that fill them; trains nothing")
    p.add_argument("--device", choices=("cpu", "gpu"), default=None,
                   help="with --todo, whose rows to judge: the CPU's or the `@gpu` ones (default: this machine's)")
    p.add_argument("--merge", nargs="+", metavar="FILE", default=None,
                   help="add the pairs of side files (other runs' --out) to --out, then report")
    args = p.parse_args(argv)
    bad = [x for x in args.pairs if x not in TRANSFER_PAIRS]
    if bad:
        print(f"error: unknown pair(s) {bad}; valid: {', '.join(TRANSFER_PAIRS)}", file=sys.stderr)
        return 2
    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    # both tasks of every pair share one process, hence one XLA setting, fixed before JAX starts
    serialise_cpu_lapack_for(env for pair in args.pairs for env in TRANSFER_PAIRS[pair])
    out = Path(args.out)
    try:
        record = json.loads(out.read_text()) if out.exists() else {"pairs": {}}
        record["pairs"] = rekeyed(record["pairs"])
    except ValueError as err:  # a file cut off mid-write, or two rows for one key
        print(f"error: {out}: {err}", file=sys.stderr)
        return 2
    if args.todo:
        from o2v_jax.agents import AGENT_NAMES

        unknown = [a for a in args.algos if a not in AGENT_NAMES]
        if unknown:
            print(f"error: unknown algo(s) {unknown}; valid: {', '.join(AGENT_NAMES)}", file=sys.stderr)
            return 2
        if args.device is None:
            import jax

            args.device = jax.default_backend()
        print_todo(todo(record, args.pairs, args.algos, args.seeds, args.steps_per_task, args.device), args.seeds,
                   "python -m experiments.transfer --pairs", "pair", "CPU" if args.device == "cpu" else "GPU")
        return 0
    if args.merge:
        if not merge_files(record, args.merge, merge_one=merge):
            return 2
        save(record, out)
    elif not args.report:
        import jax

        from experiments.mujoco_1m import configs_valid, protocol_num_envs

        args.num_envs = protocol_num_envs(args.num_envs)
        if args.num_envs is None or not configs_valid(
                transfer_config(pair, algo, args) for pair in args.pairs for algo in args.algos):
            return 2
        from o2v_jax.run import NonFiniteError, RunInterrupted

        device = jax.devices()[0].device_kind

        def key_of(pair, algo):
            config = transfer_config(pair, algo, args)
            tag = (variant(args.freeze_embeddings, args.max_action_std, init_record(config).get("o2v_init"))
                   + envs_tag(config.num_envs, device))
            return config, row_key(pair, algo, tag, device)

        # a row that --first-seed cannot extend is an error now, not after the training
        wanted = [(key, config) for config, key in (key_of(pair, algo) for pair in args.pairs for algo in args.algos)]
        if first_seed_refused(record["pairs"], wanted, args.first_seed, device):
            return 2
        for pair in args.pairs:
            for algo in args.algos:
                config, key = key_of(pair, algo)
                old = record["pairs"].get(key)
                # a row of seeds N.. answers only a call for seeds N.., never the row of 0..N-1 it extends
                if old is not None and old.get("first_seed", 0) == args.first_seed and up_to_date(old, config, device):
                    print(f"{key}: already in {out}, skipped", flush=True)
                    continue
                try:
                    r = run_pair(pair, algo, args)
                except RunInterrupted as err:
                    return cut_off(key, err)
                except NonFiniteError as err:
                    return failed(key, err)
                put_row(record["pairs"], key, r, alone_ok=True, shape=TRANSFER_ROWS)
                save(record, out)
                s1, s2 = mean_se(r["task1_return"]), mean_se(r["task2_return"])
                print(f"{key}: task 1 {fmt(s1['mean'])} -> task 2 {fmt(s2['mean'])} ({r['wall_s']:.0f}s)", flush=True)
    text = report(record)
    print(text)
    if out.resolve() == RESULTS.resolve():  # a side run (another --out) leaves the committed README alone
        write_section(HERE / "README.md", "transfer", text)
        plot(record, out.parent / "transfer_curves.png")
    return 0


if __name__ == "__main__":
    from o2v_jax.train import run_command

    run_command(main, "; the same command resumes it (pairs before it are saved)")
