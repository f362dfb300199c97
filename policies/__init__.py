"""Policies: the cascaded flight controller and mixer, trajectory generators, exploration policies, SB3 glue."""
