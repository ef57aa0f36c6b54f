"""The VISIT state's motion (Section 5.1): head for the nearest node, one 8-connected step
at a time. Shared by the batch simulator's kernel and the robot agent's FSM."""

from __future__ import annotations

from pheromone._jit import kernel


@kernel
def nearest_node(i, j, nodes):
    """Index of the node (rows of ``nodes``, cells) nearest (i, j) in Euclidean distance;
    ties go to the lower index."""
    best, best_d2 = 0, -1
    for k in range(nodes.shape[0]):
        d2 = (nodes[k, 0] - i) ** 2 + (nodes[k, 1] - j) ** 2
        if best_d2 < 0 or d2 < best_d2:
            best, best_d2 = k, d2
    return best


@kernel
def step_toward(i, j, ti, tj, accessible):
    """One 8-connected step from (i, j) toward (ti, tj): (sign dx, sign dy). Where that cell
    is outside the AOI (a concave AOI), the accessible neighbour nearest the target instead,
    or staying put if none is nearer."""
    ni = i + (1 if ti > i else (-1 if ti < i else 0))
    nj = j + (1 if tj > j else (-1 if tj < j else 0))
    if accessible[ni, nj]:
        return ni, nj
    best_i, best_j, best_d2 = i, j, (ti - i) ** 2 + (tj - j) ** 2
    for da in range(-1, 2):
        for db in range(-1, 2):
            a, b = i + da, j + db
            if accessible[a, b]:
                d2 = (ti - a) ** 2 + (tj - b) ** 2
                if d2 < best_d2:
                    best_i, best_j, best_d2 = a, b, d2
    return best_i, best_j
