"""The vehicle process: a thin shell around the paper's FSM and the pheromone core."""
