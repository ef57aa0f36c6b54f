"""The vehicle process: a thin shell around the paper's FSM and the pheromone core."""

from runtime.lean import keep_openssl_out

keep_openssl_out()
