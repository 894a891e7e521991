"""Shortest paths through a MiniWorld scene's free space, the planner every episode shares.

Distances are geodesic: shortest paths through the free space, i.e. the rooms and doorways shrunk
by ``PLAN_RADIUS`` (the agent's 0.4 m radius plus a 0.15 m margin so the expert never grazes a
wall), like a navmesh eroded by the agent radius. Objects are not obstacles for the planner; the
episode generators (``memvln_edge.sim.scenes``) keep the reference path clear of them. Episodes
without geometry (Habitat files) follow their reference path with euclidean distances.
"""

from __future__ import annotations

import functools
import heapq
import math
from collections.abc import Sequence

import numpy as np

from memvln_edge.actions import FORWARD_STEP_M
from memvln_edge.sim.base import Episode, Point, Scene

AGENT_RADIUS = 0.4  # MiniWorld's Agent.radius
PLAN_RADIUS = AGENT_RADIUS + 0.15
_LOS_STEP = 0.05
_EPS = 1e-6


def _free_rects(scene: Scene, radius: float) -> np.ndarray:
    """Rooms and doorway passages shrunk by ``radius``, as an (N, 4) array min_x,max_x,min_z,max_z.

    A doorway passage spans the portal (shrunk by radius) across both rooms, which covers the
    agent's centre anywhere it can stand while passing through.
    """
    rects = [
        (r.min_x + radius, r.max_x - radius, r.min_z + radius, r.max_z - radius)
        for r in scene.rooms
    ]
    for p in scene.portals:
        a, b = scene.rooms[p.room_a], scene.rooms[p.room_b]
        if p.min_x is not None and p.max_x is not None:
            z0, z1 = min(a.min_z, b.min_z), max(a.max_z, b.max_z)
            rects.append((p.min_x + radius, p.max_x - radius, z0 + radius, z1 - radius))
        elif p.min_z is not None and p.max_z is not None:
            x0, x1 = min(a.min_x, b.min_x), max(a.max_x, b.max_x)
            rects.append((x0 + radius, x1 - radius, p.min_z + radius, p.max_z - radius))
    arr = np.array(rects, dtype=float)
    return arr[(arr[:, 0] <= arr[:, 1]) & (arr[:, 2] <= arr[:, 3])]


