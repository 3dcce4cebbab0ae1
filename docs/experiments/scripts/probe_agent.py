"""Acting-time variants of a trained agent, without retraining: a quick probe on validation seeds.

    python docs/experiments/scripts/probe_agent.py --episodes 30 --seed 500 \
        [--n-obs 15-20 --decoys 2] \
        [--checkpoints A.pt B.pt ...] [--ask-bias 0 0.03 0.1] [--tracker-thresh 0.3 0.2]

Each variant runs on the same episodes (the evaluation harness's plan for ``--seed``) and prints
P_T, sum u and ITB, averaged as ``curiosity evaluate`` averages them:

* ``--ask-bias B``: B is added to the ask's Q value before the greedy choice, which moves the
  agent along the trade-off between asking and AP (the paper's w_p fixes it in training);
* ``--checkpoints`` with more than one file: an ensemble that acts on the mean of the networks'
  Q values, each network keeping its own LSTM state;
* ``--spacing K``: no ask within K views (on the ring) of a view whose ask was answered with
  a box, so that later asks go elsewhere;
* ``--unstick K``: after K back-and-forth moves with nothing tracked (``agent.idle``'s idle
  pattern, 0: never), the agent asks instead of its greedy move (the only way out of the
  pattern is an ask), or, at a view it has asked at already, moves on the way it last moved;
* ``--no-reask 1``: no ask at a view already asked this episode (the answer cannot change:
  the same argument as :class:`agent.agent_policy.AgentPolicy`'s rule against asking twice
  without moving, for any view);
* ``--tracker-thresh T``: the tracker's failure threshold t_tr in the environment;
* ``--set FIELD=VALUE ...``: trainee settings (``CenterNetConfig`` fields), as in
  ``docs/experiments/scripts/probe_trainee.py``.

All keep the no-repeat-ask rule of :class:`agent.agent_policy.AgentPolicy`.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from probe_trainee import (  # scripts/ is on the path of a script run
    add_episode_args,
    episode_config,
    parse_overrides,
)

from agent.agent_policy import AgentPolicy, Observation, observation_tensors
from agent.dqn import LSTMState, QNetwork
from agent.env import OrbitEnv
from agent.evaluate import plan_episodes, run_episode, summarize
from agent.idle import IdleConfig, IdleWatch
from agent.policies import DEFAULT_AGENT, tracked
from agent.steps import LEFT, REQUEST, RIGHT
from orbit.geometry import OrbitConfig
from trainee.fast import CenterNetConfig, CenterNetDetector
from trainee.tracker import TrackerConfig


class ProbePolicy(AgentPolicy):
    """The agent acting on the mean Q of several networks, with a bias on the ask and an
    optional least spacing between its labelled views."""

    def __init__(
        self,
        networks: list[QNetwork],
        ask_bias: float,
        spacing: int = 0,
        orbit: OrbitConfig | None = None,
        unstick: int = 0,
        no_reask: bool = False,
    ) -> None:
        self.networks, self.ask_bias, self.spacing = networks, ask_bias, spacing
        self.orbit = orbit or OrbitConfig()
        self.watch = IdleWatch(IdleConfig(moves=unstick))
        self.no_reask = no_reask
        super().__init__(networks[0])

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self._states: list[LSTMState | None] = [None] * len(self.networks)
        self._boxed: list[int] = []  # views whose ask was answered with a box
        self._last_ask: int | None = None  # the view of the last action, if it was an ask
        self._block = False  # no ask this step (near a labelled view)
        self.watch.reset()
        self.unstuck = 0  # actions forced by --unstick this episode
        self._asked: set[int] = set()  # views asked at this episode
        self._last_move: int | None = None

    def act(self, observation: Observation) -> int:
        view = self.orbit.view_index(float(observation["position"][0]) * 360.0)
        if self._last_ask is not None and tracked(observation):
            self._boxed.append(self._last_ask)
        self._last_ask = None
        self._block = any(self.orbit.ring_distance(view, b) < self.spacing for b in self._boxed)
        self._block |= self.no_reask and view in self._asked
        action = super().act(observation)
        self._block = False
        if self.watch.update(action, tracked(observation)):  # never with --unstick 0
            asked = view in self._asked
            action = self._last_move if asked and self._last_move is not None else REQUEST
            self.unstuck += 1
            self.watch.reset()
        if action in (LEFT, RIGHT):
            self._last_move = action
        if action == REQUEST:
            self._asked.add(view)
            self._last_ask = view
        return action

    def q_values(self, observation: Observation) -> np.ndarray:
        image, position, scalars = observation_tensors([observation])
        qs = []
        with torch.no_grad():
            for i, network in enumerate(self.networks):
                q, self._states[i] = network(image, position, self._states[i], **scalars)
                qs.append(q[0, 0].numpy())
        q = np.mean(qs, axis=0)
        q[REQUEST] += self.ask_bias
        if self._block:
            q[REQUEST] = -np.inf
        return q


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", nargs="+", default=[str(DEFAULT_AGENT)])
    parser.add_argument("--ask-bias", nargs="+", type=float, default=[0.0])
    parser.add_argument("--spacing", nargs="+", type=int, default=[0])
    parser.add_argument("--unstick", nargs="+", type=int, default=[0])
    parser.add_argument("--no-reask", nargs="+", type=int, default=[0], choices=(0, 1))
    parser.add_argument("--tracker-thresh", nargs="+", type=float, default=[0.3])
    parser.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE")
    add_episode_args(parser)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = episode_config(args)
    plan = plan_episodes(config)
    networks = [AgentPolicy.from_checkpoint(c).network for c in args.checkpoints]
    names = "+".join(Path(c).stem for c in args.checkpoints)
    centernet = CenterNetConfig(**parse_overrides(args.set))
    for thresh, bias, spacing, unstick, no_reask in [
        (t, b, k, u, r)
        for t in args.tracker_thresh
        for b in args.ask_bias
        for k in args.spacing
        for u in args.unstick
        for r in args.no_reask
    ]:
        env = OrbitEnv(
            replace(config.env_config(), tracker=TrackerConfig(detect_thresh=thresh)),
            detector=CenterNetDetector(centernet),
        )
        start = time.perf_counter()
        policy = ProbePolicy(networks, bias, spacing, env.config.orbit, unstick, bool(no_reask))
        episodes, forced = [], 0
        for item in plan:
            episodes.append(run_episode("agent", env, policy, item))
            forced += policy.unstuck
        s = summarize(episodes, args.budget)
        worst = min(e["P"][-1] for e in episodes)
        seconds = time.perf_counter() - start
        print(
            f"{names}  {' '.join(args.set)}  t_tr {thresh}  ask bias {bias:+.2f}  "
            f"spacing {spacing}  unstick {unstick} ({forced} forced)  no-reask {no_reask}  "
            f"P_T {s['P_T']:.3f}  sum_u {s['sum_u']:.2f}  ITB {s['itb']:.4f}  "
            f"worst {worst:.3f}  ({seconds:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
