"""Sequence replay for the recurrent agent: a ring buffer of whole episodes, sampled in runs.

A recurrent Q-network learns from runs of consecutive steps, not from single transitions, so
the buffer keeps steps in the order they happened and samples ``seq_len`` of them at a time.
Each episode of n transitions occupies n + 1 slots: its observations s_0..s_{n-1} with their
actions, rewards and termination flags, then the final observation s_n alone, so that every
transition's next observation is the slot after it (a truncated episode bootstraps from s_n).
A sampled run never crosses into another episode: slots that belong to another episode (or to
none) are zero-padded and marked invalid.

Episodes must be added whole and in order (the trainer stages each environment's episode and
adds it when the episode ends, so parallel environments never interleave in the buffer).
Memory is dominated by the uint8 images: 84 * 84 * 5 = 35 KB a step, about 1 GB for the
default 30,000 steps.

With ``state_size`` > 0 the buffer also keeps the LSTM state (h, c) the acting network had
before each step, and a sampled run comes with the state at its first step: R2D2's stored
recurrent state (Kapturowski et al. 2019). A run drawn mid-episode then starts from what the
agent actually remembered there, not from zeros, so what the LSTM carries from further back
than the run (stays made, asks spent) reaches the loss. Another 2 KB a step at 256 units.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from orbit.durable import replacing

IMAGE_SHAPE = (84, 84, 5)
_ARRAYS = (
    "image", "position", "time", "coverage", "confidence", "track_age", "asked", "action",
    "reward", "done", "transition", "episode", "step", "demo",
)  # fmt: skip
_OPTIONAL = ("demo", "time", "coverage", "confidence", "track_age", "asked")
"""Arrays that replay files written before them lack (they load with their defaults)."""
_ABSENT = {"coverage": 1.0, "confidence": 0.0, "track_age": 1.0, "asked": 1.0}
"""The value of a scalar input where an observation lacks it: no label, no detection, no
track. Steps past a run's end read it too."""
_STATE = ("state_h", "state_c")
"""The stored LSTM state arrays, saved always and loaded where the file's meta gives them a
size (files from before stored states have none)."""


