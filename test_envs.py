"""Tests for envs.py: the experts succeed, doing nothing fails, the success rules reject near misses,
episodes are reproducible bit for bit, and bad input is handled.

    MUJOCO_GL=egl python -m pytest -q test_envs.py        # ~15 s on 2 cores

Near misses are built by putting objects where they would be after a near miss (`set_object_pose`),
so each test checks exactly one clause of a success rule.
"""
import numpy as np
import pytest

import envs

TASK_NAMES = ["lh_aloha", "lh_square", "square"]


@pytest.fixture(scope="module")
def env_of():
    made = {}

    def get(task):
        if task not in made:
            made[task] = envs.make(task)
        return made[task]
    yield get
    for e in made.values():
        e.close()


def hold_home(env, steps, grip=1.0):
    """Keep every hand at its home pose with the gripper `grip`; returns the last step's output."""
    a = np.concatenate([np.r_[p, grip] for p in env.home])
    for _ in range(steps):
        out = env.step(a)
    return out


def release_index(plan, arm=0):
    """The control step at which `arm`'s plan opens the gripper for the last time."""
    g = plan[:, 4 * arm + 3]
    return int(np.flatnonzero((g[1:] == 1.0) & (g[:-1] == 0.0))[-1] + 1)


# ----------------------------------------------------------------------------------------------
# experts and baselines

@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_succeeds(env_of, task):
    env = env_of(task)
    for seed in range(3):
        ok, arrays = envs.run_expert(env, seed)
        T = len(arrays["action"])
        assert ok, f"{task} expert failed on seed {seed}"
        assert T < env.max_steps
        assert arrays["image"].shape == (T, env.image_size, env.image_size, 3)
        assert arrays["image"].dtype == np.uint8
        assert arrays["proprio"].shape == (T, env.proprio_dim) and arrays["proprio"].dtype == np.float32
        assert arrays["action"].shape == (T, env.action_dim)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_doing_nothing_fails(env_of, task):
    env = env_of(task)
    env.reset(seed=0)
    _, reward, terminated, truncated, info = hold_home(env, env.max_steps)
    assert not info["success"] and reward == 0.0 and not terminated
    assert truncated and info["t"] == env.max_steps


# ----------------------------------------------------------------------------------------------
# lh_aloha: near misses

def test_lh_aloha_cube_at_start_but_never_carried_to_centre(env_of):
    env = env_of("lh_aloha")
    env.reset(seed=3)
    # the cube rests at its start, the gripper is open and away: everything but the visit to the centre
    *_, info = hold_home(env, 5)
    assert not info["success"]
    # the same, once the cube has been at the meeting point: now it counts
    env.set_object_pose("cube", np.r_[env.MEET[:2], envs.CUBE_HALF])
    hold_home(env, 1)
    env.set_object_pose("cube", env.cube_start)
    *_, info = hold_home(env, 2)
    assert info["success"]


def test_lh_aloha_cube_placed_but_still_held(env_of):
    env = env_of("lh_aloha")
    seed = 1
    env.reset(seed=seed)
    plan = env.expert(np.random.default_rng([seed, 1]))
    k = release_index(plan)
    for a in plan[:k]:                                   # the cube is back at its start, still grasped
        env.step(a)
    assert not env.success
    closed = plan[k].copy()
    closed[3] = 0.0
    for _ in range(5):                                   # keep holding it there
        *_, info = env.step(closed)
    assert np.linalg.norm(env.body_pos("cube")[:2] - env.cube_start[:2]) < env.TOL
    assert not info["success"]
    opened = plan[k].copy()                              # open, but do not move away yet
    for _ in range(3):
        *_, info = env.step(opened)
    assert not info["success"]
    for a in plan[k + 3:]:                               # the rest of the plan lifts the hand: success
        *_, info = env.step(a)
        if info["success"]:
            break
    assert info["success"]


# ----------------------------------------------------------------------------------------------
# square tasks: near misses

def test_lh_square_goal_is_the_farthest_peg(env_of):
    env = env_of("lh_square")
    goals = []
    for seed in range(20):
        env.reset(seed=seed)
        d = np.linalg.norm(env.PEGS - env.nut_start[:2], axis=1)
        assert env.goal == int(np.argmax(d)) and d.max() - d.min() > 0.03
        goals.append(env.goal)
    assert 0 < np.mean(goals) < 1                        # both goals occur


