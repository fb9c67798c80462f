"""Hierarchical RL (thesis Ch. 4): goal arithmetic so far; the manager/worker learners come next."""
