"""Ray, where a run spreads over a cluster: connecting, and evaluation episodes as Ray work.

Ray is an optional extra (``pip install -e .[ray]``): only ``curiosity train``, ``evaluate``
and ``sweep`` given ``--ray`` import this module, and nothing in ``flight/`` or on the drone
does. ``--ray auto`` joins the cluster that ``ray start --head`` runs on this machine (or
``RAY_ADDRESS``) and otherwise starts a local one for the run, listening on 127.0.0.1 only
(``--ray local`` always does that); ``--ray HOST:PORT`` joins a real cluster, whose nodes
must have this package installed (and, for recorded scenes, the scene directories at the same
paths).

Evaluation: each episode is one call on a pool of Ray actors, each holding one environment
(the detector and renderer load once per actor, not once per episode). A plan item fixes its
episode's randomness, so the results are those of a local run, whatever ran where.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator
from typing import Any

import ray
from ray.exceptions import RayError
from ray.util import ActorPool

from agent.config import ClusterConfig, ClusterError

LOOPBACK = "127.0.0.1"
"""Where a cluster this module starts listens (services bind to loopback unless told)."""

log = logging.getLogger(__name__)


def _start_or_join(address: str) -> None:
    """``ray.init`` for ``--ray ADDRESS``; ClusterError where the cluster cannot be had."""
    common = {
        "include_dashboard": False,
        "logging_level": logging.WARNING,
        "log_to_driver": False,
        "configure_logging": False,
    }
    local = {"_node_ip_address": LOOPBACK, **common}  # a local cluster serves loopback only
    try:
        if address == "local":
            ray.init(address="local", **local)
            return
        if address != "auto":
            ray.init(address=address, **common)
            return
        try:  # the cluster `ray start` runs here (or RAY_ADDRESS), else one of our own
            ray.init(address="auto", **common)
        except ConnectionError:
            ray.init(address="local", **local)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ClusterError(f"--ray {address}: {_one_line(exc)}") from exc


def _one_line(exc: BaseException) -> str:
    """An error in one line: a remote task's own exception rather than its traceback."""
    cause = getattr(exc, "cause", None)
    text = f"{type(cause).__name__}: {cause}" if isinstance(cause, BaseException) else str(exc)
    lines = text.strip().splitlines()
    return lines[0] if lines else type(exc).__name__


@contextlib.contextmanager
def connected(cluster: ClusterConfig) -> Iterator[dict[str, float]]:
    """Connected to (or running) the cluster for the duration; yields its resources. A
    cluster this call started is shut down after; one it joined keeps running. Errors of the
    cluster (a worker that cannot start, a node lost for good) come out as ClusterError."""
    already = ray.is_initialized()
    # Ray warns at every start that a future release stops overriding CUDA_VISIBLE_DEVICES
    # for CPU-only work; opting in to that future now keeps the warning out of the logs.
    os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
    if not already:
        _start_or_join(cluster.address)
    try:
        resources = ray.cluster_resources()
        log.info("Ray cluster: %s", {k: v for k, v in resources.items() if k in ("CPU", "GPU")})
        yield resources
    except RayError as exc:
        raise ClusterError(f"the Ray cluster failed the run: {_one_line(exc)}") from exc
    finally:
        if not already:
            ray.shutdown()


def _set_threads() -> None:
    import torch

    torch.set_num_threads(1)  # the actors are the parallelism; threads would only contend


class EpisodeWorker:
    """A Ray actor running evaluation episodes on one reused runner (``make_runner()``:
    :class:`agent.evaluate.EpisodeRunner` for the evaluation's config)."""

    def __init__(self, make_runner: Callable[[], Any]) -> None:
        _set_threads()
        self.runner = make_runner()

    def run(self, strategy: str, item: Any) -> dict[str, Any]:
        return self.runner.run(strategy, item)


def evaluate_on_ray(
    make_runner: Callable[[], Any],
    cluster: ClusterConfig,
    jobs: list[tuple[str, Any]],
    on_done: Callable[[], None],
) -> dict[tuple[str, int], dict[str, Any]]:
    """Run evaluation ``jobs`` ((strategy, plan item) pairs) on ``cluster.actors`` workers;
    returns each episode by (strategy, plan index). A worker that dies is restarted by Ray
    and its episode run again."""
    remote = ray.remote(num_cpus=cluster.cpus_per_actor, max_restarts=-1, max_task_retries=-1)(
        EpisodeWorker
    )
    workers = [remote.remote(make_runner) for _ in range(min(cluster.actors, len(jobs)))]
    pool = ActorPool(workers)
    done: dict[tuple[str, int], dict[str, Any]] = {}
    for episode in pool.map_unordered(lambda w, job: w.run.remote(*job), jobs):
        done[episode["strategy"], episode["index"]] = episode
        on_done()
    for worker in workers:
        ray.kill(worker)
    return done


__all__ = ["LOOPBACK", "EpisodeWorker", "connected", "evaluate_on_ray"]
