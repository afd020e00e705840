"""benchmarks/machine_info.py: the CPU line every hot-path benchmark prints and puts in its JSON."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from machine_info import cpu_description  # noqa: E402

CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 207
model name\t: Intel(R) Xeon(R) Processor
flags\t\t: fpu sse avx2 avx512f avx512dq

processor\t: 1
model name\t: another CPU that is not read
"""


def test_the_first_processor_is_named_with_its_family_model_and_avx512(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(CPUINFO)
    torch.set_num_threads(1)  # conftest gives the thread count back
    text = cpu_description(str(info))
    assert text.startswith("Intel(R) Xeon(R) Processor (family 6, model 207, AVX-512), ")
    assert "another CPU" not in text
    assert f"torch {torch.__version__}, 1 thread(s)" in text


def test_without_avx512_or_cpuinfo_it_still_names_a_machine(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(CPUINFO.replace(" avx512f avx512dq", ""))
    assert "AVX-512" not in cpu_description(str(info))
    missing = cpu_description(str(tmp_path / "absent"))
    assert "family" not in missing and missing.split(",")[0]  # the platform's name instead
