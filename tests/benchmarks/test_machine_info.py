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

processor\t: 1
model name\t: another CPU that is not read
"""


def test_the_first_processor_is_named_with_its_family_model_and_kernels(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(CPUINFO)
    torch.set_num_threads(1)  # conftest gives the thread count back
    text = cpu_description(str(info))
    kernels = torch.backends.cpu.get_cpu_capability()
    assert text.startswith(f"Intel(R) Xeon(R) Processor (family 6, model 207, kernels {kernels}), ")
    assert "another CPU" not in text
    assert f"torch {torch.__version__}, 1 thread(s)" in text


def test_without_cpuinfo_it_still_names_a_machine(tmp_path):
    missing = cpu_description(str(tmp_path / "absent"))
    assert "family" not in missing and "kernels" in missing
    assert missing.split(" (")[0]  # the platform's name instead
