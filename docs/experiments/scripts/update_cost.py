"""Benchmark: the seconds of one learner update (loss, backward, Adam) on this machine.

    python docs/experiments/scripts/update_cost.py --threads 1,2
    python docs/experiments/scripts/update_cost.py --learner --threads 1
    PYTHONPATH=/tmp/old python docs/experiments/scripts/update_cost.py   # another checkout

By default the batch has train's default shape (16 sequences of 16 steps, plus the next state,
with stored LSTM states) and every optional input, so the network is the widest one trained.
Its contents are random: an update's cost does not depend on them. With ``--learner`` it is a
real :class:`agent.learner.Learner` of train's default recipe, its replay filled by one round
of episodes, doing :meth:`~agent.learner.Learner.update` (replay sampling, gradient clipping
and the weight average included), as the trainer's process does it. Only that mode has the
learner's malloc tuning (:mod:`agent.allocator`, which :class:`~agent.learner.Learner` applies);
the random batch runs on plain malloc, so that the two modes side by side show its effect.

Prints one line per thread count: the medians of ``--repeats`` updates after ``--warmup``
updates (wall seconds, CPU seconds and minor page faults per update), and the profile's five
dearest operators with ``--profile``.
"""

from __future__ import annotations

import argparse
import copy
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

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


def synthetic_update() -> Callable[[], float]:
    """An update of the widest network on :func:`batch_of`'s batch; it returns the loss."""
    config = TrainConfig()
    net = QNetwork(config.lstm_hidden, True, True, True, True)
    target = copy.deepcopy(net)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    batch = batch_of(config)

    def update() -> float:
        loss = td_loss(net, target, batch, config.gamma)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        return float(loss)

    return update


def learner_update(run_dir: Path) -> Callable[[], float]:
    """A real learner's update, its replay filled by one round of train's default episodes."""
    from agent.env import OrbitEnv
    from agent.learner import Learner
    from agent.rounds import play_round

    config = TrainConfig(learning_starts=400, eval_every=0, rerun=False, threads=1)
    learner = Learner(config, run_dir)
    envs = [OrbitEnv(config.env_config()) for _ in range(config.n_envs)]
    ids = list(range(config.n_envs))
    learner.finish_round(play_round(learner.q_net, envs, config, ids, learner.rng))
    return learner.update


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", default="1,2", help="torch thread counts to time")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2, help="updates before the timed ones")
    p.add_argument("--learner", action="store_true", help="a real learner's update")
    p.add_argument("--profile", action="store_true", help="also print the dearest operators")
    args = p.parse_args()
    print(f"code: {agent.dqn.__file__}")
    with tempfile.TemporaryDirectory() as tmp:
        update = learner_update(Path(tmp)) if args.learner else synthetic_update()
        for threads in (int(x) for x in args.threads.split(",")):
            torch.set_num_threads(threads)
            for _ in range(args.warmup):
                update()
            wall, cpu, faults = [], [], []
            for _ in range(args.repeats):
                f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
                t0, c0 = time.perf_counter(), time.process_time()
                update()
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
            print(
                f"{threads} thread(s): {statistics.median(wall):.3f} s per update, "
                f"{statistics.median(cpu):.3f} CPU s, "
                f"{statistics.median(faults):.0f} page faults (medians)"
            )
            if args.profile:
                with torch.profiler.profile() as prof:
                    update()
                print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=5))


if __name__ == "__main__":
    main()
