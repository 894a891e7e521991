"""MiniWorld episodes, env physics, the expert, and the Habitat episode reader."""

from __future__ import annotations

import gzip
import importlib.util
import json
import math
import random

import numpy as np
import pytest

from memvln_edge.actions import LowLevel, to_low_level
from memvln_edge.errors import MemVLNError
from memvln_edge.metrics import aggregate, run_episode
from memvln_edge.sim import (
    DEFAULT_FAMILY,
    compress_low_level,
    expert_act_fn,
    expert_action,
    expert_mid_level_action,
    geodesic_distance,
    list_families,
    load_vlnce_episodes,
    make_env,
    make_episodes,
    parse_env_spec,
)
from memvln_edge.sim.habitat_env import HabitatNavEnv

SEEDS = range(10)
HAS_HABITAT = importlib.util.find_spec("habitat_sim") is not None


@pytest.fixture(scope="module")
def env():
    # One GL context for the whole module; 48 px keeps the expert runs fast.
    e, _ = make_env("miniworld", resolution=48)
    with e:
        yield e


# ---------------------------------------------------------------- episodes and specs


@pytest.mark.parametrize("family", list_families())
def test_episodes_reproducible_from_seed(family):
    a, b = make_episodes(family, SEEDS), make_episodes(family, list(SEEDS))
    assert a == b
    assert len({(e.start, e.goal, e.instruction, e.scene) for e in a}) == len(a)  # seeds differ
    for e in a:
        assert e.family == family and e.episode_id == f"{family}-{e.seed}"
        ref = np.asarray(e.reference_path)
        assert ref[0] == pytest.approx(e.start.position, abs=1e-5)
        assert ref[-1] == pytest.approx(e.goal, abs=1e-5)
        assert np.linalg.norm(np.diff(ref, axis=0), axis=1).max() <= 0.25 + 1e-6
        # Shortest path: no shorter than the straight line, and the dense path has the same length.
        assert e.geodesic_distance >= math.dist(e.start.position, e.goal) - 1e-6
        assert np.linalg.norm(np.diff(ref, axis=0), axis=1).sum() == pytest.approx(
            e.geodesic_distance, abs=1e-4
        )
        assert e.geodesic_distance > 2 * e.success_distance  # never solved by standing still


def test_geodesic_bends_around_the_hallway_corner():
    eps = make_episodes("hallway", range(30))
    turned = [e for e in eps if "turn" in e.instruction]
    straight = [e for e in eps if "turn" not in e.instruction]
    assert turned and straight
    for e in turned:
        assert e.geodesic_distance > math.dist(e.start.position, e.goal) + 0.5
    for e in straight:
        assert e.geodesic_distance == pytest.approx(math.dist(e.start.position, e.goal), abs=1e-5)


def test_rooms_instruction_names_the_target():
    for e in make_episodes("rooms", SEEDS):
        target = e.scene.objects[e.scene.target]
        assert f"{target.color} {target.kind}" in e.instruction
        others = [o for o in e.scene.objects if o is not target]
        assert 1 <= len(others) <= 2
        assert all(math.dist((o.x, o.z), e.goal) >= 2.0 for o in others)
        # Standing at the goal is success and does not collide with the target.
        assert e.success_distance > 0
        assert math.dist((target.x, target.z), e.goal) > target.radius + 0.4


def test_rooms_twins_change_only_the_target(env):
    """retarget: the same scene and start with another object as the goal, valid by the rooms
    family's own layout rules, deterministic, and solvable by the expert."""
    from memvln_edge.sim.scenes import retarget

    twins = []
    for e in make_episodes("rooms", range(1000, 1030)):
        assert retarget(e, e.scene.target) is e
        for t in range(len(e.scene.objects)):
            if t == e.scene.target or (twin := retarget(e, t)) is None:
                continue
            assert twin == retarget(e, t)  # deterministic
            assert twin.start == e.start and twin.scene.objects == e.scene.objects
            assert twin.scene.target == t and twin.goal != e.goal
            obj = twin.scene.objects[t]
            assert f"{obj.color} {obj.kind}" in twin.instruction
            others = [o for i, o in enumerate(twin.scene.objects) if i != t]
            assert all(math.dist((o.x, o.z), twin.goal) >= 2.0 for o in others)
            assert math.isclose(geodesic_distance(twin, twin.start.x, twin.start.z), 0.0) is False
            twins.append(twin)
    assert len(twins) >= 5
    results = [run_episode(env, tw, expert_act_fn(env)).metrics for tw in twins[:5]]
    assert aggregate(results)["sr"] == 1.0
    with pytest.raises(MemVLNError, match="expected a rooms episode"):
        retarget(make_episodes("hallway", [0])[0], 0)


def test_env_specs_and_unknown_family():
    assert parse_env_spec("miniworld").family == DEFAULT_FAMILY == "rooms"
    assert parse_env_spec("miniworld:maze").family == "maze"
    with pytest.raises(MemVLNError, match="unknown MiniWorld family 'nope'.*hallway, rooms, maze"):
        make_episodes("nope", SEEDS)
    with pytest.raises(MemVLNError, match="unknown miniworld family 'nope'.*hallway"):
        parse_env_spec("miniworld:nope")
    with pytest.raises(MemVLNError, match="unknown env 'habitat2'.*miniworld"):
        parse_env_spec("habitat2")


