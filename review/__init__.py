"""MCAP log review after field trials (``swarm-review``)."""
