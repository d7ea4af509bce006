"""What a result was made with: package versions and the host, written into every run's summary.

Two runs of one command, code and config agree bit for bit on one machine, but a CPU rerun in
another session need not (XLA compiles for the host's instruction set, and RL amplifies the last
bit), so a result records enough to tell such runs apart."""

import importlib.metadata
import os
import platform
from pathlib import Path

PACKAGES = ("jax", "jaxlib", "flax", "optax", "chex", "orbax-checkpoint", "brax", "mujoco", "mujoco-mjx",
            "playground", "o2v_jax")
# The vector extensions XLA's CPU backend may compile for; a host without one runs other code.
VECTOR_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_bf16", "avx512_fp16", "amx_tile")


def versions(packages=PACKAGES) -> dict[str, str | None]:
    """Installed version of each package (None where it is not installed)."""
    out = {}
    for name in packages:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def cpu_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """The first processor's model name and which of VECTOR_FLAGS it has, from /proc/cpuinfo;
    the model from `platform.processor()` and no flags where that file is missing (not Linux)."""
    model, flags = None, None  # None until the first processor's line is read
    try:
        text = cpuinfo.read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key == "flags" and flags is None:
            present = set(value.split())
            flags = [f for f in VECTOR_FLAGS if f in present]
    return {"cpu": model or platform.processor() or None, "cpu_vector_flags": flags or []}


def host() -> dict:
    """The machine a run ran on: CPU model and vector extensions, core count, OS and Python."""
    return {**cpu_info(), "cpu_count": os.cpu_count(), "machine": platform.machine(),
            "system": platform.system(), "python": platform.python_version()}
