"""Tiny experiment files shared by the CLI and runner tests (TOML text, written to tmp_path)."""

TINY_PPO_RING = """
algorithm = "ppo"
env = "ring-v0"
seeds = 2
[env_options]
warmup_steps = 10
horizon = 40
[config]
total_steps = {total_steps}
num_envs = 2
num_steps = 20
num_epochs = 1
num_minibatches = 2
policy_hidden = [8]
value_hidden = [8]
"""
"""PPO on a 40-step ring-v0, 2 seeds, 40 env steps per iteration: format ``total_steps``."""
