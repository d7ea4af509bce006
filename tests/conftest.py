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
