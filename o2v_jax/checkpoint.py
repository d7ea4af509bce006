"""Full-state Orbax checkpoints: every leaf of the (seed-vmapped) TrainState — params with the
option embeddings, optimiser state, normaliser statistics, env state, RNG keys, counters — plus
a small JSON record of the host's position (step, chunk, wall time).

Layout: RUN_DIR/config.json and RUN_DIR/checkpoints/<step>/{state,host}. Orbax writes each
checkpoint into a temporary directory and renames it only when complete, so a crash mid-write
leaves the previous checkpoints as they were; old ones are removed only after a new one is in.
"""

import json
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from o2v_jax.config import ConfigError, TrainConfig, from_dict

CHECKPOINT_DIR = "checkpoints"


class CheckpointError(ConfigError):
    """A run directory that cannot be resumed or loaded (missing, corrupt, contradictory)."""


def checkpoint_dir(run_dir) -> Path:
    return Path(run_dir).absolute() / CHECKPOINT_DIR


def make_manager(run_dir, keep: int) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(checkpoint_dir(run_dir), options=options)


def leaf_paths(tree) -> list[str]:
    return [jax.tree_util.keystr(path) for path, _ in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _to_flat(tree) -> dict:
    """{index: leaf} without zero-size leaves (Orbax refuses them; MJX has some, e.g. an ant's
    empty actuator activations). The tree is rebuilt from the trainer's abstract state."""
    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(tree)) if np.size(leaf) > 0}


def save(manager: ocp.CheckpointManager, step: int, state, host: dict) -> None:
    """Every process of a multi-host run calls this: Orbax writes each process's shards and
    only the primary process writes the metadata and the host record."""
    if jax.process_count() == 1:
        # A host copy first: on a GPU the device buffers are donated to the next chunk.
        state = jax.device_get(state)
    host = dict(host, leaves=[[p, list(np.shape(x)), str(x.dtype)]
                              for p, x in zip(leaf_paths(state), jax.tree.leaves(state))])
    manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_to_flat(state)),
                                               host=ocp.args.JsonSave(host)), force=True)
    manager.wait_until_finished()


def load_config(run_dir) -> TrainConfig:
    """The run's config.json, or a CheckpointError that says what is wrong."""
    run_dir = Path(run_dir)
    path = run_dir / "config.json"
    if not run_dir.is_dir():
        raise CheckpointError(f"run directory {str(run_dir)!r} does not exist")
    if not path.is_file():
        raise CheckpointError(f"{str(path)!r} is missing: not a run directory of o2v_jax.train")
    try:
        return from_dict(json.loads(path.read_text()))
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"{str(path)!r} is unreadable: {err}") from None


def available_steps(run_dir) -> list[int]:
    path = checkpoint_dir(run_dir)
    if not path.is_dir():
        return []
    return sorted(int(p.name) for p in path.iterdir() if p.is_dir() and p.name.isdigit()
                  and (p / "state").is_dir())


def load_resumable_config(run_dir) -> TrainConfig:
    """The config of a run directory that holds at least one checkpoint, or a CheckpointError."""
    config = load_config(run_dir)
    if not available_steps(run_dir):
        raise CheckpointError(f"no checkpoint in {str(checkpoint_dir(run_dir))!r}")
    return config


def restore(run_dir, abstract_state, step: int | None = None, shardings=None):
    """(state, host record) of checkpoint `step` (default: the latest) of `run_dir`.

    `abstract_state` gives the expected tree, shapes and dtypes (`jax.eval_shape` of the
    trainer's init), so a checkpoint of another env or network size is refused, not misread.
    `shardings` (a tree like it of NamedSharding) places the arrays, across processes too.
    """
    steps = available_steps(run_dir)
    if not steps:
        raise CheckpointError(f"no checkpoint in {str(checkpoint_dir(run_dir))!r}")
    step = steps[-1] if step is None else step
    if step not in steps:
        raise CheckpointError(f"no checkpoint at step {step} in {str(run_dir)!r}; available: {steps}")
    manager = ocp.CheckpointManager(checkpoint_dir(run_dir), options=ocp.CheckpointManagerOptions(create=False))
    try:
        host = manager.restore(step, args=ocp.args.Composite(host=ocp.args.JsonRestore()))["host"]
        _check_matches(host.get("leaves"), abstract_state)
        if shardings is not None:
            abstract_flat = _to_flat(jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                                  abstract_state, shardings))
        else:
            abstract_flat = _to_flat(abstract_state)
        flat = manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_flat)))["state"]
        leaves = [flat[f"{i:05d}"] if f"{i:05d}" in flat else np.zeros(a.shape, a.dtype)
                  for i, a in enumerate(jax.tree.leaves(abstract_state))]
        state = jax.tree.unflatten(jax.tree.structure(abstract_state), leaves)
        if shardings is not None:
            # Zero-size leaves were never stored; they are placed like the rest.
            state = jax.tree.map(lambda x, s: x if isinstance(x, jax.Array) else jax.device_put(x, s),
                                 state, shardings)
        host = {k: v for k, v in host.items() if k != "leaves"}
    except CheckpointError:
        raise
    except Exception as err:  # Orbax/tensorstore raise many types for unreadable files
        others = [s for s in steps if s != step]
        hint = f"; earlier checkpoints: {others} (delete the broken one to resume from them)" if others else ""
        first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"checkpoint at step {step} in {str(run_dir)!r} is unreadable "
                              f"({type(err).__name__}: {first_line[:200]}){hint}") from None
    finally:
        manager.close()
    return (jax.device_put(state) if shardings is None else state), host


def _check_matches(saved_leaves, abstract_state) -> None:
    """The checkpoint's leaf paths, shapes and dtypes against what this configuration builds."""
    want = [[p, list(x.shape), str(x.dtype)] for p, x in zip(leaf_paths(abstract_state), jax.tree.leaves(abstract_state))]
    if saved_leaves is None:
        raise CheckpointError("checkpoint has no leaf record: not written by this version of o2v_jax")
    if len(saved_leaves) != len(want):
        raise CheckpointError(f"checkpoint holds {len(saved_leaves)} arrays, this configuration builds {len(want)} "
                              "(another env, algorithm or network?)")
    for got, exp in zip(saved_leaves, want):
        if list(got) != exp:
            raise CheckpointError(f"checkpoint leaf {got[0]} is {got[2]}{got[1]}, this configuration builds "
                                  f"{exp[0]} as {exp[2]}{exp[1]}")
