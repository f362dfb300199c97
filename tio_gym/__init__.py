"""tio-gym: the harness (CLI, collection, evaluation, reports). Importing it registers the envs."""

from envs.registration import register_envs

__version__ = "0.1.0"

register_envs()
