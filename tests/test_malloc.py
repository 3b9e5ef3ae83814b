"""The CPU allocator tuning: freed activations are reused instead of page-faulted in again."""

import subprocess
import sys

import pytest

SCRIPT = """
import resource, sys, torch
from sb3_mwm.common.utils import tune_cpu_malloc
if sys.argv[1] == "tuned":
    assert tune_cpu_malloc() and tune_cpu_malloc()  # applies, and is idempotent
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
x = torch.empty(64 * 2**20, dtype=torch.uint8).fill_(1); del x  # warm the heap once
start = faults()
for _ in range(5):
    x = torch.empty(64 * 2**20, dtype=torch.uint8).fill_(1); del x  # an activation, allocated and freed
print(faults() - start)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_malloc_reuses_freed_memory_instead_of_faulting_it_in():
    def run(mode: str) -> int:
        out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True)
        return int(out.stdout.strip())

    default, tuned = run("default"), run("tuned")
    # 5 x 64 MiB = 81 920 pages of 4 KiB: glibc mmaps and faults every one in; tuned, the heap keeps
    # them (at most the first of the five allocations may still grow it: 16 384 faults).
    assert default > 60_000, default
    assert tuned <= default // 4, (tuned, default)
