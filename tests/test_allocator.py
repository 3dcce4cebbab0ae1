"""The learner's malloc tuning (agent.allocator): freed blocks stay in the heap for reuse.

Each case runs in its own Python process, because the tuning is process-wide and never undone.
The page faults an update saves depend on the heap's history (glibc adapts its own mmap
threshold as blocks are freed), so they are a benchmark
(``docs/experiments/scripts/update_cost.py --learner`` against the plain batch). The tests check
what the tuning itself does, which is the same every time: a block below the ceiling, freed and
taken again, comes back from the heap with its pages already in, where plain malloc faults its
pages in again.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "docs" / "experiments" / "scripts"

BLOCK = r"""
import ctypes, json, resource, sys
from agent.allocator import keep_freed_memory

tuned = keep_freed_memory() if sys.argv[1] == "tuned" else False
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
size = 20 * 1024 * 1024  # an update's larger buffers: a convolution's output and gradient
faults = []
for _ in range(3):
    block = libc.malloc(size)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    ctypes.memset(block, 1, size)  # touch every page, as a tensor's first write does
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    libc.free(block)
print(json.dumps({"tuned": tuned, "faults": faults, "pages": size // resource.getpagesize()}))
"""

UPDATES = r"""
import json, sys
import torch
from agent.allocator import keep_freed_memory
sys.path.insert(0, sys.argv[2])
from update_cost import synthetic_update

tuned = keep_freed_memory() if sys.argv[1] == "tuned" else False
torch.manual_seed(0)
torch.set_num_threads(1)
update = synthetic_update()  # the batch's images as floats are 38 MB
print(json.dumps({"tuned": tuned, "losses": [update() for _ in range(3)]}))
"""


def _run(script: str, mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", script, mode, str(SCRIPTS)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def glibc() -> None:
    if not sys.platform.startswith("linux") or not _run(BLOCK, "tuned")["tuned"]:
        pytest.skip("the tuning is glibc's (this libc has no mallopt)")


@pytest.mark.usefixtures("glibc")
def test_a_freed_block_comes_back_with_its_pages_in() -> None:
    tuned, plain = _run(BLOCK, "tuned"), _run(BLOCK, "plain")
    pages = tuned["pages"]
    # The first time, both fault every page in.
    assert tuned["faults"][0] >= 0.9 * pages and plain["faults"][0] >= 0.9 * pages
    # Taken again after a free: the tuned heap kept the block. Plain malloc unmapped it, and
    # only then raised its own threshold to the block's size, so the block comes from fresh
    # heap pages this time and is kept from the next free on.
    assert max(tuned["faults"][1:]) < 0.05 * pages, tuned
    assert plain["faults"][1] >= 0.9 * pages, plain


@pytest.mark.usefixtures("glibc")
def test_the_tuning_changes_no_number_of_an_update() -> None:
    tuned, plain = _run(UPDATES, "tuned"), _run(UPDATES, "plain")
    assert tuned["tuned"] and not plain["tuned"]
    assert tuned["losses"] == plain["losses"]
