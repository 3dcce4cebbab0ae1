"""How much AP a base model lets each strategy reach: a quick probe of trainee settings.

    python docs/experiments/scripts/probe_trainee.py \
        --weights builtin old.pt --episodes 30 --seed 500 \
        --strategies ask1stay99gap0,ask2stay50gap10,jump10,orbit [--set replay_per_round=2]

Runs the strategies on the same episodes (the evaluation harness's plan for ``--seed``) with
the fast trainee built from each weights file, and prints one line per pair: P_0, P_T, sum u
and ITB, averaged as ``curiosity evaluate`` averages them. Rules and baselines only need the
observation, so this compares base models (and, with ``--set``, online-training settings)
without training an agent on each. Pretraining
variants come from ``curiosity pretrain --out FILE``; the weights shipped before the
consistency loss are ``git show 58fd252:trainee/weights/centernet.pt``.

``--prototype GAIN,OFFSET`` adds few-shot prototype matching to the detector: every labelled
event stores the (L2-normalised) backbone features at the box centre of each of its copies,
and detection adds ``GAIN * (s - OFFSET)`` to the heatmap logits, where ``s`` is each cell's
largest cosine similarity to a stored prototype (the cross-view pretraining makes one object's
features alike around the orbit). It is an experiment, not part of the trainee.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np
import torch

from agent.config import EvalConfig
from agent.env import OrbitEnv
from agent.evaluate import build_policy, plan_episodes, run_episode, summarize
from orbit.cli_args import parse_range, split_names
from trainee.centernet import centre_cell, decode
from trainee.detector import Detections, View
from trainee.fast import CenterNetConfig, CenterNetDetector


class PrototypeDetector(CenterNetDetector):
    """The fast detector with its heatmap raised where cells resemble labelled subjects."""

    def __init__(self, config: CenterNetConfig, gain: float, offset: float) -> None:
        super().__init__(config)
        self.gain, self.offset = gain, offset

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.prototypes: dict[int, torch.Tensor] = {}

    def training_round(self, view: View, box: np.ndarray | None) -> float:
        loss = super().training_round(view, box)
        events = self._replay.events()
        if box is not None and isinstance(view, int | np.integer) and events:
            event = events[-1]  # this round's, just added
            grid = tuple(event.inputs.shape[1:3])
            cells = []
            for c, rows in enumerate(event.boxes):
                for box in rows:
                    ix, iy = centre_cell(box, grid)
                    cells.append(event.inputs[c, iy, ix])
            if cells:
                self.prototypes[int(view)] = torch.nn.functional.normalize(
                    torch.stack(cells), dim=-1
                )
        return loss

    def detect(
        self, views: Sequence[View] | np.ndarray, threshold: float = 0.0
    ) -> list[Detections]:
        items = list(views)
        if not items or not self.prototypes:
            return super().detect(items, threshold)
        with torch.inference_mode():
            features = self._view_features(items)
            heat, reg = self.head(features)
            prototypes = torch.cat(list(self.prototypes.values()))
            unit = torch.nn.functional.normalize(features, dim=-1)
            similarity = (unit @ prototypes.T).amax(-1, keepdim=True)
            heat = heat + self.gain * (similarity - self.offset)
            decoded = decode(heat, reg, self.config.top_k, threshold)
        return [Detections(b, s) for b, s in decoded]


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``FIELD=VALUE`` strings -> CenterNetConfig keyword arguments, typed like the defaults."""
    defaults = CenterNetConfig()
    out: dict[str, object] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not hasattr(defaults, name):
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE with a CenterNetConfig field")
        kind = type(getattr(defaults, name))
        what = f"--set {item!r}: {name} is of type {kind.__name__}"
        if kind not in (int, float, str, bool):
            raise SystemExit(f"{what}, not settable here")
        if kind is bool:
            if value.lower() not in ("yes", "no", "true", "false"):
                raise SystemExit(f"{what}: give yes or no")
            out[name] = value.lower() in ("yes", "true")
            continue
        try:
            out[name] = kind(value)
        except ValueError:
            raise SystemExit(f"{what}, and {value!r} is not one") from None
    return out


def add_episode_args(parser: argparse.ArgumentParser) -> None:
    """The validation episodes a probe runs on: the evaluation harness's plan for ``--seed``."""
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=500)
    parser.add_argument("--budget", type=int, default=100)
    parser.add_argument("--n-obs", type=parse_range, default=(10, 15), metavar="N|A-B")
    parser.add_argument("--decoys", type=int, default=0)


def episode_config(args: argparse.Namespace) -> EvalConfig:
    return EvalConfig(
        seed=args.seed,
        episodes=args.episodes,
        budget=args.budget,
        n_obs=args.n_obs,
        decoys=args.decoys,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", nargs="+", default=["builtin"], help="files, or builtin")
    parser.add_argument("--strategies", default="ask1stay99gap0,ask2stay50gap10,jump10,orbit")
    add_episode_args(parser)
    parser.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="FIELD=VALUE",
        help="CenterNetConfig fields to override, e.g. replay_keep=per_view replay_size=30",
    )
    parser.add_argument("--prototype", default=None, metavar="GAIN,OFFSET")
    args = parser.parse_args()
    overrides = parse_overrides(args.set)
    torch.set_num_threads(1)
    config = episode_config(args)
    plan = plan_episodes(config)
    for weights in args.weights:
        centernet = CenterNetConfig(weights=weights, **overrides)
        if args.prototype:
            gain, offset = (float(v) for v in args.prototype.split(","))
            detector: CenterNetDetector = PrototypeDetector(centernet, gain, offset)
        else:
            detector = CenterNetDetector(centernet)
        env = OrbitEnv(config.env_config(), detector=detector)
        for strategy in split_names(args.strategies):
            start = time.perf_counter()
            episodes = [
                run_episode(strategy, env, build_policy(strategy, env), item) for item in plan
            ]
            s = summarize(episodes, args.budget)
            print(
                f"{weights} {' '.join(args.set)} {args.prototype or ''}  {strategy:16s}  "
                f"P_0 {s['P_0']:.3f}  P_T {s['P_T']:.3f}  sum_u {s['sum_u']:.2f}  "
                f"ITB {s['itb']:.4f}  ({time.perf_counter() - start:.0f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
