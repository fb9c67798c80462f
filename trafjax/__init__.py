"""trafjax: JAX end-to-end accelerated mixed-autonomy traffic simulation and learning."""

from trafjax.envs.gym import register_gymnasium_envs

__version__ = "0.1.0"

register_gymnasium_envs()
