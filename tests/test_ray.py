"""Ray scale-out (the ``ray`` extra), on a real local Ray cluster: evaluation episodes as Ray
work, distributed acting for training, a killed actor, a killed learner, and sweeps.

Each test starts its own local cluster (``--ray local``) and ends it; the ones that kill
processes run the learner as a subprocess in a session of its own, so that everything it
started can be ended with it."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from agent.config import ClusterConfig
from curiosity_cli import main
from tests.support.tiny_training import tiny_config

ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install -e .[ray]")

pytestmark = pytest.mark.slow

LOCAL = ClusterConfig(address="local", actors=2)
TINY_FLAGS = [
    "--n-envs", "1", "--budget", "12", "--fixed-scene", "4242", "--curriculum", "0-0",
    "--batch", "2", "--seq-len", "4", "--learning-starts", "4", "--train-every", "2",
    "--target-update-every", "3", "--replay-steps", "400", "--eval-every", "0",
    "--checkpoint-every", "1", "--threads", "1", "--no-rerun",
]  # fmt: skip
"""tiny_config as flags, with episodes long enough (12 steps) to kill something mid-run."""


def tiny(**changes: object):
    return tiny_config(budget=12, replay_steps=400, rerun=False, **changes)


def rows(out: Path) -> list[dict[str, str]]:
    with open(out / "train.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "steps_per_s"} for r in csv.DictReader(f)]


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, weights_only=True)["network"]


def same_weights(a: Path, b: Path) -> bool:
    wa, wb = weights(a), weights(b)
    return wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def pids_of(title: str, session: int) -> set[int]:
    """Processes in ``session`` whose command line starts with ``title`` (Ray names its
    actors' processes ``ray::ClassName``). A cluster started by a learner in its own session
    (:class:`Learner`) keeps its processes there, so another Ray job on the machine, or a
    finished cluster's actors still exiting, are not counted."""
    out = subprocess.run(["pgrep", "-f", f"^{title}"], capture_output=True, text=True)
    return {p for p in map(int, out.stdout.split()) if _session_of(p) == session}


def _session_of(pid: int) -> int | None:
    try:
        return os.getsid(pid)
    except ProcessLookupError:  # it exited since pgrep listed it
        return None


class Learner:
    """``curiosity train --ray local`` as a subprocess in its own session."""

    def __init__(self, out: Path, *flags: str) -> None:
        self.out = out
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "curiosity_cli", "train", "--out", str(out), *flags,
             "--ray", "local", "--actors", "2"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        )  # fmt: skip

    def wait_rows(self, n: int, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            path = self.out / "train.csv"
            if path.exists() and len(rows(self.out)) >= n:
                return
            assert self.proc.poll() is None, self.proc.communicate()[0][-3000:]
            time.sleep(0.05)
        raise AssertionError(f"fewer than {n} episodes in {timeout_s} s")

    def finish(self, timeout_s: float = 240.0) -> tuple[int, str]:
        try:
            output = self.proc.communicate(timeout=timeout_s)[0]
        finally:
            self.kill_session()
        return self.proc.returncode, output

    def kill_session(self) -> None:
        with contextlib.suppress(ProcessLookupError):  # the learner and the cluster it started
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)


def test_a_local_cluster_serves_loopback_only() -> None:
    from agent.cluster import connected

    with connected(LOCAL) as resources:
        assert resources["CPU"] >= 1
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
    assert not ray.is_initialized()


def test_evaluate_on_ray_writes_the_local_results(tmp_path: Path) -> None:
    flags = ["evaluate", "--strategies", "random,orbit,uncertainty", "--episodes", "2",
             "--budget", "6", "--n-obs", "0-2"]  # fmt: skip
    assert main([*flags, "--out", str(tmp_path / "local")]) == 0
    assert main([*flags, "--out", str(tmp_path / "ray"), "--ray", "local", "--actors", "2"]) == 0
    local = json.loads((tmp_path / "local" / "results.json").read_text())
    on_ray = json.loads((tmp_path / "ray" / "results.json").read_text())
    assert local == on_ray
    assert len(local["strategies"]["random"]["episodes"]) == 2


def test_distributed_training_learns_and_repeats_itself(tmp_path: Path) -> None:
    from agent.distributed import train_distributed

    config = tiny(episodes=6, averages=(0.9,))
    a = train_distributed(config, LOCAL, tmp_path / "a", progress=False)
    b = train_distributed(config, LOCAL, tmp_path / "b", progress=False)
    state = torch.load(a, weights_only=True)
    assert state["counters"]["episode"] == 6 and state["counters"]["updates"] > 0
    assert [r["episode"] for r in rows(tmp_path / "a")] == [str(e) for e in range(6)]
    assert same_weights(a, b) and rows(tmp_path / "a") == rows(tmp_path / "b")
    throughput = json.loads((tmp_path / "a" / "throughput.json").read_text())
    assert throughput["actors"] == 2 and throughput["env_steps_per_s"] > 0
    assert throughput["bytes_per_step"] > 84 * 84 * 5  # an image a step, at least
    # the single-process run, for comparison: it learns from the same episodes, but its
    # actor is never behind the learner, so its numbers are its own
    from agent.train import train

    c = train(config, tmp_path / "c", progress=False)
    assert [r["scene_seed"] for r in rows(tmp_path / "c")] == [
        r["scene_seed"] for r in rows(tmp_path / "a")
    ]
    assert torch.load(c, weights_only=True)["counters"]["episode"] == 6


