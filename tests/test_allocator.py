"""The learner's malloc tuning (agent.allocator): updates that reuse their memory.

Each case runs in its own Python process, because the tuning is process-wide and never undone.
The updates are those of ``docs/experiments/scripts/update_cost.py`` (train's batch shape, the
widest network), so this also keeps that benchmark working.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "docs" / "experiments" / "scripts"

UPDATES = r"""
import json, resource, sys
import torch
from agent.allocator import keep_freed_memory
sys.path.insert(0, sys.argv[2])
from update_cost import synthetic_update

tuned = keep_freed_memory() if sys.argv[1] == "tuned" else False
torch.manual_seed(0)
torch.set_num_threads(1)
update = synthetic_update()  # the batch's images as floats are 38 MB
faults, losses = [], []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    losses.append(update())
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(json.dumps({"tuned": tuned, "faults": faults, "losses": losses}))
"""


def _updates(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", UPDATES, mode, str(SCRIPTS)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the tuning is glibc's")
def test_updates_reuse_their_memory_and_compute_the_same() -> None:
    tuned, plain = _updates("tuned"), _updates("plain")
    if not tuned["tuned"]:
        pytest.skip("this libc has no mallopt (not glibc)")
    # The tuned heap grows over the first few updates until it holds every buffer an update
    # needs; plain glibc goes on faulting pages in (1,500-26,000 per update, measured here).
    late_tuned, late_plain = sum(tuned["faults"][3:]), sum(plain["faults"][3:])
    assert late_tuned < 0.25 * late_plain, (tuned["faults"], plain["faults"])
    assert tuned["losses"] == plain["losses"]  # where the memory comes from changes no number
