"""The curiosity agent: orbit geometry, the environment, policies, the DQN and evaluation."""

from gymnasium.envs.registration import register

ENV_ID = "curiosity/Orbit-v0"

register(id=ENV_ID, entry_point="agent.env:OrbitEnv")
