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
# Subprocesses inherit it (test_sharding's device-count flag is appended to it).
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