class SequenceReplay:
    """Ring buffer of ``capacity_steps`` slots sampled as runs of ``seq_len`` transitions."""

    def __init__(
        self,
        capacity_steps: int = 30_000,
        seq_len: int = 16,
        obs_shape: tuple = IMAGE_SHAPE,
        state_size: int = 0,
    ) -> None:
        if seq_len < 2 or capacity_steps <= seq_len:
            raise ValueError(
                f"need seq_len >= 2 and capacity > seq_len, got {seq_len}, {capacity_steps}"
            )
        if state_size < 0:
            raise ValueError(f"state_size must be >= 0, got {state_size}")
        self.capacity, self.seq_len, self.obs_shape = capacity_steps, seq_len, tuple(obs_shape)
        self.state_size = state_size
        self.image = np.zeros((capacity_steps, *self.obs_shape), dtype=np.uint8)
        self.position = np.zeros(capacity_steps, dtype=np.float32)
        self.time = np.zeros(capacity_steps, dtype=np.float32)
        """The budget share spent at each observation (the network reads it with time_input)."""
        self.coverage = np.ones(capacity_steps, dtype=np.float32)
        """The label coverage of each observation (read with coverage_input; 1 where absent)."""
        self.confidence = np.zeros(capacity_steps, dtype=np.float32)
        self.track_age = np.ones(capacity_steps, dtype=np.float32)
        """The detector's best confidence and the track's age (read with trainee_input)."""
        self.asked = np.ones(capacity_steps, dtype=np.float32)
        """The distance to the nearest view asked (read with asked_input; 1 where absent)."""
        self.action = np.zeros(capacity_steps, dtype=np.int8)
        self.reward = np.zeros(capacity_steps, dtype=np.float32)
        self.done = np.zeros(capacity_steps, dtype=bool)
        self.transition = np.zeros(capacity_steps, dtype=bool)
        """True where the slot holds a transition; False for an episode's final observation."""
        self.episode = np.full(capacity_steps, -1, dtype=np.int64)
        """Episode id of each slot; -1: never written."""
        self.step = np.zeros(capacity_steps, dtype=np.int32)
        """Index of the slot within its episode."""
        self.demo = np.zeros(capacity_steps, dtype=bool)
        """True where the action was a guide's (a demonstration), not the agent's own."""
        self.state_h = np.zeros((capacity_steps, state_size), dtype=np.float32)
        self.state_c = np.zeros((capacity_steps, state_size), dtype=np.float32)
        """The acting network's LSTM state before each step (zeros at an episode's start, and
        for an episode's final observation)."""
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    @property
    def transitions(self) -> int:
        """Transitions stored (slots less final observations)."""
        return int(self.transition[: self.size].sum())

    # -- writing -------------------------------------------------------------------------------
    def _write(self, obs: dict[str, np.ndarray], episode_id: int) -> int:
        i, prev = self.pos, (self.pos - 1) % self.capacity
        same = self.size > 0 and self.episode[prev] == episode_id
        if same and not self.transition[prev]:
            raise ValueError(f"episode {episode_id} already ended")
        self.image[i] = obs["image"]
        self.position[i] = float(np.asarray(obs["position"]).reshape(-1)[0])
        self.time[i] = float(np.asarray(obs["time"]).reshape(-1)[0])
        for key, absent in _ABSENT.items():
            getattr(self, key)[i] = float(np.asarray(obs.get(key, absent)).reshape(-1)[0])
        self.episode[i] = episode_id
        self.step[i] = self.step[prev] + 1 if same else 0
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        return i

    def add(
        self,
        obs: dict[str, np.ndarray],
        action: int,
        reward: float,
        done: bool,
        episode_id: int,
        demo: bool = False,
        state: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        """Store one transition: observation s_t, then action a_t, reward r_t, whether the
        episode terminated (not merely truncated) after it, and whether a guide chose a_t.
        ``state``: the (h, c) the acting network held before s_t, each (state_size,); needed
        exactly when the buffer keeps states."""
        if (state is None) != (self.state_size == 0):
            raise ValueError(f"this replay keeps LSTM states of size {self.state_size}")
        i = self._write(obs, episode_id)
        self.action[i], self.reward[i], self.done[i] = action, reward, done
        self.transition[i], self.demo[i] = True, demo
        if state is not None:
            self.state_h[i], self.state_c[i] = state

    def add_final(self, obs: dict[str, np.ndarray], episode_id: int) -> None:
        """Store an episode's last observation (the next observation of its last transition)."""
        i = self._write(obs, episode_id)
        self.action[i], self.reward[i], self.done[i] = 0, 0.0, False
        self.transition[i] = self.demo[i] = False
        self.state_h[i] = self.state_c[i] = 0.0

    # -- sampling ------------------------------------------------------------------------------
    def _trainable(self, idx: np.ndarray) -> np.ndarray:
        """Slots that are transitions whose next observation is stored."""
        nxt = (idx + 1) % self.capacity
        return self.transition[idx] & (self.episode[nxt] == self.episode[idx]) & (nxt != self.pos)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """``batch`` runs of ``seq_len`` transitions (``seq_len + 1`` observations).

        A run is placed so that its first loss step (``seq_len // 2`` in, after the burn-in) is
        a uniformly drawn transition, moved back to its episode's start where the episode began
        less than ``seq_len // 2`` steps before: such a run starts from the true zero LSTM state
        (``exact_start``) and is trained on every step, so early steps are trained as often as
        later ones. Returns ``obs`` (B, L+1, 84, 84, 5) uint8, ``position``, ``time``,
        ``coverage``, ``confidence``, ``track_age`` and ``asked`` (B, L+1, 1) float32,
        ``action`` (B, L) int64, ``reward``, ``done``, ``valid`` and ``demo`` (B, L) float32,
        ``exact_start`` (B,) bool and ``start`` (B,) slot indices; where the buffer keeps LSTM
        states, also ``state_h`` and ``state_c`` (B, state_size) at each run's first step.
        """
        n_ok = int(self._trainable(np.arange(self.size)).sum()) if self.size else 0
        if n_ok == 0:
            raise ValueError("the replay holds no complete transition to sample")
        chosen: list[np.ndarray] = []
        while sum(len(c) for c in chosen) < batch:
            cand = rng.integers(self.size, size=2 * batch)
            chosen.append(cand[self._trainable(cand)])
        first = np.concatenate(chosen)[:batch]

        length, half = self.seq_len, self.seq_len // 2
        back = np.minimum(half, self.step[first])
        start = (first - back) % self.capacity
        # The episode's beginning may have been overwritten: then start at the drawn step.
        intact = (self.episode[start] == self.episode[first]) & (
            self.step[start] == self.step[first] - back
        )
        start = np.where(intact, start, first)
        exact = intact & (self.step[start] == 0)

        idx = (start[:, None] + np.arange(length + 1)[None, :]) % self.capacity
        same = (self.episode[idx] == self.episode[start][:, None]) & (
            self.step[idx] == self.step[start][:, None] + np.arange(length + 1)[None, :]
        )
        same = np.cumprod(same, axis=1).astype(bool)  # a run stops where its episode does
        valid = same[:, :-1] & same[:, 1:] & self.transition[idx[:, :-1]]
        image = self.image[idx]
        image[~same] = 0
        position = np.where(same, self.position[idx], 0.0).astype(np.float32)
        time = np.where(same, self.time[idx], 0.0).astype(np.float32)
        states = {name: getattr(self, name)[start] for name in _STATE} if self.state_size else {}
        return {
            **states,
            "obs": image,
            "position": position[..., None],
            "time": time[..., None],
            **{
                key: np.where(same, getattr(self, key)[idx], absent).astype(np.float32)[..., None]
                for key, absent in _ABSENT.items()
            },
            "action": np.where(valid, self.action[idx[:, :-1]], 0).astype(np.int64),
            "reward": np.where(valid, self.reward[idx[:, :-1]], 0.0).astype(np.float32),
            "done": np.where(valid, self.done[idx[:, :-1]], False).astype(np.float32),
            "valid": valid.astype(np.float32),
            "demo": (valid & self.demo[idx[:, :-1]]).astype(np.float32),
            "exact_start": exact,
            "start": start.astype(np.int64),
        }

    # -- persistence ---------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything needed to continue exactly: the filled slots and the write position."""
        n = self.size
        state = {name: getattr(self, name)[:n] for name in (*_ARRAYS, *_STATE)}
        meta = (self.capacity, self.seq_len, self.pos, self.size, self.state_size)
        state["meta"] = np.array(meta, dtype=np.int64)
        state["obs_shape"] = np.array(self.obs_shape, dtype=np.int64)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output into a buffer of the same capacity and shape."""
        meta = [int(v) for v in state["meta"]]
        capacity, seq_len, pos, size = meta[:4]
        state_size = meta[4] if len(meta) > 4 else 0  # files from before stored states
        shape = tuple(int(v) for v in state["obs_shape"])
        ours = (self.capacity, self.seq_len, self.obs_shape, self.state_size)
        if (capacity, seq_len, shape, state_size) != ours:
            raise ValueError(
                f"replay of capacity {capacity}, seq_len {seq_len}, obs {shape}, LSTM state "
                f"{state_size} does not fit this buffer {ours}"
            )
        for name in (*_ARRAYS, *(_STATE if state_size else ())):
            array = getattr(self, name)
            if name in _OPTIONAL and name not in state:
                array[:] = _ABSENT.get(name, 0)
                continue
            if state[name].shape != (size, *array.shape[1:]):
                raise ValueError(f"replay array {name!r} has shape {state[name].shape}")
            array[:size] = state[name]
            array[size:] = -1 if name == "episode" else 0
        self.pos, self.size = pos, size

    def save(self, path: Path, extra: dict[str, np.ndarray] | None = None) -> None:
        """Write :meth:`state_dict` (plus ``extra`` arrays) to ``path`` with np.savez, atomically:
        a crash mid-write leaves the previous file in place."""
        with replacing(Path(path)) as tmp, open(tmp, "wb") as f:
            np.savez(f, **self.state_dict(), **(extra or {}))

    def load(self, path: Path) -> dict[str, np.ndarray]:
        """Read a :meth:`save` file (never unpickling); returns the arrays for the caller's
        own checks (``extra`` included)."""
        with np.load(Path(path), allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        required = [k for k in _ARRAYS if k not in _OPTIONAL]
        missing = [k for k in (*required, "meta", "obs_shape") if k not in arrays]
        if missing:
            raise ValueError(f"{path}: not a replay file (missing {missing})")
        self.load_state_dict(arrays)
        return arrays
