"""tio-gym: the harness (CLI, collection, evaluation, reports). Importing it registers the envs."""

__version__ = "0.1.0"
