"""Run provenance: the host read from /proc/cpuinfo text, package versions from the installed metadata."""
import importlib.metadata
import platform

import jax

from o2v_jax import provenance

CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Processor A
flags\t\t: fpu sse2 avx2 avx avx512f fma avx512_fp16 avx512vl_not_a_flag

processor\t: 1
model name\t: Some Other Processor
flags\t\t: fpu amx_tile avx512bw
"""


def test_cpu_info_reads_the_first_processor_and_keeps_only_vector_flags_in_a_fixed_order(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO)
    info = provenance.cpu_info(path)
    assert info["cpu"] == "Intel(R) Xeon(R) Processor A"
    # The second processor's flags are not read; an unknown flag that shares a prefix is not matched.
    assert info["cpu_vector_flags"] == ["avx", "avx2", "fma", "avx512f", "avx512_fp16"]


def test_cpu_info_of_a_first_processor_without_vector_flags_does_not_read_the_second(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO.replace("sse2 avx2 avx avx512f fma avx512_fp16", "sse2"))
    assert provenance.cpu_info(path)["cpu_vector_flags"] == []


def test_cpu_info_without_the_file_falls_back_to_platform(tmp_path):
    info = provenance.cpu_info(tmp_path / "missing")
    assert info == {"cpu": platform.processor() or None, "cpu_vector_flags": []}


def test_versions_are_the_installed_ones_and_none_for_a_missing_package():
    found = provenance.versions(("jax", "mujoco", "surely-not-a-package-o2v"))
    assert found["jax"] == jax.__version__
    assert found["mujoco"] == importlib.metadata.version("mujoco")
    assert found["surely-not-a-package-o2v"] is None
    assert set(provenance.versions()) == set(provenance.PACKAGES)
