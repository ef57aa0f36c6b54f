"""TEMPORARY stand-in until branch `water` lands: octile Dijkstra distance over water."""

from __future__ import annotations

import heapq
import math

import numpy as np


def water_distance(accessible: np.ndarray, sources: np.ndarray) -> np.ndarray:
    m, n = accessible.shape
    dist = np.full((m, n), np.inf)
    heap = []
    for s in sources:
        i, j = int(s[0]), int(s[1])
        dist[i, j] = 0.0
        heap.append((0.0, i, j))
    heapq.heapify(heap)
    r2 = math.sqrt(2)
    while heap:
        d, i, j = heapq.heappop(heap)
        if d > dist[i, j]:
            continue
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if di == 0 and dj == 0:
                    continue
                a, b = i + di, j + dj
                if 0 <= a < m and 0 <= b < n and accessible[a, b]:
                    nd = d + (r2 if di and dj else 1.0)
                    if nd < dist[a, b]:
                        dist[a, b] = nd
                        heapq.heappush(heap, (nd, a, b))
    return dist