# ---------------------------------------------------------------- env physics and frames


def test_frames_and_exact_vlnce_steps(env):
    ep = make_episodes("rooms", [3])[0]
    frame = env.reset(ep)
    assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
    p0 = env.pose
    assert (p0.x, p0.z, p0.yaw_deg) == pytest.approx((ep.start.x, ep.start.z, ep.start.yaw_deg))
    # Start is >= 0.8 m from walls and 1.5 m from objects: one step forward is never blocked.
    r = env.step(LowLevel.FORWARD)
    assert math.dist(r.pose.position, p0.position) == pytest.approx(0.25, abs=1e-9)
    assert (r.pose.x - p0.x, r.pose.z - p0.z) == pytest.approx(
        tuple(0.25 * h for h in p0.heading), abs=1e-9
    )
    assert r.pose.yaw_deg == pytest.approx(p0.yaw_deg, abs=1e-9) and not r.done
    left = env.step(LowLevel.LEFT)
    assert left.pose.yaw_deg - r.pose.yaw_deg == pytest.approx(15.0, abs=1e-9)
    assert left.pose.position == r.pose.position
    assert not np.array_equal(left.frame, r.frame)  # the view changed
    right = env.step(LowLevel.RIGHT)
    assert right.pose.yaw_deg == pytest.approx(r.pose.yaw_deg, abs=1e-9)
    stop = env.step(LowLevel.STOP)
    assert stop.done and stop.pose == right.pose
    with pytest.raises(MemVLNError, match="over"):
        env.step(LowLevel.FORWARD)
    # Reset reproduces the start exactly and renders the same first frame.
    assert np.array_equal(env.reset(ep), frame)


def test_walls_block_forward(env):
    ep = make_episodes("hallway", [1])[0]  # straight corridor along +x, 2.5 m wide
    env.reset(ep)
    for _ in range(round((90 - ep.start.yaw_deg) / 15)):  # face the side wall (-z)
        env.step(LowLevel.LEFT)
    zs = [env.step(LowLevel.FORWARD).pose.z for _ in range(12)]
    assert min(zs) > -1.25 + 0.4 - 1e-6  # stopped by the wall at z = -1.25 (agent radius 0.4)
    assert geodesic_distance(ep, *env.pose.position) == pytest.approx(env.distance_to_goal())


def test_resolution_is_validated():
    with pytest.raises(MemVLNError, match="resolution"):
        make_env("miniworld", resolution=0)


# ---------------------------------------------------------------- expert and random policy


@pytest.mark.parametrize("family", list_families())
def test_expert_solves_every_family(env, family):
    results = [
        run_episode(env, ep, expert_act_fn(env)).metrics for ep in make_episodes(family, SEEDS)
    ]
    mean = aggregate(results)
    assert mean["sr"] >= 0.9, mean
    assert mean["spl"] >= 0.9 and mean["ndtw"] >= 0.8, mean


def test_random_policy_fails(env):
    results = []
    for family in ("hallway", "rooms"):
        for ep in make_episodes(family, SEEDS):
            rng = random.Random(ep.seed)

            def act(_frame, rng=rng):
                return [rng.choices(list(LowLevel), weights=[0.02, 0.49, 0.245, 0.245])[0]]

            results.append(run_episode(env, ep, act, max_steps=200).metrics)
    assert aggregate(results)["sr"] < 0.2


def test_mid_level_labels_reach_the_goal(env):
    # A trainer labels states with expert_mid_level_action; executing the labels must succeed.
    for family in list_families():
        for ep in make_episodes(family, range(3)):
            labels: list[int] = []

            def act(_frame, labels=labels):
                labels.append(expert_mid_level_action(env))
                return to_low_level(labels[-1])

            run = run_episode(env, ep, act)
            assert run.metrics["sr"] == 1.0, (ep.episode_id, run.metrics)
            assert labels[-1] == 0 and all(0 <= a <= 9 for a in labels)
            assert any(a in (2, 3) for a in labels)  # long straights compress to 50/75 cm
            assert len(labels) < run.metrics["steps"]


def test_expert_rule_at_the_start():
    ep = make_episodes("rooms", [0])[0]
    s = ep.start
    nxt = ep.reference_path[1]
    error = (math.degrees(math.atan2(-(nxt[1] - s.z), nxt[0] - s.x)) - s.yaw_deg + 180) % 360 - 180
    expected = (
        LowLevel.LEFT if error > 7.5 else LowLevel.RIGHT if error < -7.5 else LowLevel.FORWARD
    )
    assert expert_action(s, ep) is expected
    goal_pose = type(s)(ep.goal[0], ep.goal[1], 0.0)
    assert expert_action(goal_pose, ep) is LowLevel.STOP


def test_compress_low_level():
    F, L, R, S = LowLevel.FORWARD, LowLevel.LEFT, LowLevel.RIGHT, LowLevel.STOP
    assert compress_low_level([F, F, F, F, L, S, F]) == [3, 1, 4, 0]
    assert compress_low_level([R, R, L, L, L, L]) == [8, 6, 4]


