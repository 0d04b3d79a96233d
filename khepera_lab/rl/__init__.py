"""Reinforcement learning: Gymnasium and PettingZoo environments over Simulation, DDPG, training."""
