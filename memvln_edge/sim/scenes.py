"""Procedural MiniWorld episodes: the scene families and their generators.

An episode is a pure function of (family, seed): generation uses only ``numpy.random`` seeded from
the pair, never the renderer, so episodes can be listed, hashed and compared without a GL context.
Its reference path and geodesic distance come from the shared planner (``memvln_edge.sim.planner``).

Families (``list_families()``):

- ``hallway``: a 2.5 m wide corridor, straight or with one left/right turn, one box at its end.
- ``rooms``: one 6-9 m room with two or three coloured boxes/balls; the instruction names one.
- ``maze``: a 3x3 maze of 3 m cells with 2 m doorways and one box in the farthest cell.

``DEFAULT_FAMILY`` is ``rooms``: it is the only family where the instruction decides the goal (the
other objects are distractors), which is what a vision-and-language policy must be tested on.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from memvln_edge.errors import MemVLNError
from memvln_edge.sim.base import Episode, Point, Portal, Pose, Rect, Scene, SceneObject
from memvln_edge.sim.planner import AGENT_RADIUS, PLAN_RADIUS, densify, planner_for

# 1.0 m: MiniWorld scenes are 6-12 m across, about a third of a Matterport house, so VLN-CE's 3 m
# would count most of a room as success. 1 m is four forward steps and still excludes the
# distractors, which the generator keeps at least 2 m from the goal.
MINIWORLD_SUCCESS_DISTANCE = 1.0
# Collision radii of MiniWorld's Box(size=0.8) and Ball(size=0.6), measured from the entities.
OBJECT_RADIUS = {"box": 0.5657, "ball": 0.4252}
OBJECT_SIZE = {"box": 0.8, "ball": 0.6}
COLORS = ("red", "green", "blue", "yellow", "purple")
# Where the agent stands to "reach" an object: clear of it by 0.15 m.
GOAL_CLEARANCE = AGENT_RADIUS + 0.15


@dataclass(frozen=True)
class _Draft:
    """What a family generator decides; ``make_episode`` derives the paths and distances."""

    instruction: str
    start: Pose
    goal: Point
    scene: Scene


def _rng(family: str, seed: int) -> np.random.Generator:
    # crc32, not hash(): str hashes change between Python processes.
    return np.random.default_rng([zlib.crc32(family.encode()), int(seed)])


def _object(kind: str, color: str, x: float, z: float, yaw: float = 0.0) -> SceneObject:
    return SceneObject(
        kind, color, round(x, 6), round(z, 6), OBJECT_RADIUS[kind], OBJECT_SIZE[kind], yaw
    )


def _hallway(rng: np.random.Generator) -> _Draft:
    w = 2.5
    length = float(rng.uniform(8.0, 12.0))
    turn = str(rng.choice(["straight", "left", "right"]))
    color = str(rng.choice(COLORS))
    main = Rect(0.0, length, -w / 2, w / 2)
    start = Pose(
        float(rng.uniform(0.8, 1.6)), float(rng.uniform(-0.4, 0.4)), float(rng.uniform(-45, 45))
    )
    if turn == "straight":
        box = _object("box", color, length - 0.8, float(rng.uniform(-0.4, 0.4)))
        goal = (box.x - box.radius - GOAL_CLEARANCE, box.z)
        scene = Scene(rooms=(main,), objects=(box,), target=0)
        text = f"go down the hallway and stop at the {color} box"
    else:
        arm = float(rng.uniform(4.0, 7.0))
        # Facing +x, a left turn faces -z (MiniWorld's yaw convention), so the left arm is at -z.
        sign = -1.0 if turn == "left" else 1.0
        z_near, z_far = sign * w / 2, sign * (w / 2 + arm)
        side = Rect(length - w, length, min(z_near, z_far), max(z_near, z_far))
        box = _object("box", color, length - w / 2, z_far - sign * 0.8)
        goal = (box.x, box.z - sign * (box.radius + GOAL_CLEARANCE))
        portal = Portal(0, 1, min_x=length - w, max_x=length)
        scene = Scene(rooms=(main, side), portals=(portal,), objects=(box,), target=0)
        text = f"go down the hallway, turn {turn} at the end and stop at the {color} box"
    return _Draft(text, start, (round(goal[0], 6), round(goal[1], 6)), scene)


_ROOM_TEMPLATES = (
    "walk to the {color} {kind} and stop",
    "go to the {color} {kind} and stop in front of it",
    "find the {color} {kind} and wait next to it",
)


def _seg_point_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - p))


def _rooms_goal(
    room: Rect, start: np.ndarray, pos: np.ndarray, kinds: Sequence[str], target: int
) -> np.ndarray | None:
    """The goal for reaching object ``target`` from ``start``, or None if the layout is invalid.

    Valid: the goal is on the planner's free space, 2.5 m from the start, the start is 1.5 m from
    every object, and the distractors stay off the straight path and 2 m from the goal (so
    reaching one of them is a failure). Uses no randomness.
    """
    away = start - pos[target]
    if np.linalg.norm(away) < 1e-6:
        return None
    goal = pos[target] + away / np.linalg.norm(away) * (
        OBJECT_RADIUS[str(kinds[target])] + GOAL_CLEARANCE
    )
    if not (
        room.min_x + PLAN_RADIUS <= goal[0] <= room.max_x - PLAN_RADIUS
        and room.min_z + PLAN_RADIUS <= goal[1] <= room.max_z - PLAN_RADIUS
    ):
        return None
    if np.linalg.norm(goal - start) < 2.5 or np.linalg.norm(pos - start, axis=1).min() < 1.5:
        return None
    others = [i for i in range(len(pos)) if i != target]
    if any(
        _seg_point_distance(start, goal, pos[i]) < OBJECT_RADIUS[str(kinds[i])] + PLAN_RADIUS
        for i in others
    ):
        return None
    if any(np.linalg.norm(pos[i] - goal) < 2.0 for i in others):
        return None
    return goal


def _rooms(rng: np.random.Generator) -> _Draft:
    width, depth = float(rng.uniform(6.0, 9.0)), float(rng.uniform(6.0, 9.0))
    room = Rect(0.0, width, 0.0, depth)
    for _ in range(1000):
        n = int(rng.integers(2, 4))
        colors = rng.choice(COLORS, size=n, replace=False)
        kinds = rng.choice(["box", "ball"], size=n)
        pos = rng.uniform([1.0, 1.0], [width - 1.0, depth - 1.0], size=(n, 2))
        if n > 1 and min(np.linalg.norm(pos[i] - pos[j]) for i in range(n) for j in range(i)) < 2.5:
            continue
        start = rng.uniform([0.8, 0.8], [width - 0.8, depth - 0.8])
        target = int(rng.integers(n))
        goal = _rooms_goal(room, start, pos, [str(k) for k in kinds], target)
        if goal is None:
            continue
        objects = tuple(
            _object(
                str(kinds[i]),
                str(colors[i]),
                float(pos[i][0]),
                float(pos[i][1]),
                float(rng.uniform(0, 360)),
            )
            for i in range(n)
        )
        text = str(rng.choice(_ROOM_TEMPLATES)).format(color=colors[target], kind=kinds[target])
        start_pose = Pose(
            round(float(start[0]), 6), round(float(start[1]), 6), float(rng.uniform(-180, 180))
        )
        scene = Scene(
            rooms=(room,),
            objects=objects,
            target=target,
            wall_tex="white",
            floor_tex="floor_tiles_bw",
        )
        return _Draft(text, start_pose, (round(float(goal[0]), 6), round(float(goal[1]), 6)), scene)
    raise RuntimeError("rooms generator found no valid layout in 1000 tries")  # a bug, not input


def _maze(rng: np.random.Generator) -> _Draft:
    rows = cols = 3
    cell, door = 3.0, 2.0
    rooms = tuple(
        Rect(i * cell, (i + 1) * cell, j * cell, (j + 1) * cell)
        for j in range(rows)
        for i in range(cols)
    )
    links: dict[int, list[int]] = {k: [] for k in range(rows * cols)}
    portals: list[Portal] = []
    stack, seen = [0], {0}
    while stack:  # iterative recursive-backtracking maze
        k = stack[-1]
        i, j = k % cols, k // cols
        nbrs = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        nbrs = [
            (a, b) for a, b in nbrs if 0 <= a < cols and 0 <= b < rows and b * cols + a not in seen
        ]
        if not nbrs:
            stack.pop()
            continue
        a, b = nbrs[int(rng.integers(len(nbrs)))]
        n = b * cols + a
        seen.add(n)
        stack.append(n)
        links[k].append(n)
        links[n].append(k)
        mid_x, mid_z = (
            (max(i, a) * cell, (j + 0.5) * cell) if a != i else ((i + 0.5) * cell, max(j, b) * cell)
        )
        if a != i:
            portals.append(Portal(k, n, min_z=mid_z - door / 2, max_z=mid_z + door / 2))
        else:
            portals.append(Portal(k, n, min_x=mid_x - door / 2, max_x=mid_x + door / 2))
    start_cell = int(rng.integers(rows * cols))
    # Breadth-first depths; the goal is the farthest cell, entered from its parent.
    depth, parent, order = {start_cell: 0}, {start_cell: -1}, [start_cell]
    for k in order:
        for n in links[k]:
            if n not in depth:
                depth[n], parent[n] = depth[k] + 1, k
                order.append(n)
    goal_cell = max(order, key=lambda k: (depth[k], k))
    gc = np.array([(goal_cell % cols + 0.5) * cell, (goal_cell // cols + 0.5) * cell])
    pc = np.array(
        [(parent[goal_cell] % cols + 0.5) * cell, (parent[goal_cell] // cols + 0.5) * cell]
    )
    entry = (pc - gc) / np.linalg.norm(pc - gc)
    color = str(rng.choice(COLORS))
    box_xz = gc - 0.3 * entry
    box = _object("box", color, float(box_xz[0]), float(box_xz[1]))
    goal = box_xz + entry * (box.radius + GOAL_CLEARANCE)
    sc = np.array([(start_cell % cols + 0.5) * cell, (start_cell // cols + 0.5) * cell])
    sxz = sc + rng.uniform(-0.5, 0.5, size=2)
    start = Pose(
        round(float(sxz[0]), 6),
        round(float(sxz[1]), 6),
        float(rng.choice(np.arange(-180, 180, 15))),
    )
    scene = Scene(rooms=rooms, portals=tuple(portals), objects=(box,), target=0)
    text = f"find your way through the maze and stop at the {color} box"
    return _Draft(text, start, (round(float(goal[0]), 6), round(float(goal[1]), 6)), scene)


@dataclass(frozen=True)
class Family:
    """A registered episode family: its generator and a one-line description."""

    name: str
    description: str
    generate: Callable[[np.random.Generator], _Draft]


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("hallway", "a corridor, straight or with one turn, with a box at its end", _hallway),
        Family(
            "rooms",
            "one room with two or three coloured objects; the instruction names one",
            _rooms,
        ),
        Family("maze", "a 3x3 maze of 3 m cells with a box in the farthest cell", _maze),
    )
}
DEFAULT_FAMILY = "rooms"


def list_families() -> list[str]:
    """Names of the registered MiniWorld episode families."""
    return list(FAMILIES)


def _family(name: str) -> Family:
    if name not in FAMILIES:
        raise MemVLNError(
            f"unknown MiniWorld family {name!r}; expected one of {', '.join(FAMILIES)}"
        )
    return FAMILIES[name]


def make_episode(family: str, seed: int) -> Episode:
    """The episode of ``family`` for ``seed``; the same pair always gives the same episode."""
    draft = _family(family).generate(_rng(family, seed))
    probe = Episode(
        f"{family}-{seed}",
        family,
        int(seed),
        draft.instruction,
        draft.start,
        draft.goal,
        (),
        0.0,
        0.0,
        draft.scene,
    )
    path, length = planner_for(probe).path(draft.start.x, draft.start.z)
    if not math.isfinite(length):
        raise RuntimeError(f"{family} seed {seed}: goal unreachable from start")  # generator bug
    return Episode(
        episode_id=f"{family}-{seed}",
        family=family,
        seed=int(seed),
        instruction=draft.instruction,
        start=draft.start,
        goal=draft.goal,
        reference_path=densify(path),
        success_distance=MINIWORLD_SUCCESS_DISTANCE,
        geodesic_distance=round(length, 6),
        scene=draft.scene,
    )


def make_episodes(family: str, seeds: range | Sequence[int]) -> list[Episode]:
    """One episode per seed; raises MemVLNError for an unknown family."""
    _family(family)
    return [make_episode(family, s) for s in seeds]


def retarget(episode: Episode, target: int) -> Episode | None:
    """The same rooms scene and start pose with object ``target`` as the goal, or None.

    A counterfactual twin for training: same pixels at the start, another instruction, another
    goal, so a policy that ignores the instruction cannot fit both. None when that object's goal
    breaks the rooms family's layout rules (``_rooms_goal``). The instruction template is drawn
    from a generator seeded by (seed, target), so twins are deterministic too.
    """
    scene = episode.scene
    if episode.family != "rooms" or scene is None or not 0 <= target < len(scene.objects):
        raise MemVLNError(
            f"retarget: {episode.episode_id} target {target}; expected a rooms episode and an "
            f"object index below {0 if scene is None else len(scene.objects)}"
        )
    if target == scene.target:
        return episode
    pos = np.array([[o.x, o.z] for o in scene.objects])
    kinds = [o.kind for o in scene.objects]
    start = np.array([episode.start.x, episode.start.z])
    goal = _rooms_goal(scene.rooms[0], start, pos, kinds, target)
    if goal is None:
        return None
    rng = np.random.default_rng([zlib.crc32(b"rooms-retarget"), int(episode.seed), int(target)])
    obj = scene.objects[target]
    text = str(rng.choice(_ROOM_TEMPLATES)).format(color=obj.color, kind=obj.kind)
    twin = Scene(
        rooms=scene.rooms,
        portals=scene.portals,
        objects=scene.objects,
        target=target,
        wall_tex=scene.wall_tex,
        floor_tex=scene.floor_tex,
    )
    goal_pt = (round(float(goal[0]), 6), round(float(goal[1]), 6))
    probe = Episode(
        episode.episode_id, "rooms", episode.seed, text, episode.start, goal_pt, (), 0.0, 0.0, twin
    )
    path, length = planner_for(probe).path(episode.start.x, episode.start.z)
    if not math.isfinite(length):
        return None
    return Episode(
        episode_id=f"{episode.episode_id}-t{target}",
        family="rooms",
        seed=episode.seed,
        instruction=text,
        start=episode.start,
        goal=goal_pt,
        reference_path=densify(path),
        success_distance=episode.success_distance,
        geodesic_distance=round(length, 6),
        scene=twin,
    )