# ---------------------------------------------------------------- Habitat


def _write_gz(path, obj):
    with gzip.open(path, "wt", encoding="utf-8") as f:
        json.dump(obj, f)


def test_habitat_episode_reader(tmp_path):
    s = math.sin(math.radians(45))
    episodes = {
        "episodes": [
            {
                "episode_id": 7,
                "trajectory_id": 3,
                "scene_id": "mp3d/abc/abc.glb",
                "start_position": [1.0, 0.2, 2.0],
                "start_rotation": [0.0, 0.0, 0.0, 1.0],  # identity: habitat faces -z
                "goals": [{"position": [4.0, 0.2, -2.0], "radius": 3.0}],
                "reference_path": [[1.0, 0.2, 2.0], [1.0, 0.2, -2.0], [4.0, 0.2, -2.0]],
                "instruction": {"instruction_text": "Walk past the sofa and stop."},
                "info": {"geodesic_distance": 7.0},
            },
            {
                "episode_id": "8",
                "scene_id": "mp3d/abc/abc.glb",
                "start_position": [0.0, 0.0, 0.0],
                "start_rotation": [0.0, s, 0.0, s],  # +90 deg about y: faces -x
                "goals": [{"position": [0.0, 0.0, 1.0], "radius": 3.0}],
                "instruction": {"instruction_text": "Turn around."},
            },
        ]
    }
    gt = {
        "7": {
            "locations": [[1.0, 0.2, 2.0], [1.0, 0.2, 1.75], [4.0, 0.2, -2.0]],
            "actions": [1, 1, 0],
        }
    }
    ep_path, gt_path = tmp_path / "val_seen.json.gz", tmp_path / "val_seen_gt.json.gz"
    _write_gz(ep_path, episodes)
    _write_gz(gt_path, gt)

    a, b = load_vlnce_episodes(ep_path, gt_path)
    assert a.episode_id == "7" and a.seed == 7 and a.scene_id == "mp3d/abc/abc.glb"
    assert a.start.position == (1.0, 2.0) and a.goal == (4.0, -2.0) and a.heights == (0.2, 0.2)
    assert a.start.yaw_deg == pytest.approx(90.0)  # Pose yaw 90 faces -z
    assert a.start.heading == pytest.approx((0.0, -1.0), abs=1e-12)
    assert a.instruction == "Walk past the sofa and stop."
    assert a.success_distance == 3.0 and a.geodesic_distance == 7.0
    assert a.reference_path == ((1.0, 2.0), (1.0, 1.75), (4.0, -2.0))  # the gt locations
    assert abs(b.start.yaw_deg) == pytest.approx(180.0)  # faces -x
    assert b.reference_path[0] == (0.0, 0.0) and b.reference_path[-1] == (0.0, 1.0)
    assert b.geodesic_distance == pytest.approx(1.0)

    # Without a gt file the sparse path is resampled every 0.25 m: 4 + 3 m -> 29 points.
    a2 = load_vlnce_episodes(ep_path)[0]
    assert len(a2.reference_path) == 29 and a2.reference_path[16] == (1.0, -2.0)


def test_habitat_reader_errors(tmp_path):
    with pytest.raises(MemVLNError, match="file not found"):
        load_vlnce_episodes(tmp_path / "missing.json.gz")
    bad = tmp_path / "bad.json.gz"
    _write_gz(bad, {"episodes": [{"episode_id": 1, "scene_id": "x"}]})
    with pytest.raises(MemVLNError, match="episode 1.*lacks start_position"):
        load_vlnce_episodes(bad)
    _write_gz(bad, {"nope": []})
    with pytest.raises(MemVLNError, match="episodes"):
        load_vlnce_episodes(bad)


@pytest.mark.skipif(HAS_HABITAT, reason="habitat-sim is installed")
def test_habitat_env_reports_missing_habitat():
    with pytest.raises(MemVLNError, match="habitat-sim is not installed"):
        HabitatNavEnv()


@pytest.mark.skipif(not HAS_HABITAT, reason="habitat-sim is not installed")
def test_habitat_env_constructs():
    env = HabitatNavEnv()
    with pytest.raises(MemVLNError, match="call reset"):
        env.step(LowLevel.FORWARD)


def test_sim_source_executes_velocity_records_as_low_level_steps(env):
    """A robot profile (executor mode velocity) driving the simulator: the sim still takes the
    action's VLN-CE steps, and only a STOP action ends the episode."""
    from memvln_edge.sources.sim import SimSource

    episode = make_episodes("hallway", [0])[0]
    src = SimSource(env, episode)
    src.open()
    src.read()
    src.apply({"action_id": 3, "velocity": {"linear": 0.25, "angular": 0.0, "duration_s": 3.0}})
    assert src._steps == len(to_low_level(3)) and not src._done
    src.apply({"action_id": 0, "velocity": {"linear": 0.0, "angular": 0.0, "duration_s": 0.0}})
    assert src._done and src._stop_called