def test_a_killed_actor_is_restarted_and_the_run_completes_unchanged(tmp_path: Path) -> None:
    episodes, flags = 8, ["--episodes", "8", *TINY_FLAGS]
    assert main(["train", "--out", str(tmp_path / "a"), *flags, "--ray", "local"]) == 0
    learner = Learner(tmp_path / "b", *flags)

    def actors() -> set[int]:  # this learner's only, whatever else runs on the machine
        return pids_of("ray::RoundActor", learner.proc.pid)

    try:
        learner.wait_rows(1)
        before = actors()
        assert len(before) == 2, before
        victim = min(before)
        os.kill(victim, signal.SIGKILL)
        deadline = time.monotonic() + 60
        while not (actors() - before) and time.monotonic() < deadline:
            time.sleep(0.1)  # Ray starts a new actor process in its place
        assert actors() - before, "no actor restarted"
        status, output = learner.finish()
    finally:
        learner.kill_session()
    assert status == 0, output[-3000:]
    assert "Traceback" not in output
    assert [r["episode"] for r in rows(tmp_path / "b")] == [str(e) for e in range(episodes)]
    # the restarted actor played its rounds again with the same weights and seeds
    assert rows(tmp_path / "a") == rows(tmp_path / "b")
    assert same_weights(tmp_path / "a" / "checkpoint.pt", tmp_path / "b" / "checkpoint.pt")


@pytest.mark.parametrize("how", ["SIGINT", "SIGKILL"])
def test_a_stopped_or_killed_learner_resumes_from_its_last_checkpoint(
    tmp_path: Path, how: str
) -> None:
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) stops the run with a
    checkpoint and exit 0; SIGKILL leaves the last scheduled one. Either way --resume ends it."""
    episodes, out = 8, tmp_path / "run"
    learner = Learner(out, "--episodes", str(episodes), *TINY_FLAGS)
    try:
        learner.wait_rows(3)
        if how == "SIGINT":
            os.killpg(learner.proc.pid, signal.SIGINT)
            assert learner.proc.wait(timeout=60) == 0
    finally:
        learner.kill_session()
    saved = torch.load(out / "checkpoint.pt", weights_only=True)["counters"]["episode"]
    assert 1 <= saved < episodes
    resumed = Learner(out, "--resume")
    status, output = resumed.finish()
    assert status == 0, output[-3000:]
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["counters"]["episode"] == episodes
    # episodes after the checkpoint were logged, then redone: the log keeps each once
    assert [r["episode"] for r in rows(out)] == [str(e) for e in range(episodes)]


def test_a_sweep_trains_every_run_once_and_summarises_them(tmp_path: Path) -> None:
    flags = ["sweep", "--out", str(tmp_path), "--seeds", "0,1", "--set", "lr=0.001",
             "--set", "lr=0.0001", "--episodes", "2", *TINY_FLAGS, "--eval-every", "2",
             "--eval-episodes", "1", "--ray", "local", "--actors", "2"]  # fmt: skip
    assert main(flags) == 0
    names = ["seed0-lr0.001", "seed0-lr0.0001", "seed1-lr0.001", "seed1-lr0.0001"]
    with open(tmp_path / "summary.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    assert [r["run"] for r in summary] == names
    assert all(r["episodes"] == "2" and r["eval_P_T"] for r in summary)
    for name in names:
        config = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)["config"]
        assert (config["seed"], config["lr"]) == (int(name[4]), float(name.split("lr")[1]))
    table = (tmp_path / "summary.md").read_text()
    assert all(name in table for name in names)
    # run again: every run resumes finished, nothing is trained twice
    assert main(flags) == 0
    assert all(len(rows(tmp_path / name)) == 2 for name in names)


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["train", "--actors", "2"], "--actors"),
        (["sweep", "--set", "nonsense=1"], "--set"),
        (["sweep", "--set", "lr=fast"], "--set lr"),
        (["sweep", "--set", "budget=0"], "--set"),
        (["train", "--ray", "local", "--actors", "0"], "--actors"),
    ],
)
def test_bad_cluster_and_sweep_arguments_are_named(
    tmp_path: Path, capsys, args: list[str], named: str
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--out", str(tmp_path / "x")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert named in err and "Traceback" not in err
