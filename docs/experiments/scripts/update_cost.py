"""Benchmark: the seconds of one learner update (loss, backward, Adam step) on this machine.

    python docs/experiments/scripts/update_cost.py --threads 1,2
    PYTHONPATH=/tmp/old python docs/experiments/scripts/update_cost.py   # another checkout

The batch has train's default shape (16 sequences of 16 steps, plus the next state, with
stored LSTM states) and every optional input, so the network is the widest one trained. Its
contents are random: an update's cost does not depend on them. Prints one line per thread
count: the median of ``--repeats`` updates after two warm-up updates, and the profile's five
dearest operators with ``--profile``.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch

import agent.dqn
from agent.config import TrainConfig
from agent.dqn import SCALAR_INPUTS, QNetwork, td_loss


def batch_of(config: TrainConfig) -> dict[str, torch.Tensor]:
    """A random replay batch of ``config``'s shape."""
    g = torch.Generator().manual_seed(0)
    b, t = config.batch, config.seq_len + 1
    batch = {
        "obs": torch.randint(0, 256, (b, t, 84, 84, 5), dtype=torch.uint8, generator=g),
        "position": torch.rand(b, t, 1, generator=g),
        "reward": torch.randn(b, t - 1, generator=g),
        "done": torch.zeros(b, t - 1),
        "action": torch.randint(0, 4, (b, t - 1), generator=g),
        "valid": torch.ones(b, t - 1),
        "state_h": torch.zeros(b, config.lstm_hidden),
        "state_c": torch.zeros(b, config.lstm_hidden),
    }
    for key in SCALAR_INPUTS:
        batch[key] = torch.rand(b, t, 1, generator=g)
    return batch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", default="1,2", help="torch thread counts to time")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--profile", action="store_true", help="also print the dearest operators")
    args = p.parse_args()
    config = TrainConfig()
    net = QNetwork(config.lstm_hidden, True, True, True, True)
    target = copy.deepcopy(net)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    batch = batch_of(config)

    def update() -> None:
        loss = td_loss(net, target, batch, config.gamma)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    print(f"code: {agent.dqn.__file__}")
    for threads in (int(x) for x in args.threads.split(",")):
        torch.set_num_threads(threads)
        for _ in range(2):
            update()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            update()
            times.append(time.perf_counter() - t0)
        print(f"{threads} thread(s): {statistics.median(times):.3f} s per update (median)")
        if args.profile:
            with torch.profiler.profile() as prof:
                update()
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=5))


if __name__ == "__main__":
    main()
