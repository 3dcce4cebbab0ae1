"""The agent's configurations, one frozen dataclass per component, each the single source of
its defaults: the environment's episode rules (:class:`EnvConfig`), an evaluation session
(:class:`EvalConfig`), a training run (:class:`TrainConfig`) and how a run spreads over a Ray
cluster (:class:`ClusterConfig`).

They import neither torch nor Gymnasium nor the renderer, so the ``curiosity`` command builds
its flags from them (:mod:`orbit.cli_args`) and ``--help`` stays instant.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from agent.idle import LapGuard
from agent.policies import BASELINES, make_policy
from orbit.geometry import OrbitConfig
from scenes.seeds import EPISODE_SEED_STRIDE, SEED_OFFSET
from scenes.world import SceneConfig
from trainee.detector import DETECTION_THRESHOLD
from trainee.tracker import TrackerConfig

AGENT = "agent"
"""Strategy name of the learned curiosity agent (needs ``checkpoint``)."""


def tracker_config(
    part_check: bool, count_stays: bool, part_offset: float = TrackerConfig.part_offset
) -> TrackerConfig:
    """The trainee's tracker with its part check on (the default) or off, and stays using up
    the track (the default) or not. ValueError naming ``part_offset`` if it is out of range."""
    part = {} if part_check else {"part_max_scale": math.inf}
    return TrackerConfig(count_stays=count_stays, part_offset=part_offset, **part)


@dataclass(frozen=True)
class EnvConfig:
    """One episode's rules; the defaults are the paper's."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Scenes drawn for episodes (its ``n_obs`` range is what a curriculum moves)."""
    budget: int = 100
    """Time budget T: steps that cost time (all but a stay with nothing tracked)."""
    max_steps: int = 400
    """Hard cap on all steps, timed or not (truncation)."""
    w_p: float = 0.8
    """Weight of the learning reward against the asking penalty."""
    reward_scale: float = 10.0
    """Factor on the AP gain before clipping to [-1, 1]."""
    return_cost: float = 0.0
    """Reward taken off a move back to the view the previous move left, when neither move
    trained (not in the paper; 0: its reward). Second stages learnt that back-and-forth as a way
    to pass time without asking, and stayed in it for whole episodes (agent.md)."""
    detector: str = "fast"
    """Trainee detector: "fast", "naive" or "ssd300"."""
    detection_threshold: float = DETECTION_THRESHOLD
    """Detections below this confidence are left out of the state (paper: 0.3)."""
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    """The trainee's tracker."""
    random_start: bool = True
    """Start at a random view (else view 0), unless ``options["start_view"]`` is given."""

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError(f"budget must be >= 1, got {self.budget}")
        if self.max_steps < self.budget:
            raise ValueError(f"max_steps ({self.max_steps}) must be >= budget ({self.budget})")
        if not 0.0 <= self.w_p <= 1.0:
            raise ValueError(f"w_p must be in [0, 1], got {self.w_p}")
        if not self.reward_scale > 0.0:
            raise ValueError(f"reward_scale must be > 0, got {self.reward_scale}")
        if self.return_cost < 0.0:
            raise ValueError(f"return_cost must be >= 0, got {self.return_cost}")

    @property
    def orbit(self) -> OrbitConfig:
        return self.scene.orbit


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation session; the defaults are the paper's simulation protocol."""

    strategies: tuple[str, ...] = BASELINES
    """Strategy names (``make_policy`` names, or ``"agent"``); results keep this order."""
    episodes: int = 15
    """Simulated episodes per strategy (paper: 15). Ignored when ``scenes`` is given."""
    seed: int = 0
    """Session seed: fixes every episode's scene, start view and trainee randomness."""
    budget: int = 100
    """Time budget T per episode (paper: 100 in simulation, 240 in the field)."""
    n_obs: tuple[int, int] = (10, 15)
    """Inclusive range of obstacles in simulated scenes (paper: 10-15)."""
    decoys: int = 0
    """Decoys (subject look-alikes) in simulated scenes."""
    props: tuple[int, int] = (0, 0)
    """Range of props (pybullet's textured models) in simulated scenes, as
    ``SceneConfig.props``."""
    style: str = "flat"
    """How simulated scenes are photographed, as ``SceneConfig.style`` (flat, varied, mixed)."""
    texture_dir: str | None = None
    """Photographs the varied style cuts textures from, as ``SceneConfig.texture_dir``."""
    detector: str = "fast"
    """Trainee detector, as in :class:`EnvConfig`."""
    checkpoint: str | None = None
    """Weights of the learned agent; required when ``"agent"`` is among the strategies."""
    lap_moves: int = LapGuard.moves
    """The agent's lap guard, as ``LapGuard.moves`` (0: the network alone, as trained)."""
    lap_confidence: float = LapGuard.confidence
    """The agent's lap guard, as ``LapGuard.confidence``."""
    part_check: bool = True
    """The tracker's part check (``TrackerConfig.part_max_scale``): a tracked box well inside
    a much larger confident detection ends the track. Off: the trainee of the tables made
    before 2026-12-24."""
    part_offset: float = TrackerConfig.part_offset
    """The part check's offset, as ``TrackerConfig.part_offset``: the detection's centre must
    lie at least this share of its size off the tracked box's, so that a box only inflated
    round the subject does not end the track. 0: evaluations made before 2026-12-25."""
    count_stays: bool = TrackerConfig.count_stays
    """Whether a stay uses up the track, as ``TrackerConfig.count_stays`` (yes: every table so
    far; no: the rule run X5 trains with)."""
    workers: int = 1
    """Processes running (strategy, episode) jobs; 1 runs everything in this process."""
    scenes: tuple[str, ...] = ()
    """Recorded scene directories (COCO, see orbit.coco); empty: simulated scenes."""
    starts: int = 5
    """Field protocol: each recorded scene is run from this many evenly spaced start views."""
    max_steps: int | None = None
    """Cap on all steps of an episode, timed or not; None: ``4 * budget``."""

    def __post_init__(self) -> None:
        if self.max_steps is None:
            object.__setattr__(self, "max_steps", 4 * self.budget)
        for name in ("episodes", "budget", "workers", "starts"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        self.lap_guard()  # ValueError naming lap_moves or lap_confidence
        self.tracker_config()  # ValueError naming part_offset
        if not self.strategies:
            raise ValueError("strategies must not be empty")
        if len(set(self.strategies)) != len(self.strategies):
            raise ValueError(f"strategies repeat a name: {list(self.strategies)}")
        # Episode seeds must not collide across sessions nor reach the pretraining scenes.
        if self.episodes > EPISODE_SEED_STRIDE:
            raise ValueError(f"episodes must be <= {EPISODE_SEED_STRIDE}, got {self.episodes}")
        if not 0 <= self.seed < SEED_OFFSET // EPISODE_SEED_STRIDE - 1:
            raise ValueError(
                f"seed must be in [0, {SEED_OFFSET // EPISODE_SEED_STRIDE - 1}), got {self.seed}"
            )
        assert self.max_steps is not None
        if self.max_steps < self.budget:
            raise ValueError(f"max_steps ({self.max_steps}) must be >= budget ({self.budget})")
        object.__setattr__(self, "props", tuple(int(v) for v in self.props))

    def tracker_config(self) -> TrackerConfig:
        """The trainee's tracker under these settings."""
        return tracker_config(self.part_check, self.count_stays, self.part_offset)

    def lap_guard(self) -> LapGuard:
        """The learned agent's lap guard."""
        return LapGuard(moves=self.lap_moves, confidence=self.lap_confidence)

    def env_config(self) -> EnvConfig:
        """The environment every episode runs in (raises ValueError on a bad scene range)."""
        assert self.max_steps is not None
        scene = SceneConfig(
            n_obs=tuple(self.n_obs),
            decoys=self.decoys,
            props=self.props,
            style=self.style,
            texture_dir=self.texture_dir,
        )
        return EnvConfig(
            scene=scene,
            budget=self.budget,
            max_steps=self.max_steps,
            detector=self.detector,
            tracker=self.tracker_config(),
        )


@dataclass(frozen=True)
class TrainConfig:
    """One training run; the defaults fit about three hours on two CPU cores."""

    episodes: int = 2000
    """Training episodes in all (the paper used more than 14,000 scenes)."""
    seed: int = 0
    """Run seed: network init, exploration, replay sampling and every episode's scene."""
    n_envs: int = 4
    """Environments stepped together in this process; their actions come from one forward."""
    gamma: float = 0.99
    """Discount factor of the TD targets."""
    lr: float = 1e-4
    """Adam learning rate."""
    batch: int = 16
    """Sequences per gradient update."""
    seq_len: int = 16
    """Steps per sequence; the first half only warms up the LSTM state (burn-in)."""
    lstm_hidden: int = 256
    """Units of the Q-network's LSTM."""
    stored_state: bool = True
    """Replay keeps the acting LSTM state of every step and each sampled sequence starts from
    it (R2D2, Kapturowski et al. 2019) instead of zeros. From zeros, nothing further back than
    a sequence's own 16 steps can inform a value (an ask answered "not visible", stays made),
    though the agent acts on whole episodes from one state. Runs from before this field had
    it off (``training_support.ADDED_FIELDS``)."""
    time_input: bool = True
    """The network also reads the share of the time budget spent (``agent.dqn``; not in the
    paper): with it the state is Markov for the finite budget, so "label a second view once
    the first has had enough rounds" needs no counting in the LSTM. Off: the paper's inputs.
    On by default since the shipped agent has it; runs from before this field had it off."""
    coverage_input: bool = False
    """The network also reads the label coverage (``agent.dqn``; not in the paper; needs
    ``time_input``): how far the nearest view trained with a box is, which decides whether a
    second label pays. With ``init_from`` a network without it starts with a zero weight on it,
    so the run begins from that network's policy exactly."""
    trainee_input: bool = False
    """The network also reads the detector's best confidence at the view and the track's age
    (``agent.dqn``; not in the paper; needs ``coverage_input``): whether a view is learnt, and
    how soon the track ends. Widened from a network without them like ``coverage_input``."""
    asked_input: bool = False
    """The network also reads the ring distance to the nearest view already asked (``agent.dqn``;
    not in the paper; needs ``trainee_input``): a view asked in vain looks, without it, like one
    never asked. Widened from a network without it like ``coverage_input``."""
    replay_steps: int = 30_000
    """Replay capacity in steps (35 KB each: about 1 GB)."""
    learning_starts: int = 2000
    """Transitions in replay before the first update."""
    train_every: int = 32
    """Environment steps (over all environments) per gradient update. With batch 16 x 16 this
    replays each step 8 times, as Atari DQN does (32 x 1 every 4 steps); an update costs about
    200 ms on 2 cores, so every 8 steps made training 3x slower (20 against 60 steps/s)."""
    target_update_every: int = 500
    """Gradient updates between copies of the online network into the target network."""
    max_grad_norm: float = 10.0
    """Gradients are clipped to this global norm (stability with a recurrent network)."""
    epsilon_start: float = 1.0
    """Exploration rate at the first episode."""
    epsilon_end: float = 0.1
    """Exploration rate after the decay."""
    epsilon_fraction: float = 0.4
    """Epsilon falls linearly from start to end over this fraction of the episodes, then stays."""
    guides: tuple[str, ...] = ("ask2stay50gap10", "ask3stay30gap5")
    """Rule strategies (``make_policy`` names such as ``ask2stay20gap10``) that play a share of
    the training episodes in the agent's place; each guided episode draws one and plays it
    without exploration noise (a random ask is one the rule never makes up for). Q-learning is
    off-policy, so the learner values their sequences as well as its own: epsilon-greedy alone
    almost never strings together an ask and the twenty stays that make it pay."""
    guide_fraction: float = 0.25
    """Share of the training episodes played by a guide (0: the paper's exploration alone).
    The defaults, with ``time_input``, are the shipped agent's recipe."""
    demo_weight: float = 0.0
    """Weight of DQfD's large-margin loss on the guides' steps (Hester et al. 2018; 0: off, so
    their episodes are plain off-policy data); DQfD uses 1. At 1 with the ask-and-stay rules
    the agent learned only the rules' start, ask once and stay (docs/agent.md)."""
    demo_margin: float = 0.8
    """Margin by which the guide's action must lead the others' Q values (DQfD: 0.8)."""
    init_from: str | None = None
    """A checkpoint (or exported policy) whose network starts this run in place of a random
    initialisation: a second training stage. The replay and optimizer start empty."""
    curriculum: tuple[int, int] = (10, 20)
    """Obstacle level at the first and the last episode, linear in between (paper: 10 -> 20)."""
    curriculum_spread: int = 2
    """Episode e draws n_obs uniformly from [level(e) - spread, level(e)] (at least 0): scenes
    vary at each level, and the hardest scenes come only at the end."""
    decoys: tuple[int, int] = (0, 0)
    """Decoys (subject look-alikes) per training scene, drawn uniformly from this range per
    episode; 0-0: the paper's scenes. The hard test set has 2, which a run trained on none
    meets only there; two runs with 0-2 validated no better on it (docs/agent.md)."""
    budget: int = 100
    """Time budget T of each episode; the step cap is 4 T, as in evaluation."""
    budgets: tuple[int, ...] = ()
    """Budgets to draw each training episode's T from, uniformly (for example ``100,240``:
    the simulation's and the field's), so that the policy does not learn one budget's plan;
    the observation's time is the share of the episode's own budget spent. Empty: every
    episode has ``budget``. Evaluation during training uses ``budget``."""
    style: str = "flat"
    """How training (and its evaluation) scenes are photographed, as ``SceneConfig.style``."""
    texture_dir: str | None = None
    """Photographs the varied style cuts textures from, as ``SceneConfig.texture_dir``."""
    props: tuple[int, int] = (0, 0)
    """Range of props (pybullet's textured models) in training and evaluation scenes, as
    ``SceneConfig.props``."""
    w_p: float = 0.8
    """Weight of the learning reward against the asking penalty (paper: 0.8)."""
    return_cost: float = 0.0
    """Reward taken off a move back to the view the previous move left, when neither move
    trained (0: the paper's reward)."""
    detector: str = "fast"
    """Trainee detector (see EnvConfig)."""
    part_check: bool = True
    """The tracker's part check, as ``EvalConfig.part_check`` (runs stored before it existed
    resume without it, as they were trained)."""
    part_offset: float = TrackerConfig.part_offset
    """The part check's offset, as ``EvalConfig.part_offset`` (runs stored before it existed
    resume with 0, as they were trained)."""
    count_stays: bool = TrackerConfig.count_stays
    """Whether a stay uses up the track, as ``EvalConfig.count_stays`` (runs stored before the
    choice existed resume with stays counted, as they were trained)."""
    fixed_scene: int | None = None
    """Scene seed to train on in every episode, rendered once with ``curriculum[0]`` obstacles
    (tests, debugging); None: a fresh scene each episode."""
    eval_every: int = 100
    """Episodes between evaluations on held-out scenes (0: never)."""
    eval_episodes: int = 5
    """Held-out episodes per evaluation."""
    eval_seed: int = 900
    """Evaluation session seed, as ``curiosity evaluate --seed``: scenes 1000 s + i."""
    eval_n_obs: tuple[int, int] = (10, 15)
    """Obstacles of the evaluation scenes (the paper's evaluation distribution)."""
    averages: tuple[float, ...] = (0.998,)
    """Decays of Polyak-averaged copies of the network kept beside it (``agent.weight_average``;
    not in the paper); 0.998 averages over about the last 500 updates (150 episodes). They
    never act or enter the targets, so they change nothing that is learned; they are snapshot
    and can be exported (``curiosity export --average D``). Their snapshots validated more
    evenly than the network's own (docs/agent.md). Empty: none."""
    snapshot_every: int = 0
    """Episodes between policy snapshots of the network and of each average, written to
    ``DIR/snapshots/`` for validation after the run (0: none)."""
    checkpoint_every: int = 50
    """Episodes between checkpoints (one is always written at the end, and on Ctrl-C); each
    rewrites the replay file too (about 1 GB when full)."""
    threads: int = 2
    """torch threads (the trainee and the agent share them)."""
    rerun: bool = True
    """Also log to a Rerun recording (train.rrd)."""

    def __post_init__(self) -> None:
        for name in (
            "episodes",
            "n_envs",
            "batch",
            "train_every",
            "target_update_every",
            "checkpoint_every",
            "threads",
            "eval_episodes",
            "budget",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.seq_len < 2 or self.replay_steps < 4 * self.seq_len:
            raise ValueError("need seq_len >= 2 and replay_steps >= 4 seq_len")
        if not 0.0 <= self.epsilon_end <= self.epsilon_start <= 1.0:
            raise ValueError("need 0 <= epsilon_end <= epsilon_start <= 1")
        if not 0.0 < self.epsilon_fraction <= 1.0 or not 0.0 <= self.gamma <= 1.0:
            raise ValueError("need 0 < epsilon_fraction <= 1 and 0 <= gamma <= 1")
        if min(self.curriculum) < 0 or self.curriculum_spread < 0 or self.eval_every < 0:
            raise ValueError("curriculum, curriculum_spread and eval_every must be >= 0")
        if self.coverage_input and not self.time_input:
            raise ValueError("coverage_input needs time_input")
        if any(b < 1 for b in self.budgets):
            raise ValueError(f"budgets must be >= 1, got {self.budgets}")
        object.__setattr__(self, "budgets", tuple(int(b) for b in self.budgets))
        if self.trainee_input and not self.coverage_input:
            raise ValueError("trainee_input needs coverage_input")
        if self.asked_input and not self.trainee_input:
            raise ValueError("asked_input needs trainee_input")
        if self.decoys[0] > self.decoys[1]:
            raise ValueError(f"decoys must be a range A-B with A <= B, got {self.decoys}")
        for n in self.decoys:  # the scene's own bounds, checked now rather than mid-run
            SceneConfig(decoys=n, **self.scene_look())
        if any(not 0.0 < d < 1.0 for d in self.averages):
            raise ValueError(f"averages must be decays in (0, 1), got {self.averages}")
        if self.snapshot_every < 0:
            raise ValueError(f"snapshot_every must be >= 0, got {self.snapshot_every}")
        if not 0.0 <= self.guide_fraction <= 1.0:
            raise ValueError(f"guide_fraction must be in [0, 1], got {self.guide_fraction}")
        if self.demo_weight < 0.0 or self.demo_margin < 0.0:
            raise ValueError("demo_weight and demo_margin must be >= 0")
        if self.guide_fraction > 0 and not self.guides:
            raise ValueError("guides must name at least one strategy when guide_fraction > 0")
        for name in self.guides:
            if name in ("agent", "oracle"):
                raise ValueError(f"guides must be rule strategies, got {name!r}")
            make_policy(name)  # ValueError names an unknown strategy
        object.__setattr__(self, "guides", tuple(str(v) for v in self.guides))
        object.__setattr__(self, "averages", tuple(float(v) for v in self.averages))
        object.__setattr__(self, "curriculum", tuple(int(v) for v in self.curriculum))
        object.__setattr__(self, "decoys", tuple(int(v) for v in self.decoys))
        object.__setattr__(self, "eval_n_obs", tuple(int(v) for v in self.eval_n_obs))
        object.__setattr__(self, "props", tuple(int(v) for v in self.props))
        tracker_config(self.part_check, self.count_stays, self.part_offset)  # names part_offset

    def scene_look(self) -> dict[str, Any]:
        """The SceneConfig fields every training and evaluation scene of the run shares."""
        return {"style": self.style, "texture_dir": self.texture_dir, "props": self.props}

    def env_config(self) -> EnvConfig:
        return EnvConfig(
            scene=SceneConfig(**self.scene_look()),
            budget=self.budget,
            max_steps=4 * self.budget,
            w_p=self.w_p,
            return_cost=self.return_cost,
            detector=self.detector,
            tracker=tracker_config(self.part_check, self.count_stays, self.part_offset),
        )


class ClusterError(RuntimeError):
    """A Ray cluster could not be had, or failed a run (the message says which)."""


@dataclass(frozen=True)
class ClusterConfig:
    """How ``curiosity train``, ``evaluate`` and ``sweep`` spread over a Ray cluster (the
    ``ray`` extra). Not part of a run's configuration: a run may resume on another cluster."""

    address: str = "auto"
    """The Ray cluster: auto joins the one `ray start` runs on this machine (or RAY_ADDRESS)
    and else starts a local one; local always starts a local one; else a head's HOST:PORT."""
    actors: int = 2
    """Processes that play episodes (train), evaluation workers (evaluate) or concurrent runs
    (sweep)."""
    jobs_per_actor: int = 2
    """Rounds queued at each training actor, so that it does not wait for the learner between
    rounds (more: its weights are staler)."""
    weights_every: int = 8
    """Gradient updates between two broadcasts of the learner's weights to the actors."""
    cpus_per_actor: float = 1.0
    """CPUs Ray reserves for each actor (the learner runs in the driver, outside them)."""

    def __post_init__(self) -> None:
        for name in ("actors", "jobs_per_actor", "weights_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.cpus_per_actor <= 0:
            raise ValueError(f"cpus_per_actor must be > 0, got {self.cpus_per_actor}")
        if not self.address:
            raise ValueError("address must name a cluster, auto or local")