def _inside(rects: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """For each point (M, 2), whether it lies in any rect (closed, with a tolerance)."""
    x, z = pts[:, 0:1], pts[:, 1:2]
    ok = (
        (x >= rects[:, 0] - _EPS)
        & (x <= rects[:, 1] + _EPS)
        & (z >= rects[:, 2] - _EPS)
        & (z <= rects[:, 3] + _EPS)
    )
    return ok.any(axis=1)


class Planner:
    """Shortest paths to one goal through a union of rectangles (a visibility graph).

    The vertices are the reflex corners of the free space; distances from every vertex to the
    goal are computed once (Dijkstra), so a query is one line-of-sight test per vertex.
    """

    def __init__(self, rects: np.ndarray, goal: Point) -> None:
        self.rects = rects
        self.goal = np.asarray(goal, dtype=float)
        corners = self._reflex_corners()
        self.vertices = (
            np.vstack([self.goal[None, :], corners]) if len(corners) else self.goal[None, :]
        )
        self.dist, self.parent = self._dijkstra()

    def _reflex_corners(self) -> np.ndarray:
        out = []
        d = 1e-3
        # Reflex corners of a union of rectangles are rectangle corners or crossings of one
        # rectangle's vertical edge with another's horizontal edge.
        xs = {float(v) for v in self.rects[:, :2].ravel()}
        zs = {float(v) for v in self.rects[:, 2:].ravel()}
        for cx in xs:
            for cz in zs:
                probe = np.array([[cx + sx * d, cz + sz * d] for sx in (-1, 1) for sz in (-1, 1)])
                # Three free quadrants out of four: a concave corner that paths bend around.
                if _inside(self.rects, probe).sum() == 3:
                    out.append((cx, cz))
        return np.unique(np.round(np.array(out), 9), axis=0) if out else np.zeros((0, 2))

    def visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(2, math.ceil(float(np.linalg.norm(b - a)) / _LOS_STEP) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(_inside(self.rects, a + t * (b - a)).all())

    def _dijkstra(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.vertices)
        dist = np.full(n, np.inf)
        parent = np.full(n, -1)
        dist[0] = 0.0
        heap = [(0.0, 0)]
        done = np.zeros(n, dtype=bool)
        while heap:
            d, i = heapq.heappop(heap)
            if done[i]:
                continue
            done[i] = True
            for j in range(n):
                if done[j]:
                    continue
                if not self.visible(self.vertices[i], self.vertices[j]):
                    continue
                nd = d + float(np.linalg.norm(self.vertices[j] - self.vertices[i]))
                if nd < dist[j]:
                    dist[j], parent[j] = nd, i
                    heapq.heappush(heap, (nd, j))
        return dist, parent

    def snap(self, p: np.ndarray) -> np.ndarray:
        """The nearest free point (the agent can stand slightly outside the rectangles)."""
        if _inside(self.rects, p[None, :])[0]:
            return p
        clamped = np.stack(
            [
                np.clip(p[0], self.rects[:, 0], self.rects[:, 1]),
                np.clip(p[1], self.rects[:, 2], self.rects[:, 3]),
            ],
            axis=1,
        )
        return clamped[np.argmin(np.linalg.norm(clamped - p, axis=1))]

    def path(self, x: float, z: float) -> tuple[list[Point], float]:
        """Shortest path [(x, z), ..., goal] and its length; length inf if the goal is cut off."""
        p = np.array([x, z], dtype=float)
        q = self.snap(p)
        extra = float(np.linalg.norm(q - p))
        best, best_d = -1, math.inf
        for i, v in enumerate(self.vertices):
            d = float(np.linalg.norm(v - q)) + self.dist[i]
            if d < best_d and self.visible(q, v):
                best, best_d = i, d
        pts: list[Point] = [(x, z)]
        if extra > _EPS:
            pts.append((float(q[0]), float(q[1])))
        i = best
        while i >= 0:
            pts.append((float(self.vertices[i][0]), float(self.vertices[i][1])))
            i = int(self.parent[i])
        return pts, best_d + extra


class _PolylinePlanner:
    """For episodes without geometry (Habitat files): follow the reference path, euclidean distance."""

    def __init__(self, reference: Sequence[Point], goal: Point) -> None:
        self.reference = np.asarray(reference, dtype=float).reshape(-1, 2)
        self.goal = np.asarray(goal, dtype=float)

    def path(self, x: float, z: float) -> tuple[list[Point], float]:
        p = np.array([x, z])
        nearest = (
            int(np.argmin(np.linalg.norm(self.reference - p, axis=1))) if len(self.reference) else 0
        )
        rest = [tuple(map(float, r)) for r in self.reference[nearest + 1 :]]
        if not rest or rest[-1] != tuple(map(float, self.goal)):
            rest.append((float(self.goal[0]), float(self.goal[1])))
        return [(x, z), *rest], float(np.linalg.norm(self.goal - p))


@functools.lru_cache(maxsize=64)
def planner_for(episode: Episode) -> Planner | _PolylinePlanner:
    """The cached planner of an episode (geodesic with a scene, euclidean without)."""
    if episode.scene is None:
        return _PolylinePlanner(episode.reference_path, episode.goal)
    return Planner(_free_rects(episode.scene, PLAN_RADIUS), episode.goal)


def shortest_path(episode: Episode, x: float, z: float) -> list[Point]:
    """Waypoints of the shortest path from (x, z) to the episode's goal, both included."""
    return planner_for(episode).path(x, z)[0]


def geodesic_distance(episode: Episode, x: float, z: float) -> float:
    """Shortest-path distance from (x, z) to the goal (euclidean for scene-less episodes)."""
    return planner_for(episode).path(x, z)[1]


def densify(points: Sequence[Point], step: float = FORWARD_STEP_M) -> tuple[Point, ...]:
    """Resample a polyline every ``step`` metres along each segment, keeping every vertex.

    Keeping the corners makes the dense path exactly as long as the polyline (the geodesic).
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    out = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        length = float(np.linalg.norm(b - a))
        if length < _EPS:  # repeated vertices (Habitat paths repeat the start and goal)
            continue
        n = max(1, math.ceil(length / step - 1e-9))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return tuple((round(float(x), 6), round(float(z), 6)) for x, z in out)
