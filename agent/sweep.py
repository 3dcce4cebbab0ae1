"""``curiosity sweep``: one training run per seed and setting, as Ray tasks, with a summary.

A sweep is a base :class:`TrainConfig`, a list of seeds and a grid of settings (each a
TrainConfig field and the values it takes): every combination of a seed and one value per
field is a run, trained into ``OUT/NAME`` where NAME spells the combination (``seed1-lr0.0003``).
With a cluster each run is one Ray task on one CPU, at most ``actors`` at a time; without one
the runs go one after another in this process. A run whose directory already holds a
checkpoint is resumed, so a sweep stopped, or a task whose node died (Ray runs it again),
goes on where it was; a finished run costs nothing the second time.

When every run is done, ``OUT/summary.csv`` and ``OUT/summary.md`` give each run's settings,
episodes, wall time and its last periodic evaluation (on the held-out scenes of
``curiosity evaluate --seed 900``), best ITB first.
"""

from __future__ import annotations

import csv
import io
import itertools
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from agent.config import ClusterConfig, TrainConfig
from orbit.durable import write_atomic

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SweepConfig:
    """The runs of a sweep, beside the base training configuration they change."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """Run seeds; each setting trains once per seed."""
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    """(TrainConfig field, its values) pairs; the runs are every combination of one value
    each (empty: the base configuration alone)."""

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("seeds must name at least one seed")
        names = [name for name, _ in self.grid]
        if len(set(names)) != len(names):
            raise ValueError(f"grid names a field twice: {names}")
        if "seed" in names:
            raise ValueError("grid: give seeds with seeds, not as a setting")
        for name, values in self.grid:
            if not values:
                raise ValueError(f"grid: {name} has no values")


def _spelled(value: Any) -> str:
    if isinstance(value, tuple | list):
        return "-".join(_spelled(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def plan_runs(base: TrainConfig, sweep: SweepConfig) -> list[tuple[str, TrainConfig]]:
    """(name, config) of every run, in order; ValueError naming a bad field or value."""
    runs = []
    names = [name for name, _ in sweep.grid]
    for seed in sweep.seeds:
        for values in itertools.product(*(v for _, v in sweep.grid)):
            setting = dict(zip(names, values, strict=True))
            try:
                config = replace(base, seed=seed, **setting)
            except TypeError as exc:  # an unknown field
                raise ValueError(f"grid: {exc}") from None
            label = "-".join([f"seed{seed}", *(f"{k}{_spelled(v)}" for k, v in setting.items())])
            runs.append((label, config))
    return runs


def run_one(config: TrainConfig, out_dir: Path) -> dict[str, Any]:
    """Train (or resume) one run; returns its summary row."""
    import torch

    from agent.train import train

    start = time.perf_counter()
    resume = (out_dir / "checkpoint.pt").exists()
    path = train(config, out_dir, resume=resume, progress=False)
    state = torch.load(path, map_location="cpu", weights_only=True)
    row: dict[str, Any] = {
        "episodes": state["counters"]["episode"],
        "env_steps": state["counters"]["env_steps"],
        "wall_s": round(time.perf_counter() - start, 1),
    }
    evaluations = out_dir / "eval.csv"
    if evaluations.exists():
        with open(evaluations, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows:
            last = rows[-1]
            row.update({f"eval_{k}": last.get(k, "") for k in ("episode", "P_T", "sum_u", "itb")})
    return row


def _table(rows: list[dict[str, Any]], names: list[str]) -> str:
    def itb(row: dict[str, Any]) -> float:
        try:
            return float(row.get("eval_itb") or "-inf")
        except ValueError:
            return float("-inf")

    columns = ["run", "seed", *names, "episodes", "wall_s", "eval_P_T", "eval_sum_u", "eval_itb"]
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in sorted(rows, key=itb, reverse=True):
        lines.append("| " + " | ".join(_spelled(row.get(c, "")) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def sweep(
    base: TrainConfig,
    config: SweepConfig,
    out_dir: Path,
    cluster: ClusterConfig | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every planned run (on ``cluster`` where given) and write the summary; returns its
    rows in plan order."""
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = plan_runs(base, config)
    names = [name for name, _ in config.grid]
    rows: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(runs), unit="run", desc="sweep", disable=not progress)

    def record(label: str, cfg: TrainConfig, result: dict[str, Any]) -> None:
        rows[label] = {"run": label, "seed": cfg.seed,
                       **{n: getattr(cfg, n) for n in names}, **result}  # fmt: skip
        bar.update()
        log.info("run %s: %s", label, result)

    if cluster is None:
        for label, cfg in runs:
            record(label, cfg, run_one(cfg, out_dir / label))
    else:
        import ray

        from agent.cluster import connected

        with connected(cluster):
            task = ray.remote(num_cpus=cluster.cpus_per_actor, max_retries=3)(run_one)
            queue, running = list(runs), {}
            while queue or running:
                while queue and len(running) < cluster.actors:
                    label, cfg = queue.pop(0)
                    running[task.remote(cfg, out_dir / label)] = (label, cfg)
                ready, _ = ray.wait(list(running), num_returns=1)
                label, cfg = running.pop(ready[0])
                record(label, cfg, ray.get(ready[0]))
    bar.close()
    ordered = [rows[label] for label, _ in runs]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(dict.fromkeys(k for r in ordered for k in r)))
    writer.writeheader()
    writer.writerows({k: _spelled(v) for k, v in row.items()} for row in ordered)
    write_atomic(out_dir / "summary.csv", text.getvalue().encode())
    write_atomic(out_dir / "summary.md", _table(ordered, names).encode())
    return ordered


__all__ = ["SweepConfig", "plan_runs", "run_one", "sweep"]
