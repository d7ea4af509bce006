"""Does a new MuJoCo / MJX release step our envs the same? A digest of a fixed random-action rollout.

    python -m benchmarks.physics_digest --envs ant hopper --steps 300 > old.jsonl
    # ... upgrade mujoco / mujoco-mjx (or run another Python environment) ...
    python -m benchmarks.physics_digest --envs ant hopper --steps 300 --expect old.jsonl

PyPI has moved MuJoCo under this project twice (4.0.1 -> 4.1.0 -> 4.2.0), and results committed
under one release are compared with runs under the next. One env, from the reset of key 0, takes
`--steps` uniform random actions (key 1) in one jitted scan; the line printed per env holds the
summed reward and a SHA-1 of the final observation's bytes, with the package versions. Equal
digests mean the release steps that env bit for bit on this host (a different host can differ
in the last bit: XLA compiles for its vector extensions, and 300 steps of a chaotic task make
that bit a different sum). Each row records its host (o2v_jax.provenance.host), so compare two
releases on one host. `--expect` compares with an earlier output and exits 1 on any difference;
where the expected row came from another CPU, the line says so.
"""

import argparse
import hashlib
import json
import sys


def digest(env_name: str, steps: int) -> dict:
    """The summed reward and final-observation hash of a fixed random-action rollout."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from o2v_jax.envs.registry import make_env
    from o2v_jax.provenance import host, versions

    env = make_env(env_name)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, env.action_size), minval=-1.0, maxval=1.0)

    def rollout(key, actions):
        def one_step(state, action):
            state = env.step(state, action)
            return state, state.reward

        state, rewards = jax.lax.scan(one_step, env.reset(key), actions)
        return state.obs, jnp.sum(rewards)

    obs, total = jax.jit(rollout)(jax.random.PRNGKey(0), actions)
    obs = np.asarray(obs)
    return {
        "env": env_name,
        "steps": steps,
        "sum_reward": float(total),
        "obs_sha1": hashlib.sha1(obs.tobytes()).hexdigest(),
        "finite": bool(np.all(np.isfinite(obs))),
        "versions": versions(),
        "host": host(),
    }


def _host_change(ref: dict, row: dict) -> str:
    """A note where the expected row ran on another CPU (older rows name none), whose XLA code can
    differ in the last bit whatever the release."""
    before, now = ref.get("host") or {}, row.get("host") or {}
    keys = ("cpu", "cpu_vector_flags")
    if all(before.get(k) == now.get(k) for k in keys):
        return ""
    return (f"; recorded on another host ({before.get('cpu') or 'not recorded'} -> {now.get('cpu')}): "
            "rerun the reference release here to compare releases")


def differences(rows: list[dict], expected: list[dict]) -> list[str]:
    """One line per env whose digest differs from (or is missing in) the expected rows."""
    by_env = {(r["env"], r["steps"]): r for r in expected}
    out = []
    for row in rows:
        ref = by_env.get((row["env"], row["steps"]))
        if ref is None:
            out.append(f"{row['env']}: no expected row at {row['steps']} steps")
        elif (ref["obs_sha1"], ref["sum_reward"]) != (row["obs_sha1"], row["sum_reward"]):
            out.append(f"{row['env']}: sum_reward {ref['sum_reward']!r} -> {row['sum_reward']!r}, "
                       f"obs_sha1 {ref['obs_sha1'][:12]} -> {row['obs_sha1'][:12]} "
                       f"(mujoco-mjx {ref['versions']['mujoco-mjx']} -> {row['versions']['mujoco-mjx']})"
                       + _host_change(ref, row))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.physics_digest", description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["ant"], help="env names (o2v_jax.envs.registry)")
    p.add_argument("--steps", type=int, default=300, help="random-action steps per env")
    p.add_argument("--expect", help="an earlier output (JSON lines) to compare with; exit 1 on a difference")
    args = p.parse_args(argv)

    from o2v_jax.envs.registry import ENV_NAMES

    unknown = [e for e in args.envs if e not in ENV_NAMES]
    if unknown:
        p.error(f"unknown env(s) {', '.join(unknown)}; valid: {', '.join(ENV_NAMES)}")
    if args.steps < 1:
        p.error("--steps must be >= 1")
    expected = None
    if args.expect:
        try:
            with open(args.expect) as f:
                expected = [json.loads(line) for line in f if line.strip()]
        except (OSError, json.JSONDecodeError) as e:
            p.error(f"--expect {args.expect}: {e}")

    from o2v_jax.xla_setup import serialise_cpu_lapack_for

    serialise_cpu_lapack_for(args.envs)
    rows = []
    for env_name in args.envs:
        rows.append(digest(env_name, args.steps))
        print(json.dumps(rows[-1]), flush=True)
    if expected is not None:
        diffs = differences(rows, expected)
        for line in diffs:
            print("differs:", line, file=sys.stderr)
        if diffs:
            return 1
        print(f"same digests as {args.expect} for {len(rows)} env(s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
