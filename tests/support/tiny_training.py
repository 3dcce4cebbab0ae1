"""The configuration of training runs that take seconds, shared by the training tests."""

from __future__ import annotations

from agent.config import TrainConfig


def tiny_config(**changes: object) -> TrainConfig:
    """A run of seconds: a fixed obstacle-free scene, a short budget, small batches."""
    base = dict(
        episodes=4, n_envs=1, budget=5, fixed_scene=4242, curriculum=(0, 0), curriculum_spread=0,
        batch=2, seq_len=4, lstm_hidden=16, learning_starts=4, train_every=2,
        target_update_every=3, replay_steps=200, eval_every=0, checkpoint_every=1, threads=1,
    )  # fmt: skip
    return TrainConfig(**{**base, **changes})
