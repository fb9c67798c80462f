"""Flat reinforcement learning: networks, rollouts and the algorithms (ppo, trpo, td3, es, ars)."""
