"""Reinforcement-learning environments: the car under a realism profile as dm_env and Gymnasium environments."""
