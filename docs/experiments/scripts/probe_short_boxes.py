"""Probe: does refusing to start a track from an operator box much smaller than the episode's
earlier ones remove the shipped agent's fall on survey 1010?

    python docs/experiments/scripts/probe_short_boxes.py RATIO [SURVEYS]

RATIO 0 is the product as it is; 0.8 starts no track from an operator box whose area is
below 0.8 times the median of the episode's earlier operator boxes (the box still trains).
SURVEYS: comma-separated seeds of runs/surveys/answered_SEED (default 1010). A monkeypatch of
StepRules.answer, not a product option."""

import sys

import numpy as np

from agent import steps as steps_mod
from agent.config import EvalConfig
from agent.evaluate import evaluate

ratio = float(sys.argv[1]) if len(sys.argv) > 1 else 0.0
surveys = sys.argv[2].split(",") if len(sys.argv) > 2 else ["1010"]
real_answer = steps_mod.StepRules.answer
real_reset = steps_mod.StepRules.reset


def reset(self, view):
    real_reset(self, view)
    self.areas = []


def answer(self, sample, image, box):
    if box is not None and ratio > 0:
        b = np.asarray(box, float)
        area = (b[2] - b[0]) * (b[3] - b[1])
        short = bool(self.areas) and area < ratio * float(np.median(self.areas))
        self.areas.append(area)
        if short:
            self.train(sample, box)  # the operator's box still trains; no track starts
            self.tracker.reset()
            self.tracked = None
            return
    real_answer(self, sample, image, box)


steps_mod.StepRules.answer = answer
steps_mod.StepRules.reset = reset
cfg = EvalConfig(
    strategies=("agent",), budget=240, seed=0, starts=5, checkpoint="runs/agent_before.pt",
    scenes=tuple(f"runs/surveys/answered_{s}" for s in surveys), max_steps=960,
)  # fmt: skip
s = evaluate(cfg, progress=False)["strategies"]["agent"]
eps = s["episodes"]
worst = min(e["P"][-1] for e in eps)
fall = max(max(e["P"]) - e["P"][-1] for e in eps)
print(f"ratio {ratio}: P_T {s['P_T']:.3f} sum_u {s['sum_u']:.2f} itb {s['itb']:.4f}")
print(f"worst P_T {worst:.3f}, largest fall below the peak {fall:.3f}")
for e in eps:
    asks = [i for i, x in enumerate(e["actions"]) if x == 1]
    peak = int(np.argmax(e["P"]))
    print(e["start_view"], f"peak {e['P'][peak]:.3f} at {peak}, final {e['P'][-1]:.3f}", asks)
