"""The curiosity agent: the environment, the policies (baselines and the learned one), the
recurrent DQN, its training and the evaluation harness.

Importing the package loads nothing heavy: the flight runner imports the policies, the step
rules and the observation encoder from here without Gymnasium or the simulator
(``agent.env`` registers the environment when it is imported).
"""
