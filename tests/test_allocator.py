"""The learner's malloc tuning (agent.allocator): updates that reuse their memory.

Each case runs in its own Python process, because the tuning is process-wide and never undone.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

UPDATES = r"""
import copy, json, resource, sys
import torch
from agent.allocator import keep_freed_memory
from agent.config import TrainConfig
from agent.dqn import SCALAR_INPUTS, QNetwork, td_loss

tuned = keep_freed_memory() if sys.argv[1] == "tuned" else False
torch.manual_seed(0)
torch.set_num_threads(1)
config = TrainConfig()
net = QNetwork(config.lstm_hidden, True, True, True, True)
target = copy.deepcopy(net)
optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
g = torch.Generator().manual_seed(0)
b, t = config.batch, config.seq_len + 1  # train's batch: the images as floats are 38 MB
batch = {
    "obs": torch.randint(0, 256, (b, t, 84, 84, 5), dtype=torch.uint8, generator=g),
    "position": torch.rand(b, t, 1, generator=g),
    "reward": torch.randn(b, t - 1, generator=g),
    "done": torch.zeros(b, t - 1),
    "action": torch.randint(0, 4, (b, t - 1), generator=g),
    "valid": torch.ones(b, t - 1),
    **{k: torch.rand(b, t, 1, generator=g) for k in SCALAR_INPUTS},
}
faults, losses = [], []
for _ in range(8):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    loss = td_loss(net, target, batch, config.gamma)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    losses.append(float(loss))
print(json.dumps({"tuned": tuned, "faults": faults, "losses": losses}))
"""


def _updates(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", UPDATES, mode], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the tuning is glibc's")
def test_updates_reuse_their_memory_and_compute_the_same() -> None:
    tuned, plain = _updates("tuned"), _updates("plain")
    if not tuned["tuned"]:
        pytest.skip("this libc has no mallopt (not glibc)")
    # The tuned heap grows over the first few updates until it holds every buffer an update
    # needs; plain glibc goes on faulting 17,000-26,000 pages in per update (measured here).
    late_tuned, late_plain = sum(tuned["faults"][3:]), sum(plain["faults"][3:])
    assert late_tuned < 0.25 * late_plain, (tuned["faults"], plain["faults"])
    assert tuned["losses"] == plain["losses"]  # where the memory comes from changes no number
