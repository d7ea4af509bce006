import os
import tempfile

# Tests are CPU-only and must not grab a GPU if one happens to be present.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Headless MuJoCo rendering (analyze's GIF); must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
# Many tests (and the CLI subprocesses they start) compile the same tiny programs; a
# session-wide persistent cache compiles each once. Fresh per session, so nothing stale.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="o2v-jax-cache-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# Compiling, not running, is most of the suite's time (435 of 755 s in-process, serial): LLVM at
# O0 takes 35-45% off a point_goals chunk's compile; the tiny programs run up to 2x slower,
# far less than that saves. Only LLVM's passes change, not the XLA program, and every
# numerical test passes at both levels.
# XLA's newer CPU fusion emitters cost most of what is left: without them a point_goals chunk
# compiles in 2.0 s instead of 6.2 and an MJX ant one in 13 s instead of 21 (2 cores, jax
# 0.10.2), and the tiny programs run as fast; results move by float32 round-off only.
# Subprocesses inherit both (test_sharding's device-count flag is appended to them).
for flag in ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false"):
    if flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()


def pytest_sessionfinish(session, exitstatus):
    # Once an xdist worker has reported its session finished, pytest's own cleanup runs gc five
    # times; over the ~1M objects a worker holds by then (jax, brax, MuJoCo and their caches) that
    # took 4.8-4.9 s on these cores, against execnet's 5 s grace, after which it SIGINTs the worker
    # (the log then ended with an unraisable KeyboardInterrupt in jax's gc callback). Collect once
    # here, while xdist still waits, and freeze what survives, so those five passes skip it.
    import gc

    gc.collect()
    gc.freeze()
