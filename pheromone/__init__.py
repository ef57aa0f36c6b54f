"""The paper's algorithms, pure: numpy and shapely only; no I/O, no clocks; randomness passed in.

Li, Chen, Geng, Li, Xu, Lin, "A Pheromone-Inspired Monitoring Strategy Using a Swarm of
Underwater Robots", Sensors 19(19):4089, 2019. Equation and algorithm numbers in the
docstrings refer to that paper.
"""

from pheromone.errors import InvalidDelta, InvalidGrid, PheromoneError

__all__ = ["InvalidDelta", "InvalidGrid", "PheromoneError"]
