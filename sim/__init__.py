"""Batch simulator and sweeps, multiprocess mission runner, MAVLink vehicle simulator."""
