"""Freed memory stays in the process (gisnet_jax/memory.py)."""

import subprocess
import sys

import pytest

CHILD = """
import resource, sys
import numpy as np
from gisnet_jax.memory import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
def step():  # buffers of 4 to 26 MB made and freed, as XLA allocates a train step's
    bufs = [np.ones(int(size), np.float32) for size in (1e6, 3e6, 6e6, 2e6, 6.5e6)]
    return sum(float(b[::4096].sum()) for b in bufs)
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    step()
print(kept, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc settings; elsewhere nothing is set")
def test_a_freed_buffer_is_reused_instead_of_faulted_in_again():
    run = lambda mode: subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True, text=True,
                                      check=True).stdout.split()
    kept, faults = run("keep")
    if kept != "True":
        pytest.skip("this C library has no mallopt (not glibc)")
    _, default_faults = run("default")
    assert float(default_faults) > 500  # glibc's defaults: about 1,350 page faults a step here
    assert float(faults) < 50