def test_lh_square_wrong_peg_fails_right_peg_succeeds(env_of):
    env = env_of("lh_square")
    env.reset(seed=0)
    wrong = 1 - env.goal
    env.set_object_pose("nut", np.r_[env.PEGS[wrong], envs.NUT_THICK])
    *_, info = hold_home(env, 3)
    assert env.on_peg(wrong) and not info["success"]    # on a peg, released, hand away: wrong peg
    env.set_object_pose("nut", np.r_[env.PEGS[env.goal], envs.NUT_THICK])
    *_, terminated, _, info = hold_home(env, 1)
    assert info["success"] and terminated


def test_square_nut_next_to_peg_fails(env_of):
    env = env_of("square")
    peg = env.PEGS[0]
    for offset in ([0.065, 0.0], [0.0, 0.065], [0.0, -0.065]):   # ring touching distance, not around it
        env.reset(seed=0)
        env.set_object_pose("nut", np.r_[peg + offset, envs.NUT_THICK])
        *_, info = hold_home(env, 3)
        assert not env.on_peg(0) and not info["success"], offset
    env.reset(seed=0)
    env.set_object_pose("nut", np.r_[peg, envs.NUT_THICK], yaw=np.deg2rad(10))
    *_, info = hold_home(env, 1)
    assert info["success"]


def test_square_nut_on_peg_but_still_held_fails(env_of):
    env = env_of("square")
    seed = 2
    env.reset(seed=seed)
    plan = env.expert(np.random.default_rng([seed, 1]))
    k = release_index(plan)
    for a in plan[:k]:                                   # slid down the peg, still grasped
        env.step(a)
    closed = plan[k].copy()
    closed[3] = 0.0
    for _ in range(5):
        *_, info = env.step(closed)
    assert env.on_peg(0) and not info["success"]


# ----------------------------------------------------------------------------------------------
# reproducibility and input handling

@pytest.mark.parametrize("task", TASK_NAMES)
def test_same_seed_same_episode(task):
    a, b = envs.make(task), envs.make(task)             # also across instances
    runs = []
    for env in (a, b, a):
        obs, _ = env.reset(seed=7)
        plan = env.expert(np.random.default_rng([7, 1]))
        images, proprio = [obs["image"]], [obs["proprio"]]
        for act in plan[:40]:
            obs, *_ = env.step(act)
            images.append(obs["image"])
            proprio.append(obs["proprio"])
        runs.append((np.stack(images), np.stack(proprio), plan))
    for images, proprio, plan in runs[1:]:
        assert np.array_equal(images, runs[0][0]) and np.array_equal(proprio, runs[0][1])
        assert np.array_equal(plan, runs[0][2])
    assert not np.array_equal(runs[0][0][0], runs[0][0][-1])  # the episode did move
    a.close()
    b.close()


@pytest.mark.parametrize("task", ["lh_aloha", "square"])
def test_out_of_range_action_is_clipped(env_of, task):
    env = env_of(task)
    wild = np.tile([5.0, -5.0, 9.0, 7.0], len(env.hands))
    clipped = np.clip(wild, env.action_low, env.action_high)
    results = []
    for action in (wild, clipped):
        env.reset(seed=0)
        for _ in range(20):
            obs, *_ = env.step(action)
        results.append(obs)
        assert np.all(np.isfinite(obs["proprio"]))
    assert np.array_equal(results[0]["image"], results[1]["image"])
    assert np.array_equal(results[0]["proprio"], results[1]["proprio"])
    tcp = np.stack([env.tcp(i) for i in range(len(env.hands))])
    assert np.all(tcp > envs.WORKSPACE_LO - 0.01) and np.all(tcp < envs.WORKSPACE_HI + 0.01)


def test_unknown_task_lists_the_tasks():
    with pytest.raises(ValueError) as err:
        envs.make("nope")
    for name in TASK_NAMES:
        assert name in str(err.value)
    assert set(envs.TASKS) == set(TASK_NAMES)
