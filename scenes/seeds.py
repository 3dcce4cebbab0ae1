"""Which scene seeds serve which purpose, in one place, so that no two purposes share a scene.

Evaluation session ``s`` uses seeds ``s * EPISODE_SEED_STRIDE + i`` (below 1,000,000), agent
training draws its scenes from ``SCENE_SEEDS``, and pretraining the trainee's base model
renders from ``SEED_OFFSET`` up. A test or validation scene is therefore never one the agent or
the base model was trained on.
"""

EPISODE_SEED_STRIDE = 1000
"""Episode ``i`` of evaluation seed ``s`` uses seed ``s * EPISODE_SEED_STRIDE + i``."""
SCENE_SEEDS = (1_000_000, 9_000_000)
"""Training scene seeds: above ``curiosity evaluate``'s sessions 0-999, below pretraining's."""
SEED_OFFSET = 10_000_000
"""Pretraining scene ``i`` is drawn from seed ``SEED_OFFSET + i``."""
