"""Tiny experiment files shared by the CLI and runner tests (TOML text, written to tmp_path)."""

TINY_RING = """
env = "ring-v0"
seeds = 2
[env_options]
warmup_steps = 10
horizon = 40
"""
"""The 40-step ring-v0 with 2 seeds that the tiny ring experiments below train on."""

TINY_PPO_RING = 'algorithm = "ppo"' + TINY_RING + """[config]
total_steps = {total_steps}
num_envs = 2
num_steps = 20
num_epochs = 1
num_minibatches = 2
policy_hidden = [8]
value_hidden = [8]
"""
"""PPO on a 40-step ring-v0, 2 seeds, 40 env steps per iteration: format ``total_steps``."""

TINY_CHER = """
algorithm = "hierarchy"
env = "{env}"
seeds = {seeds}
[env_options]
warmup_steps = 20
horizon = 60
{env_options}
[config]
variant = "cher"
total_steps = 240
steps_per_iter = 40
random_steps = 80
batch_size = 8
buffer_size = 400
actor_hidden = [8]
critic_hidden = [8]
"""
"""CHER with (8,) networks, 240 env steps: format ``env``, ``seeds`` and extra ``env_options``
lines."""

TINY_TRPO_RING = 'algorithm = "trpo"' + TINY_RING + """[config]
total_steps = 80
num_envs = 2
num_steps = 20
policy_hidden = [8]
"""
