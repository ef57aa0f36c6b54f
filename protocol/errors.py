"""The protocol's root error, in a module of its own: commands that only catch it (the batch
simulator's ``swarm-sim run`` and ``sweep``) need not import pydantic, shapely and pyproj
with :mod:`protocol.config`, which raises it."""

from __future__ import annotations


class ConfigError(ValueError):
    """A config that cannot be used; the message names the field and the value."""
