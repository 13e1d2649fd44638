"""The tests: every stage against something true (closed-form equations, invariants, hand-computed
indices, bit-identical reruns, a loss bound, a tiny end-to-end run through the real CLI).

    python -m pytest -q test_all.py repro    # repro/test_repro.py: the tests of the reproduction machinery
"""
import contextlib
import hashlib
import importlib
import importlib.util
import json
import math
import os
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import time
import warnings
import zipfile
from dataclasses import asdict, fields, replace

os.environ.setdefault("MUJOCO_GL", "egl")  # as sim.py does, but mujoco is imported here first: without it, a shell
import mujoco                              # with no display and no MUJOCO_GL aborts in the first render (glfw)
import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

import cache
import cli
import data
import diffusion
import encoder
import envs
import head
import infer
import policy
import predictability
import sim
import train
import variants
from conftest import TINY_HEAD

torch.set_num_threads(1)  # the tests are tiny: one thread is as fast and leaves the other core free


# ==============================================================================================
# envs.py: tasks, experts, success rules
# ==============================================================================================
TASK_NAMES = ["lh_aloha", "lh_square", "square", "lh_aloha_region"]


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


@pytest.mark.parametrize("task", [t for t in TASK_NAMES if envs.TASKS[t].STYLES > 1])
def test_expert_styles_both_succeed_and_style_0_is_the_one_style_expert(env_of, task):
    """data.py --styles 2: the style is drawn from its own stream, so a style-0 demo is the default demo step for
    step; the side way reaches the goal's height away from the goal, which the way from above never does, and
    the env's route() tells the two apart from the object's path alone."""
    env = env_of(task)
    for seed in range(5):  # styles drawn: 1, 1, 1, 1, 0
        ok, two = envs.run_expert(env, seed, record=False, styles=2)
        assert env.route() == ("side" if two["style"] else "above")  # what infer.py records of each episode
        _, one = envs.run_expert(env, seed, record=False)
        assert ok and two["style"] == (seed < 4) and one["style"] == 0
        assert np.array_equal(two["action"], one["action"]) == (two["style"] == 0)
        a = two["action"][:, :3]                               # arm A's targets; it ends over the goal
        low = 0.135 if task == "lh_square" else 0.06           # the peg's top, or a cube's height over the table
        late = np.arange(len(a)) > len(a) // 2                 # after the pick
        low_far = late & (a[:, 2] < low) & (np.linalg.norm(a[:, :2] - a[-1, :2], axis=1) > 0.04)
        assert low_far.any() == (two["style"] == 1), (task, seed)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_doing_nothing_fails(env_of, task):
    env = env_of(task)
    env.reset(seed=0)
    _, reward, terminated, truncated, info = hold_home(env, env.max_steps)
    assert not info["success"] and reward == 0.0 and not terminated
    assert truncated and info["t"] == env.max_steps


def test_outcome_names_how_an_episode_ended(env_of):
    """Env.outcome on states built by hand: the memory failures (WRONG side, WRONG peg) and the others."""
    at = lambda env, body, pos: (env.set_object_pose(body, pos), mujoco.mj_forward(env.model, env.data))
    env = env_of("lh_aloha")
    env.reset(seed=3)
    hold_home(env, 2)
    assert env.outcome() == "never at the centre"
    env.visited_centre = True
    side, (x, y, z) = env.side, env.cube_start
    for pos, want in [((x, -y, z), "put down on the WRONG side"), ((x, y - side * 0.04, z), "put down off its start"),
                      ((0.0, 0.0, z), "put down mid-way"), ((0.0, 0.0, 0.12), "cube still up")]:
        at(env, "cube", pos)
        assert env.outcome() == want and want in env.OUTCOMES, pos
    env = env_of("lh_square")
    env.reset(seed=0)
    hold_home(env, 2)
    assert env.outcome() == "never lifted"
    goal, other = env.PEGS[env.goal], env.PEGS[1 - env.goal]
    for pos, want in [((*other, envs.NUT_THICK), "at the WRONG peg"), ((*goal, 0.086), "jammed high on the goal peg"),
                      ((*goal, envs.NUT_THICK), "on the goal peg, not let go"), ((0.0, 0.0, 0.1), "nut still up")]:
        at(env, "nut", pos)
        assert env.outcome() == want and want in env.OUTCOMES, pos
    env.lifted = True
    at(env, "nut", (-0.1, 0.0, envs.NUT_THICK))
    assert env.outcome() == "dropped on the table"
    env.reset(seed=0)
    assert env.outcome() == "never lifted"                               # reset forgets the lift
    env = env_of("lh_aloha_region")
    env.reset(seed=4)
    hold_home(env, 2)
    assert env.outcome() == "never carried away"
    env.carried = True
    (tx, ty, z), other_y = env.target, -env.target[1]
    for pos, want in [((tx, other_y, z), "put down at the WRONG target"), ((tx, ty * 0.3, z), "put down off its target"),
                      ((tx, ty, 0.12), "cube still up")]:
        at(env, "cube", pos)
        assert env.outcome() == want and want in env.OUTCOMES, pos


def test_lh_aloha_region_is_the_paper_codes_task(env_of):
    """Starts fill one 20 x 20 cm region; the target is the nearer of the two at its ends, so the modes meet at
    y = 0; success asks for the cube near it on the table after being held up far from it, not for the start."""
    env = env_of("lh_aloha_region")
    starts, targets = [], []
    for seed in range(200):
        env.reset(seed=seed)
        starts.append(env.cube_start[:2])
        targets.append(env.target[:2])
    starts, targets = np.array(starts), np.array(targets)
    assert np.all(starts >= env.REGION_LO) and np.all(starts <= env.REGION_HI)
    assert np.ptp(starts, axis=0).min() > 0.18                        # one continuous region, not two spots
    assert np.all(np.sign(targets[:, 1]) == np.where(starts[:, 1] > 0, 1, -1)) and np.all(targets[:, 0] == -0.10)
    assert np.abs(starts[:, 1]).min() < 0.005                          # some starts lie mm from the boundary
    env.reset(seed=4)
    at = lambda pos: (env.set_object_pose("cube", pos), mujoco.mj_forward(env.model, env.data), env._track())
    at(np.r_[env.target[:2], 0.02])
    assert not env._check_success()                                     # on its target, but never carried away
    at(np.r_[env.target[:2] + [0.0, -0.2 * env.side], 0.10])
    assert env.carried
    at(np.r_[env.target[:2] + [0.03, 0.02], 0.02])
    assert env._check_success()                                         # within 5 cm, on the table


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
    assert np.all(tcp > sim.WORKSPACE_LO - 0.01) and np.all(tcp < sim.WORKSPACE_HI + 0.01)


def test_unknown_task_lists_the_tasks():
    with pytest.raises(ValueError) as err:
        envs.make("nope")
    for name in TASK_NAMES:
        assert name in str(err.value)
    assert set(envs.TASKS) == set(TASK_NAMES)


# ==============================================================================================
# gymnasium's conventions (sim.Env): reset's stream, the spaces, the registry (gymnasium: requirements-optional.txt)
# ==============================================================================================
def test_reset_without_a_seed_continues_the_stream(env_of):
    env, other = env_of("lh_aloha"), envs.make("lh_aloha")

    def start(e, **kw):
        obs, _ = e.reset(**kw)
        return obs, e.cube_start.copy()

    first, again = start(env, seed=5), start(env, seed=5)        # a seed: the same episode, bit for bit
    assert np.array_equal(first[0]["image"], again[0]["image"]) and np.array_equal(first[1], again[1])
    assert np.array_equal(first[0]["proprio"], again[0]["proprio"])
    nxt, nxt2 = start(env), start(env)                            # None: the stream goes on, each start its own
    assert not np.array_equal(nxt[1], first[1]) and not np.array_equal(nxt2[1], nxt[1])
    start(other, seed=5)                                          # ... and it is the seed's stream
    assert np.array_equal(start(other)[1], nxt[1]) and np.array_equal(start(other)[1], nxt2[1])
    assert np.array_equal(start(env, seed=5)[1], first[1])        # a seed restarts it
    fresh = envs.make("square")                                   # no seed ever: the OS's entropy
    obs, _ = fresh.reset()
    assert obs["image"].shape == (64, 64, 3) and fresh.np_random_seed is not None
    with pytest.raises(ValueError, match="no reset options"):
        env.reset(seed=0, options={"start": 1})
    assert env.reset(seed=0, options={})[1]["t"] == 0
    other.close()
    fresh.close()


def spaces_hold_an_episode(env, steps=25):
    """Every observation of `steps` expert steps, then of `steps` steps of sampled actions, is in
    env.observation_space; every sampled action is in env.action_space."""
    obs, _ = env.reset(seed=3)
    plan = env.expert(np.random.default_rng([3, 1]))
    env.action_space.seed(0)
    sampled = [env.action_space.sample() for _ in range(steps)]
    assert all(env.action_space.contains(a) for a in sampled) and sampled[0].dtype == np.float32
    for a in list(plan[:steps]) + sampled:                       # the expert's actions: step clips them
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(a)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_spaces_declare_what_the_env_returns_and_the_stand_in_matches_gymnasium(task, monkeypatch):
    made = {}
    for kind in ("stand-in", "gymnasium"):
        if kind == "gymnasium" and importlib.util.find_spec("gymnasium") is None:
            continue
        with monkeypatch.context() as m:
            if kind == "stand-in":
                m.setattr(sim, "spaces", lambda: sim.StandIn)
            env = made[kind] = envs.make(task, image_size=48)
            obs_space, act_space = env.observation_space, env.action_space   # made once, at first use
        image, proprio = obs_space["image"], obs_space["proprio"]
        assert (image.shape, image.dtype, image.low.min(), image.high.max()) == ((48, 48, 3), np.uint8, 0, 255)
        assert proprio.shape == (env.proprio_dim,) and proprio.dtype == np.float32
        assert act_space.shape == (env.action_dim,) and act_space.dtype == np.float32
        assert np.array_equal(act_space.low, env.action_low) and np.array_equal(act_space.high, env.action_high)
        spaces_hold_an_episode(env)
        assert not obs_space.contains({"image": np.zeros((48, 48, 3), np.uint8), "proprio": proprio.high + 1})
        env.close()
    if "gymnasium" in made:                                      # the stand-in has gymnasium's numbers
        a, b = made["stand-in"], made["gymnasium"]
        for sa, sb in [(a.action_space, b.action_space)] + [(a.observation_space[k], b.observation_space[k])
                                                             for k in ("image", "proprio")]:
            assert (sa.shape, sa.dtype) == (sb.shape, sb.dtype)
            assert np.array_equal(sa.low, sb.low) and np.array_equal(sa.high, sb.high)


@pytest.fixture(scope="module")
def gym():
    return pytest.importorskip("gymnasium")


GYM_IDS = {"lh_aloha": "ptp/LhAloha-v0", "lh_square": "ptp/LhSquare-v0", "square": "ptp/Square-v0",
           "lh_aloha_region": "ptp/LhAlohaRegion-v0"}


@pytest.mark.parametrize("task", TASK_NAMES)
def test_gym_make_passes_check_env(gym, task):
    """gymnasium's own checker on the env gymnasium.make builds (unwrapped, as check_env asks: with its spec, so
    that it also re-makes it for each render mode). Its one remark, that the actions are not in [-1, 1], stays:
    they are absolute targets in metres (gymnasium.wrappers.RescaleAction rescales them)."""
    from gymnasium.utils.env_checker import check_env
    env = gym.make(GYM_IDS[task])
    assert isinstance(env.unwrapped, envs.TASKS[task]) and isinstance(env.unwrapped, gym.Env)
    assert env.spec.max_episode_steps == envs.TASKS[task].max_steps and env.render_mode == "rgb_array"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    remarks = [str(w.message) for w in caught if "symmetric and normalized space" not in str(w.message)]
    assert not remarks, remarks
    env.reset(seed=0)
    assert env.render().shape == (192, 192, 3)                   # render(): the frame
    env.close()


def test_gym_make_is_the_same_env_step_for_step(gym):
    """Through gymnasium's wrappers (its checker, order enforcing, time limit) an episode is bit for bit the
    one envs.make gives; the make's kwargs reach the task; the registration is idempotent."""
    assert sim.register_tasks(envs.TASKS) == [GYM_IDS[t] for t in envs.TASKS]
    ours, theirs = envs.make("lh_square", image_size=32), gym.make("ptp/LhSquare-v0", image_size=32)
    runs = []
    for env in (ours, theirs):
        obs, _ = env.reset(seed=11)
        frames, plan = [obs["image"]], getattr(env, "unwrapped", env).expert(np.random.default_rng([11, 1]))
        for a in plan[:30]:
            obs, reward, terminated, truncated, info = env.step(a)
            frames.append(obs["image"])
        runs.append((np.stack(frames), obs["proprio"]))
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert runs[1][0].shape[1:] == (32, 32, 3)
    ours.close()
    theirs.close()


# ==============================================================================================
# data.py: windows and masks, normalisation, seeds
# ==============================================================================================
HERE = os.path.dirname(os.path.abspath(__file__))


def test_window_indices_near_episode_start_To16_s3():
    # two episodes: frames 0..9 and 10..59; the sample at flat frame 15 is local time 5 of episode 1
    w = data.window_indices(np.array([10, 60]), To=16, s=3, F=16)
    assert w["obs_idx"].shape == (60, 16) and w["act_idx"].shape == (60, 32)
    # local times 5-45, 5-42, ..., 2, 5: the first 14 fall before the start
    assert w["obs_idx"][15].tolist() == [10] * 14 + [12, 15]
    assert w["obs_pad"][15].tolist() == [True] * 14 + [False, False]
    assert w["act_idx"][15].tolist() == [10] * 14 + [12, 15] + list(range(16, 32))
    assert w["act_pad_before"][15].tolist() == [True] * 14 + [False] * 18
    assert not w["act_pad_after"][15].any()


def test_window_indices_near_episode_end_and_first_episode():
    w = data.window_indices(np.array([10, 60]), To=2, s=3, F=14)
    # frame 58 = local 48 of a 50-frame episode: futures 59 (real), then 60.. (after the end)
    assert w["act_idx"][58].tolist() == [55, 58, 59] + [59] * 13
    assert w["act_pad_after"][58].tolist() == [False] * 3 + [True] * 13
    # frame 9 is the last of episode 0: nothing may leak from episode 1 (frame 10+)
    assert w["act_idx"][9].max() == 9 and w["obs_idx"][9].tolist() == [6, 9]
    # frame 0: the past frame is padding, clamped to the first frame
    assert w["obs_idx"][0].tolist() == [0, 0] and w["obs_pad"][0].tolist() == [True, False]


def test_window_indices_subsample_1_matches_dense_loop():
    ends = np.array([5, 12, 20])
    w = data.window_indices(ends, To=4, s=1, F=3)
    starts = [0, 5, 12]
    for t in range(20):
        e = int(np.searchsorted(ends, t, side="right"))
        lo, hi = starts[e], ends[e] - 1
        want = [min(max(t + o, lo), hi) for o in [-3, -2, -1, 0, 1, 2, 3]]
        assert w["act_idx"][t].tolist() == want


def test_normalize_roundtrip_and_range():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(100, 5)).astype(np.float32)
    x[:, 2] = 0.7                                     # a constant dimension must not divide by zero
    st = data.minmax_stats(x)
    y = data.normalize(x, st)
    assert y.dtype == np.float32
    assert np.allclose(y[:, [0, 1, 3, 4]].min(0), -1) and np.allclose(y[:, [0, 1, 3, 4]].max(0), 1)
    assert np.isfinite(y).all()
    assert np.allclose(data.unnormalize(y, st), x, atol=1e-5)
    import torch
    yt = data.normalize(torch.from_numpy(x), st)
    assert torch.allclose(yt, torch.from_numpy(y), atol=1e-6)


def test_demo_and_eval_seeds_disjoint():
    assert data.DEMO_SEED_BASE + data.MAX_DEMO_TRIES <= data.EVAL_SEED_BASE


# ==============================================================================================
# encoder.py (stage 1): the crops
# ==============================================================================================
def test_encoder_crop_random_in_train_centre_in_eval():
    enc = encoder.Encoder(encoder.EncoderModelConfig())
    x = torch.arange(64 * 64 * 3, dtype=torch.float32).view(1, 3, 64, 64).repeat(4, 1, 1, 1)
    enc.eval()
    c = enc.crop(x)
    o = (64 - enc.cfg.crop) // 2
    assert torch.equal(c, x[..., o:o + enc.cfg.crop, o:o + enc.cfg.crop])
    enc.train()
    g = torch.Generator().manual_seed(0)
    r = enc.crop(x, g)
    assert r.shape == c.shape
    # every random crop is a true window of the image: its top-left value locates it
    for i in range(4):
        row, col = divmod(int(r[i, 0, 0, 0].item()), 64)
        assert torch.equal(r[i], x[i, :, row:row + enc.cfg.crop, col:col + enc.cfg.crop])


# ==============================================================================================
# cache.py (stage 2): the cache is the encoder's output
# ==============================================================================================
def test_cache_equals_encoder_on_the_same_frames(tiny_runs):
    d = os.path.join(tiny_runs, "lh_aloha")
    demos = data.load_demos(os.path.join(d, "demos.npz"), images=True)
    enc, _ = encoder.load_encoder(os.path.join(d, "encoder.pt"))
    z = np.load(os.path.join(d, "cache.npz"))
    pick = np.array([0, 7, len(demos["image"]) - 1])
    with torch.no_grad():
        live = enc(torch.from_numpy(demos["image"][pick])).numpy()       # one at a time, eval mode
    assert np.allclose(live, z["emb"][pick], atol=1e-5)
    assert cache.check_cache(tiny_runs, "lh_aloha") is None


# ==============================================================================================
# diffusion.py, policy.py, head.py (stage 3): scheduler, denoiser, PTP loss, sampling, training, the command
# ==============================================================================================
def small_model(To=4, F=4, obs_dim=6, A=2, c=-1, regression=False, width=32, layers=2, seed=0, **variant):
    """A denoiser seeded by seed; variant: our variants' settings (variants.VariantConfig), the paper's without."""
    torch.manual_seed(seed)
    cfg = variants.VariantConfig(obs_dim, A, To, To + F, width, layers, 2, c, regression, **variant)
    return variants.build_denoiser(cfg)


def sample(model, obs, B, generator, method="ddpm", steps=diffusion.DDIM_STEPS, past_valid=None, **diagnostics):
    """policy.sample_actions with the sampler named here; our diagnostics (past_given, keep_untrained) through a
    variants.Probe, as infer.py and repro/mechanism.py pass them."""
    sched = diffusion.DiffusionSchedule(method=method, steps=steps)
    model = variants.Probe(model, sched, **diagnostics) if diagnostics else model
    return policy.sample_actions(model, sched, obs, B, generator, past_valid)


def cosine_abar(T=100):  # Nichol & Dhariwal's alpha-bar, written again in numpy
    f = lambda u: np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
    betas = np.minimum(1 - f(np.arange(1, T + 1) / T) / f(np.arange(T) / T), 0.999)
    return betas, np.cumprod(1 - betas)


def test_betas_match_cosine_formula():
    sched = diffusion.DiffusionSchedule()
    betas, abar = cosine_abar()
    assert np.allclose(sched.betas.numpy(), betas, rtol=1e-12, atol=1e-12)
    assert np.allclose(sched.abar.numpy(), abar, rtol=1e-10)
    assert sched.betas[-1] == 0.999 and 0 < sched.betas[0] < 1e-3  # capped at the end, tiny at the start


def test_add_noise_is_q_xt_given_x0():
    sched, (_, abar) = diffusion.DiffusionSchedule(), cosine_abar()
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(5, 8, 3, generator=g) * 2 - 1, torch.randn(5, 8, 3, generator=g)
    t = torch.tensor([0, 10, 50, 98, 99])
    a = torch.tensor(abar, dtype=torch.float32)[t].view(-1, 1, 1)
    assert torch.allclose(sched.add_noise(x0, eps, t), a.sqrt() * x0 + (1 - a).sqrt() * eps, atol=1e-6)


def test_ddpm_step_is_the_posterior():
    sched, (betas, abar) = diffusion.DiffusionSchedule(), cosine_abar()
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.rand(4, 8, 3, generator=g) * 1.8 - 0.9, torch.randn(4, 8, 3, generator=g)
    for t in (1, 30, 70, 99):
        xt = sched.add_noise(x0, eps, torch.full((4,), t))
        out = sched.ddpm_step(xt, eps, t, torch.Generator().manual_seed(7))
        z = torch.randn(xt.shape, generator=torch.Generator().manual_seed(7))  # the step's own noise
        # DDPM eq. 7: mu = sqrt(abar_{t-1}) beta_t / (1-abar_t) x0 + sqrt(alpha_t) (1-abar_{t-1}) / (1-abar_t) x_t
        mu = (math.sqrt(abar[t - 1]) * betas[t] / (1 - abar[t])) * x0 \
            + (math.sqrt(1 - betas[t]) * (1 - abar[t - 1]) / (1 - abar[t])) * xt
        var = (1 - abar[t - 1]) / (1 - abar[t]) * betas[t]
        assert torch.allclose(out, mu + math.sqrt(var) * z, atol=1e-5)
        assert (mu - x0).norm() < (xt - x0).norm()  # the mean moves toward x0
    # last step: abar_{-1} = 1, no noise, the mean is x0 itself
    assert torch.allclose(sched.ddpm_step(sched.add_noise(x0, eps, torch.zeros(4, dtype=torch.long)), eps, 0, None), x0, atol=1e-5)


@pytest.mark.parametrize("method", ["ddim", "ddpm"])
def test_a_clipped_prediction_samples_like_the_clipped_one(method):
    """Both samplers treat the clip of x0_hat as part of the model: a denoiser whose x0 prediction leaves
    [-1, 1] must sample exactly like one that predicted the clipped value. (DDIM stepped with the raw eps broke
    this, and drifted further the more steps it took.)"""
    sched = diffusion.DiffusionSchedule()
    def denoiser(clip):  # x0_hat = (1.5, x[..., 0] / 2): dim 0 always clipped, dim 1 follows dim 0's path
        def eps(x, t):
            a = sched.abar[t.cpu()].to(x).view(-1, 1, 1)
            x0 = torch.stack([torch.full_like(x[..., 0], 1.5), 0.5 * x[..., 0]], -1)
            x0 = x0.clamp(-1, 1) if clip else x0
            return (x - a.sqrt() * x0) / (1 - a).sqrt()                   # the eps that makes x0_hat == x0
        return eps
    noise = torch.randn(64, 2, 2, generator=torch.Generator().manual_seed(0))
    sched.method, sched.steps = method, 10
    run = lambda clip: sched.sample(denoiser(clip), noise.shape, torch.Generator().manual_seed(1), noise.clone())
    raw, clipped = run(False), run(True)
    assert torch.allclose(raw, clipped, atol=1e-5), (raw - clipped).abs().max()


@pytest.mark.parametrize("method,steps", [("ddim", 100), ("ddim", 10), ("ddim", 3), ("ddpm", 100)])
def test_oracle_epsilon_recovers_x0(method, steps):
    sched = diffusion.DiffusionSchedule(method=method, steps=steps)
    g = torch.Generator().manual_seed(2)
    x0 = torch.rand(6, 8, 3, generator=g) * 2 - 1

    def oracle(x, t):  # the epsilon that explains x from the known x0 (eq. 4 solved for eps)
        a = sched.abar[t].float().view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()
    out = sched.sample(oracle, x0.shape, g)
    assert torch.allclose(out, x0, atol=1e-5)


def test_causal_mask_future_tokens_never_change_past_outputs():
    model, g = small_model(To=4, F=6), torch.Generator().manual_seed(3)
    obs, noisy = torch.randn(3, 4, 6, generator=g), torch.randn(3, 10, 2, generator=g)
    t = torch.tensor([5, 50, 95])
    memory = model.encode_obs(obs)
    ref = model(noisy, t, memory)
    for j in range(9):
        changed = noisy.clone()
        changed[:, j + 1:] = torch.randn(3, 9 - j, 2, generator=g) * 10
        out = model(changed, t, memory)
        assert torch.allclose(out[:, :j + 1], ref[:, :j + 1], atol=1e-6)
        assert not torch.allclose(out[:, j + 1:], ref[:, j + 1:], atol=1e-3)  # ... and does change later ones


def test_dropout_acts_in_training_only():
    """--dropout p: two training-mode calls draw two masks; in eval mode (the EMA weights that get sampled)
    the block is the same function as without dropout, and p = 0 draws nothing from the global RNG."""
    cfg = policy.DenoiserConfig(obs_dim=6, action_dim=2, n_obs=4, horizon=10, width=16, layers=2, heads=2)
    torch.manual_seed(0)
    plain = policy.Denoiser(cfg)
    dropped = policy.Denoiser(replace(cfg, dropout=0.3))
    dropped.load_state_dict(plain.state_dict())  # dropout adds no weights: the same keys
    g = torch.Generator().manual_seed(1)
    obs, noisy, t = torch.randn(3, 4, 6, generator=g), torch.randn(3, 10, 2, generator=g), torch.tensor([5, 50, 95])
    a, b = (dropped(noisy, t, dropped.encode_obs(obs)) for _ in range(2))
    assert not torch.allclose(a, b, atol=1e-3)
    plain.train()
    state = torch.get_rng_state()
    ref = plain(noisy, t, plain.encode_obs(obs))
    assert torch.equal(torch.get_rng_state(), state)
    dropped.eval()
    assert torch.allclose(dropped(noisy, t, dropped.encode_obs(obs)), ref, atol=1e-6)


@pytest.mark.parametrize("To,F,c,expected", [
    (16, 16, 0, [0] * 15 + [1] * 17),
    (16, 16, 8, [0] * 7 + [1] * 8 + [1] * 17),
    (16, 16, -1, [1] * 32),
    (16, 16, 15, [1] * 32),
    (2, 14, -1, [1] * 16),
    (2, 14, 0, [0] + [1] * 15),
    (4, 16, 1, [0, 0, 1, 1] + [1] * 16),
])
def test_token_loss_mask(To, F, c, expected):
    assert policy.token_loss_mask(To, F, c).tolist() == expected


def test_token_loss_mask_rejects_too_many_past_tokens():
    with pytest.raises(AssertionError):
        policy.token_loss_mask(4, 16, 4)


@pytest.mark.parametrize("regression", [False, True])
def test_loss_ignores_pad_before_counts_pad_after(regression):
    model, g = small_model(regression=regression), torch.Generator().manual_seed(4)
    obs, act = torch.randn(5, 4, 6, generator=g), torch.rand(5, 8, 2, generator=g) * 2 - 1
    pad_before = torch.zeros(5, 8, dtype=torch.bool)
    pad_before[0, :3], pad_before[1, :1] = True, True  # the first tokens of two samples precede the episode
    loss = lambda a: policy.ptp_loss(model, diffusion.DiffusionSchedule(), obs, a, pad_before, torch.Generator().manual_seed(9))
    ref = loss(act)
    changed = act.clone()
    changed[pad_before] = 5.0  # nonsense targets where the episode has not started
    assert torch.equal(loss(changed), ref)
    changed = act.clone()
    changed[2, -2:] = 0.9  # the last tokens of sample 2 (after its end: hold-the-last-action) count
    assert not torch.allclose(loss(changed), ref)


def test_loss_is_mean_over_valid_entries():
    model, sched, g = small_model(c=1), diffusion.DiffusionSchedule(), torch.Generator().manual_seed(5)
    obs, act = torch.randn(3, 4, 6, generator=g), torch.rand(3, 8, 2, generator=g) * 2 - 1
    pad_before = torch.zeros(3, 8, dtype=torch.bool)
    pad_before[0, :3] = True
    loss = policy.ptp_loss(model, sched, obs, act, pad_before, torch.Generator().manual_seed(11))
    g2 = torch.Generator().manual_seed(11)  # replay the same draws: eps, then t
    eps, t = torch.randn(act.shape, generator=g2), torch.randint(0, 100, (3,), generator=g2)
    w = torch.tensor([[0, 0, 0, 1, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    fed = (~pad_before).float()  # every token inside the episode gets its noised action, supervised or not
    pred = model(sched.add_noise(act, eps, t) * fed[..., None], t, model.encode_obs(obs))
    sq = (pred - eps) ** 2  # (3, 8, 2)
    expected = sum(sq[b, j, a] for b in range(3) for j in range(8) for a in range(2) if w[b, j]) / (w.sum() * 2)
    assert torch.allclose(loss, expected, atol=1e-6)


@pytest.mark.parametrize("regression", [False, True])
def test_obs_mask_hides_later_frames_from_past_tokens(regression):
    """Action token i reads observation tokens 0..i only (the paper's memory mask); without the mask a
    change of any frame reaches every token."""
    To, j = 4, 2
    obs = torch.randn(3, To, 6, generator=torch.Generator().manual_seed(1))
    later = obs.clone()
    later[:, j] += 1.0  # perturb observation token j only
    noisy, t = torch.randn(3, 8, 2, generator=torch.Generator().manual_seed(2)), torch.tensor([5, 50, 99])
    for mask in (True, False):
        model = small_model(To=To, regression=regression, obs_mask=mask)
        out = lambda o: model(noisy, t, model.encode_obs(o))  # (3, H, A)
        diff = (out(later) - out(obs)).abs().amax(dim=(0, 2))  # (H,)
        assert (diff[:j] < 1e-6).all() == mask, diff
        assert (diff[j:] > 1e-4).all(), diff


def test_batched_sampling_equals_one_candidate_at_a_time():
    model, sched = small_model(), diffusion.DiffusionSchedule(method="ddim", steps=10)
    N, B = 3, 4
    obs = torch.randn(N, 4, 6, generator=torch.Generator().manual_seed(7))
    noise = torch.randn(N * B, 8, 2, generator=torch.Generator().manual_seed(8))  # what the batched call draws first
    calls = []
    encode = model.encode_obs
    model.encode_obs = lambda o: calls.append(o.shape) or encode(o)
    batched = sample(model, obs, B, torch.Generator().manual_seed(8), "ddim", 10)  # (N, B, H, A)
    assert batched.shape == (N, B, 8, 2) and calls == [(N, 4, 6)]  # the memory is built once per call
    model.encode_obs = encode
    for n in range(N):  # DDIM is deterministic from its start noise: candidate (n, b) alone, from its own rows
        for b in range(B):
            one = sched.sample(lambda x, t: model(x, t, model.encode_obs(obs[n:n + 1])), (1, 8, 2), None,
                               noise=noise[n * B + b:n * B + b + 1])
            assert torch.allclose(batched[n, b], one[0], atol=1e-5)
    # reference: recompute the observation memory inside every denoising step
    obs_rep = obs.repeat_interleave(B, 0)
    ref = sched.sample(lambda x, t: model(x, t, model.encode_obs(obs_rep)), (N * B, 8, 2), None, noise=noise)
    assert torch.allclose(batched, ref.view(N, B, 8, 2), atol=1e-5)


@pytest.mark.parametrize("method", ["ddim", "ddpm"])
def test_per_query_generators_make_a_query_independent_of_the_batch(method):
    """With a list of N generators, query n's B candidates come from generator n alone (start noise and
    DDPM's per-step noise): the same as sampling that query by itself from a fresh copy of its generator."""
    model = small_model()
    N, B = 3, 2
    obs = torch.randn(N, 4, 6, generator=torch.Generator().manual_seed(1))
    gens = lambda: [torch.Generator().manual_seed(100 + n) for n in range(N)]
    batched = sample(model, obs, B, gens(), method, steps=5)  # (N, B, H, A)
    for n in range(N):
        one = sample(model, obs[n:n + 1], B, [gens()[n]], method, steps=5)
        assert torch.allclose(batched[n], one[0], atol=1e-5)
    shared = sample(model, obs, B, torch.Generator().manual_seed(100), method, steps=5)
    assert not torch.allclose(batched[1:], shared[1:], atol=1e-3)  # one shared generator: other noise


def test_sampling_masks_padded_past_tokens():
    model, g = small_model(), torch.Generator().manual_seed(8)
    obs = torch.randn(2, 4, 6, generator=g)
    past_valid = torch.tensor([[False, True, True], [True, True, True]])
    out = sample(model, obs, 1, g, "ddim", past_valid=past_valid)
    assert out[0, 0, 0].isnan().all() and out[0, 0, 1:].isfinite().all() and out[1].isfinite().all()


def toy_memory_task(n_episodes=24, L=20, cue_frames=12, To=4, s=3, F=4):
    """The goal g = +-1 is visible (emb[0]) only in the first frames: later, only the history tells
    which way to go. Actions: a_t = g * 0.8 * (sin, cos)(pi t / L)."""
    g = np.random.default_rng(0)
    goals = np.where(np.arange(n_episodes) % 2 == 0, 1.0, -1.0)
    t = np.tile(np.arange(L), n_episodes)
    goal = np.repeat(goals, L)
    emb = np.stack([goal * (t < cue_frames), t / L, 0.1 * g.standard_normal(len(t)), 0.1 * g.standard_normal(len(t))], 1)
    act = 0.8 * goal[:, None] * np.stack([np.sin(np.pi * t / L), np.cos(np.pi * t / L)], 1)
    ends = np.arange(1, n_episodes + 1) * L
    win = {k: torch.from_numpy(v) for k, v in data.window_indices(ends, To, s, F).items()}
    return torch.tensor(emb, dtype=torch.float32), torch.tensor(act, dtype=torch.float32), win, t


def toy_cfg(**kw):
    return head.Config(history=4, future=4, steps=kw.pop("steps", 300), batch_size=64, lr=3e-3, warmup=50,
                       log_every=kw.pop("log_every", 100), width=48, layers=2, heads=2, **kw)


def test_training_learns_the_memory_task_and_past_tokens():
    feats, act, win, t = toy_memory_task()
    cfg = toy_cfg()
    torch.manual_seed(cfg.seed)
    model, sched = small_model(obs_dim=4, width=48, layers=2), diffusion.DiffusionSchedule()
    ema, curve, _ = train.fit(cfg, model, sched, policy.ptp_loss, lambda oi: feats[oi], act, win)
    assert curve[0][1] > 0.2 and curve[-1][1] < 0.08, curve  # the eps-MSE falls
    rows = torch.from_numpy(np.flatnonzero(t >= 12))  # the goal is only in the history here
    cand = sample(ema, feats[win["obs_idx"][rows]], 1, torch.Generator().manual_seed(0),
                               past_valid=~win["act_pad_before"][rows, :3])[:, 0]  # (n, H, A)
    target = act[win["act_idx"][rows]]  # (n, H, A)
    err = (cand - target) ** 2  # (n, H, A); no padding for t >= 12
    past_err, future_err = err[:, :3].mean(), err[:, 3:].mean()
    # the targets' variance is 0.32 and the wrong goal costs ~1.3: a head blind to the history fails by far
    assert past_err < 0.03 and future_err < 0.03 and err.mean((1, 2)).max() < 0.4, (past_err, future_err)


def fake_runs(tmp_path, task="toy", n_episodes=6, L=30, S=16, A=3, P=2):
    """A runs folder with demos.npz, a small real encoder.pt (random weights) and nothing else."""
    import encoder
    g = np.random.default_rng(0)
    d = tmp_path / task
    d.mkdir(parents=True)
    N = n_episodes * L
    cli.atomic_savez(str(d / "demos.npz"), image=g.integers(0, 255, (N, S, S, 3), dtype=np.uint8),
                     proprio=g.standard_normal((N, P)).astype(np.float32),
                     action=g.uniform(-2, 3, (N, A)).astype(np.float32),
                     episode_ends=np.arange(1, n_episodes + 1) * L, seeds=np.arange(n_episodes),
                     task=np.array(task), settings=np.array("{}"))
    torch.manual_seed(0)
    mcfg = encoder.EncoderModelConfig(image_size=S, crop=12, channels=(8, 8, 8), emb_dim=8)
    enc = encoder.Encoder(mcfg)
    cli.atomic_save({"model_config": {**mcfg.__dict__, "channels": list(mcfg.channels)}, "encoder": enc.state_dict(),
                     "demos_hash": cli.file_hash(str(d / "demos.npz"))}, str(d / "encoder.pt"))
    return str(tmp_path), task


def test_checkpoint_round_trip(tmp_path):
    model = small_model()
    path = str(tmp_path / "head.pt")
    cli.atomic_save({"config": {}, "model_config": head.asdict(model.cfg), "model": model.state_dict()}, path)
    loaded, sched, ckpt = head.load_head(path)
    obs = torch.randn(2, 4, 6)
    a = sample(model, obs, 3, torch.Generator().manual_seed(0), "ddim")
    b = sample(loaded, obs, 3, torch.Generator().manual_seed(0), "ddim")
    assert torch.equal(a, b)


def test_main_end_to_end_and_no_cache_matches_cache(tmp_path):
    runs, task = fake_runs(tmp_path)
    base = dict(task=task, runs=runs, history=4, steps=8, batch_size=16, log_every=2, width=16, layers=1, heads=2)
    head.main(head.Config(**base))
    model, sched, ckpt = head.load_head(f"{runs}/{task}/head_h4_ptp_w16_l1_nh2_s0.pt")
    assert ckpt["config"]["future"] == 16 and ckpt["config"]["past_tokens"] == 3 and ckpt["step"] == 8
    assert ckpt["model_config"]["obs_dim"] == 8 + 2 and ckpt["model_config"]["horizon"] == 20
    assert len(ckpt["curve"]) == 4 and ckpt["cache_hash"] == cli.file_hash(f"{runs}/{task}/cache.npz")
    lo, hi = np.asarray(ckpt["stats"]["action"]["min"]), np.asarray(ckpt["stats"]["action"]["max"])
    demos = data.load_demos(f"{runs}/{task}/demos.npz")
    assert np.allclose(lo, demos["action"].min(0)) and np.allclose(hi, demos["action"].max(0))
    cand = sample(model, torch.randn(2, 4, 10), 3, torch.Generator().manual_seed(0), "ddim")
    assert cand.shape == (2, 3, 20, 3) and cand.isfinite().all() and cand.abs().max() <= 1
    # the frozen encoder in the loop sees the same inputs as the cache: the same losses
    head.main(head.Config(**base, no_cache=True))
    ckpt2 = torch.load(f"{runs}/{task}/head_h4_ptp_w16_l1_nh2_s0_nocache.pt", weights_only=True)
    assert np.allclose([l for _, l, _ in ckpt2["curve"]], [l for _, l, _ in ckpt["curve"]], atol=1e-5)
    head.main(head.Config(**base, past_tokens=0, regression=True))
    assert torch.load(f"{runs}/{task}/head_h4_reg_noptp_w16_l1_nh2_s0.pt", weights_only=True)["model_config"]["regression"]


def test_variant_names():
    C = head.Config
    assert head.variant_name(C(history=16, future=16, past_tokens=15)) == "h16_ptp_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=0)) == "h16_noptp_s0"
    assert head.variant_name(C(history=2, future=14, past_tokens=1)) == "h2_ptp_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=15, regression=True)) == "h16_reg_ptp_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=8)) == "h16_ptp_c8_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=15, no_cache=True, seed=2)) == "h16_ptp_s2_nocache"
    # a decoder of another size, or fewer demos, never takes the default head's file
    assert head.variant_name(C(history=16, future=16, past_tokens=0, width=128, layers=4, episodes=50)) \
        == "h16_noptp_w128_l4_e50_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=15, heads=8, episodes=50)) == "h16_ptp_nh8_e50_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=15, dropout=0.3)) == "h16_ptp_do0.3_s0"


def test_head_episodes_trains_on_the_first_demos_only(tmp_path):
    """--episodes N: the dataset, its scaling statistics and the cache rows of the first N episodes, as if only
    those had been collected; more than there are is a one-line error."""
    runs, task = fake_runs(tmp_path, n_episodes=6, L=30)
    demos = data.load_demos(os.path.join(runs, task, "demos.npz"))
    first = data.first_episodes(demos, 2)
    assert list(first["episode_ends"]) == [30, 60] and len(first["action"]) == len(first["proprio"]) == 60
    assert data.first_episodes(demos, 0) is demos and data.first_episodes(demos, 6) is demos
    base = dict(task=task, runs=runs, history=4, steps=2, batch_size=8, width=16, layers=1, heads=2)
    head.main(head.Config(episodes=2, **base))
    ck = torch.load(f"{runs}/{task}/head_h4_ptp_w16_l1_nh2_e2_s0.pt", weights_only=True)
    want = data.minmax_stats(demos["action"][:60])
    assert all(np.allclose(ck["stats"]["action"][k], want[k]) for k in ("min", "max"))
    assert not np.allclose(ck["stats"]["action"]["min"], data.minmax_stats(demos["action"])["min"])
    assert ck["config"]["episodes"] == 2 and ck["demos_hash"] == demos["hash"]
    with pytest.raises(cli.UserError, match="--episodes 7: the demos hold only 6 episodes"):
        head.main(head.Config(episodes=7, **base))


def test_past_action_tokens_carry_the_executed_actions(tmp_path, monkeypatch):
    """--past-actions (paper A.3): slot j of a window gets the action at its frame's time, zeros before the
    episode start and for the current slot (its action is the one being chosen)."""
    runs, task = fake_runs(tmp_path)
    seen = {}
    real_fit = train.fit

    def spy(cfg, model, sched, loss_fn, obs_fn, actions, win, *a, **kw):
        seen.update(obs_fn=obs_fn, actions=actions, win=win)
        return real_fit(cfg, model, sched, loss_fn, obs_fn, actions, win, *a, **kw)
    monkeypatch.setattr(train, "fit", spy)
    head.main(head.Config(task=task, runs=runs, history=4, steps=2, batch_size=4, width=16, layers=1, heads=2,
                          past_actions=True))
    _, _, ckpt = head.load_head(f"{runs}/{task}/head_h4_ptp_pa_w16_l1_nh2_s0.pt")
    assert ckpt["model_config"]["obs_dim"] == 8 + 2 + 3 and ckpt["config"]["past_actions"]
    win, actions = seen["win"], seen["actions"]
    for n in (0, 4, 9, 30 + 7):                                        # samples near and far from a start
        oi = win["obs_idx"][n:n + 1]
        extra = seen["obs_fn"](oi)[0, :, -3:]                            # (To, A)
        for j in range(3):
            want = torch.zeros(3) if win["obs_pad"][n, j] else actions[oi[0, j]]
            assert torch.equal(extra[j], want), (n, j)
        assert torch.equal(extra[3], torch.zeros(3))


# ==============================================================================================
# infer.py: verification, the history buffer, a tiny end-to-end run through the real CLI
# ==============================================================================================
def test_verify_select_is_the_argmin_over_valid_past():
    g = torch.Generator().manual_seed(9)
    N, B, To, H, A = 4, 5, 5, 9, 3
    executed = torch.rand(N, To - 1, A, generator=g) * 2 - 1
    cand = executed[:, None].repeat(1, B, 1, 1) + 0.3 * torch.randn(N, B, To - 1, A, generator=g)
    cand = torch.cat([cand, torch.randn(N, B, H - To + 1, A, generator=g)], dim=2)  # (N, B, H, A)
    valid = torch.rand(N, To - 1, generator=g) > 0.3
    valid[0] = torch.tensor([False, True, True, True])
    valid[3] = False  # episode start: nothing to compare with
    cand[0, 2, 1:To - 1] = executed[0, 1:]  # candidate 2 of query 0 is perfect where it counts ...
    cand[0, 2, 0] = 100.0  # ... and terrible only where the past is invalid
    executed[~valid] = float("nan")  # padding may hold anything
    idx = infer.verify_select(cand, executed, valid)
    for n in range(N):  # brute force
        scores = [sum(((cand[n, b, j] - executed[n, j]) ** 2).sum().item() for j in range(To - 1) if valid[n, j]) for b in range(B)]
        assert idx[n].item() == int(np.argmin(scores))
    assert idx[0] == 2 and idx[3] == 0


def test_verify_select_skips_untrained_tokens():
    executed = torch.zeros(1, 3, 2)
    cand = torch.zeros(1, 3, 8, 2)
    cand[:, :, :2] = float("nan")  # c = 1: only the most recent past token was trained
    cand[0, 0, 2], cand[0, 1, 2], cand[0, 2, 2] = 0.5, 0.1, 0.9
    assert infer.verify_select(cand, executed, torch.ones(1, 3, dtype=torch.bool)).item() == 1


def test_note_plan_measures_the_switch_on_the_shared_steps():
    from types import SimpleNamespace
    run = SimpleNamespace(done_act=torch.zeros(3, 10, 2))     # 3 episodes
    plan = torch.arange(5.0)[None, :, None].expand(2, 5, 2)   # (n, F+1, A): the action at step t+k is t+k
    variants.note_plan(run, torch.tensor([0, 2]), plan, 2)   # first queries: nothing to compare with
    assert variants.plan_change(run) is None
    later = plan + 2                                          # the same plan, 2 steps on: no switch ...
    later[1, :3] += torch.tensor([[0.0], [3.0], [0.0]])      # ... but episode 2 moves one shared step by 3
    variants.note_plan(run, torch.tensor([0, 2]), later, 2)
    assert math.isclose(variants.plan_change(run), (0 + math.sqrt(9 / 3)) / 2, rel_tol=1e-6)
    variants.note_plan(run, torch.tensor([1]), plan[:1], 5)  # chunk >= the plan: no shared step, no change
    assert run.plan_change[1] == 2


def test_action_noise_is_correlated_per_episode_and_spares_the_gripper():
    from types import SimpleNamespace
    stats = {"min": np.full(8, -0.5), "max": np.full(8, 0.5)}
    act = np.zeros((2, 8))                                   # two hands: [x, y, z, grip] each
    off = SimpleNamespace(action_noise=0.0)
    a_norm = torch.zeros(2, 8)
    assert variants.executed(off, SimpleNamespace(), [5, 6], [0, 1], act, a_norm, stats)[1] is a_norm  # off: as planned

    def drift(seeds, idx, steps=400):
        st, cfg, out = SimpleNamespace(), SimpleNamespace(action_noise=0.01), []
        for _ in range(steps):
            done, done_norm = variants.executed(cfg, st, seeds, idx, act[:len(idx)], a_norm[:len(idx)], stats)
            assert torch.allclose(done_norm, data.normalize(torch.as_tensor(done, dtype=torch.float32), stats))
            out.append(done)
        return np.stack(out)                                 # (steps, n, 8) metres
    d = drift([5, 6], [0, 1])
    assert np.all(d[..., [3, 7]] == 0)                       # the gripper commands as planned
    x = d[:, 0, 0]
    assert 0.005 < x.std() < 0.02 and np.corrcoef(x[1:], x[:-1])[0, 1] > 0.7   # std 0.01 m, correlated in time
    assert np.array_equal(drift([6], [0])[:, 0], d[:, 1])   # episode 6's noise does not depend on the batch


def test_tiny_end_to_end_artefacts(tiny_runs):
    d = os.path.join(tiny_runs, "lh_aloha")
    demos = data.load_demos(os.path.join(d, "demos.npz"), images=True)
    enc, ckpt = encoder.load_encoder(os.path.join(d, "encoder.pt"))
    assert ckpt["demos_hash"] == demos["hash"] and ckpt["step"] == 4
    z = np.load(os.path.join(d, "cache.npz"))
    assert z["emb"].shape == (len(demos["image"]), enc.cfg.emb_dim)
    assert str(z["encoder_hash"]) == cli.file_hash(os.path.join(d, "encoder.pt"))
    h = torch.load(os.path.join(d, "head_h4_ptp_w16_l1_nh2_s0.pt"), weights_only=True)
    assert h["config"]["history"] == 4 and h["config"]["past_tokens"] == 3
    assert h["model_config"]["horizon"] == 4 + data.FUTURE_TOKENS[4]
    assert h["cache_hash"] == cli.file_hash(os.path.join(d, "cache.npz"))
    ev = json.load(open(os.path.join(d, "eval_h4_ptp_w16_l1_nh2_s0_3_n2.json")))
    assert [e["seed"] for e in ev["episodes"]] == [data.EVAL_SEED_BASE, data.EVAL_SEED_BASE + 1]
    assert all(1 <= e["steps"] <= 160 for e in ev["episodes"])
    lo, hi = ev["ci95"]
    assert 0 <= lo <= ev["success_rate"] <= hi <= 1
    roll = np.load(os.path.join(d, "eval_h4_ptp_w16_l1_nh2_s0_3_n2.npz"))
    assert roll["episode_ends"][-1] == len(roll["action"]) == sum(e["steps"] for e in ev["episodes"])
    assert any(f.startswith("eval_h4_ptp_w16_l1_nh2_s0_3_n2_ep0_") and f.endswith(".gif") for f in os.listdir(d))


def test_history_buffer_equals_reencoding_each_window(tiny_runs, monkeypatch):
    """infer.py encodes only the newest frame each step and reads every query's window from its buffer:
    those embeddings must equal the encoder applied to the window's frames in one batch (padding before
    the start included: the first frame repeated)."""
    d = os.path.join(tiny_runs, "lh_aloha")
    seen, queries, load_encoder, sample_actions = [], [], infer.encoder_lib.load_encoder, policy.sample_actions

    class Recording:  # the real encoder, recording the frames infer.py hands it
        def __init__(self, enc):
            self.enc, self.cfg = enc, enc.cfg

        def __call__(self, imgs):
            seen.append(imgs.clone())
            return self.enc(imgs)

    def recording_load(*a, **kw):
        enc, ckpt = load_encoder(*a, **kw)
        return Recording(enc), ckpt
    monkeypatch.setattr(infer.encoder_lib, "load_encoder", recording_load)
    monkeypatch.setattr(policy, "sample_actions", lambda m, sc, tokens, *a, **kw:
                        queries.append(tokens.clone()) or sample_actions(m, sc, tokens, *a, **kw))
    chunk = 4
    cfg = infer.Config(task="lh_aloha", runs=tiny_runs, head=os.path.join(d, "head_h4_ptp_w16_l1_nh2_s0.pt"), episodes=1,
                       samples=2, chunk=chunk, gifs=0, seed=11, method="ddim", denoise_steps=2)  # any sampler will do
    infer.evaluate(cfg, quiet=True)
    enc, _ = load_encoder(os.path.join(d, "encoder.pt"))
    To, s, E = 4, 3, enc.cfg.emb_dim
    assert all(f.shape[0] == 1 for f in seen)  # one episode: one new frame per control step
    frames = torch.cat(seen)  # (T, S, S, 3), frame t = the observation at step t
    assert len(queries) == math.ceil(len(frames) / chunk) and len(queries) > (To - 1) * s // chunk + 1
    moving = 0
    with torch.no_grad():
        for k, tokens in enumerate(queries):  # tokens (1, To, E+P)
            times = (k * chunk + torch.arange(To) * s - (To - 1) * s).clamp(min=0)  # (To,)
            window = enc(frames[times])  # (To, E): the whole window in one batch
            assert torch.allclose(tokens[0, :, :E], window, rtol=1e-5, atol=1e-5), f"query {k} at t={k * chunk}"
            moving += not torch.allclose(window[0], window[-1], atol=1e-3)
    assert moving > len(queries) // 2  # the frames of a window differ: a wrong index would show


def test_past_action_head_evaluates(tiny_runs):
    head.main(head.Config(task="lh_aloha", runs=tiny_runs, history=4, steps=2, batch_size=8, past_actions=True,
                          width=16, layers=1, heads=2))
    path = os.path.join(tiny_runs, "lh_aloha", "head_h4_ptp_pa_w16_l1_nh2_s0.pt")
    res = infer.evaluate(infer.Config(task="lh_aloha", runs=tiny_runs, head=path, episodes=1, samples=2, gifs=0,
                                      method="ddim", denoise_steps=2), quiet=True)
    assert res["head_config"]["past_actions"] and len(res["episodes"]) == 1


# ==============================================================================================
# predictability.py: the paper's action-predictability diagnostic
# ==============================================================================================
def ar1(phi, sigma, episodes=30, T=100, A=2, seed=0):
    rng, x = np.random.default_rng(seed), np.zeros((episodes * T, A))
    for e in range(episodes):
        v = rng.normal(0, sigma / np.sqrt(1 - phi ** 2), A)            # start in the stationary law
        for t in range(T):
            v = phi * v + rng.normal(0, sigma, A)
            x[e * T + t] = v
    return x, np.arange(1, episodes + 1) * T


def test_predictability_pairs_stay_inside_episodes():
    a = np.arange(10, dtype=np.float32)[:, None]                        # two episodes: 0..3 and 4..9
    X, Y, ep = predictability.pairs(a, np.array([4, 10]), K=2)
    assert len(Y) == (4 - 2) + (10 - 4 - 2)
    assert np.all(X[:, 1] == Y[:, 0] - 1) and np.all(X[:, 0] == Y[:, 0] - 2)
    assert not np.any((X[:, 0] < 4) & (Y[:, 0] >= 4))                  # no pair crosses an episode end


def test_predictability_keeps_only_the_asked_episodes():
    """--episodes success: the kept episodes' actions, in order, with their own cumulative ends."""
    a = np.arange(10, dtype=np.float32)[:, None]                        # episodes 0..3, 4..5, 6..9
    act, ends = predictability.keep_episodes(a, np.array([4, 6, 10]), np.array([True, False, True]))
    assert act[:, 0].tolist() == [0, 1, 2, 3, 6, 7, 8, 9] and ends.tolist() == [4, 8]


def test_predictability_refuses_too_few_kept_episodes(tmp_path):
    """--episodes fail on rollouts that all succeed: a one-line error before any fit, not numpy's."""
    f = str(tmp_path / "eval_x_1.npz")
    np.savez(f, action=np.zeros((60, 7), np.float32), episode_ends=np.arange(10, 70, 10), success=np.ones(6, bool))
    with pytest.raises(cli.UserError, match=r"--episodes fail: .* has 0 such episodes, and 5 folds need at least 5"):
        predictability.measure(predictability.Config(runs=str(tmp_path / "none"), rollouts=f, episodes="fail"))


def test_predictability_of_ar1_is_its_noise_variance():
    """a_t = 0.9 a_{t-1} + N(0, 0.1^2): the best predictor's error is 0.01 from 1 or 15 previous actions;
    white noise of variance 0.25 stays unpredictable (error = its variance)."""
    x, ends = ar1(0.9, 0.1)
    eps = {K: predictability.holdout_error(x, ends, K, steps=600, folds=2) for K in (1, 15)}
    assert all(0.0085 < e < 0.0125 for e in eps.values()), eps
    w = np.random.default_rng(1).normal(0, 0.5, x.shape)
    noise = predictability.holdout_error(w, ends, 1, steps=600, folds=2)
    assert 0.22 < noise < 0.29, noise
    assert eps[1] / noise < 0.1  # the ratio the paper plots: the AR(1) "expert" is far more predictable


def test_predictability_ratio_with_a_constant_expert_dimension(tmp_path):
    """measure() end to end: the expert's actions are scaled with data.normalize, so a dimension the
    expert never moves (an idle gripper) gets unit range instead of blowing a policy's error up."""
    x, ends = ar1(0.9, 0.1, episodes=20, T=60, A=2)
    expert = np.concatenate([x, np.ones((len(x), 1))], axis=1).astype(np.float32)   # dim 2 constant
    d = tmp_path / "lh_aloha"
    d.mkdir()
    cli.atomic_savez(str(d / "demos.npz"), image=np.zeros((len(x), 4, 4, 3), np.uint8),
                     proprio=np.zeros((len(x), 1), np.float32), action=expert, episode_ends=ends,
                     seeds=np.arange(len(ends)), task=np.array("lh_aloha"), settings=np.array("{}"))
    policy = expert.copy()
    policy[:, 2] += np.random.default_rng(0).normal(0, 1e-3, len(x))    # a policy never exactly constant
    cli.atomic_savez(str(d / "eval_p_1.npz"), action=policy, episode_ends=ends)
    out = predictability.measure(predictability.Config(task="lh_aloha", runs=str(tmp_path), windows="1", folds=2,
                                                       steps=400, rollouts=str(d / "eval_p_1.npz")), quiet=True)
    ratio = out["rollouts"][str(d / "eval_p_1.npz")]["ratio"]["1"]
    assert 0.7 < ratio < 1.4, ratio


# ==============================================================================================
# reliability: bad input, damaged or mixed-up artefacts, kills, interrupts, NaN, determinism
# ==============================================================================================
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


def test_collect_demos_replays_bit_identically(tmp_path):
    cfg = data.DataConfig(task="lh_aloha", episodes=2, runs=str(tmp_path), gif_size=32)
    path = data.collect(cfg, quiet=True)
    d = data.load_demos(path, images=True, task="lh_aloha")
    s = json.loads(d["settings"])
    assert s["kept"] == 2 and d["episode_ends"][-1] == len(d["action"]) == len(d["image"])
    assert os.path.exists(tmp_path / "lh_aloha" / "demo.gif")
    env = envs.make("lh_aloha", image_size=s["image_size"])
    starts = np.r_[0, d["episode_ends"][:-1]]
    for e, (a, b) in enumerate(zip(starts, d["episode_ends"])):
        ok, frames = data.replay(env, int(d["seeds"][e]), d["action"][a:b])
        assert ok                                             # the replay succeeds again ...
        assert np.array_equal(frames[:b - a], d["image"][a:b])  # ... with the very same frames
    # same seed -> byte-identical demos file
    path2 = data.collect(data.DataConfig(task="lh_aloha", episodes=2, runs=str(tmp_path / "again"),
                                         gif_size=32), quiet=True)
    assert cli.file_hash(path) == cli.file_hash(path2)


def test_collect_two_styles_records_each_demos_style(tmp_path):
    """--styles 2 stores the style of every demo and says so in its settings; one style stores neither."""
    path = data.collect(data.DataConfig(task="lh_square", episodes=5, runs=str(tmp_path), gif_size=32, styles=2),
                        quiet=True)
    with np.load(path) as z:
        assert z["styles"].tolist() == [1, 1, 1, 1, 0]  # seeds 0..4 (none fails)
    assert data.demo_settings(path)["styles"] == 2
    one = data.collect(data.DataConfig(task="lh_square", episodes=1, runs=str(tmp_path / "one"), gif_size=32),
                       quiet=True)
    with np.load(one) as z:
        assert "styles" not in z.files and "styles" not in data.demo_settings(one)


@pytest.mark.parametrize("args, needle", [
    (["--task", "nope"], "unknown --task"),
    (["--episodes", "0"], "--episodes"),
    (["--task", "square", "--styles", "2"], "--styles must be between 1 and 1 for square"),
])
def test_data_cli_bad_input(tmp_path, args, needle):
    r = subprocess.run([sys.executable, os.path.join(HERE, "data.py"), "--runs", str(tmp_path)] + args,
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2
    assert needle in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not any(tmp_path.iterdir())


def test_load_demos_damaged_file_is_user_error(tmp_path):
    p = tmp_path / "demos.npz"
    p.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(cli.UserError, match="damaged"):
        data.load_demos(str(p))
    with pytest.raises(cli.UserError, match="python data.py"):
        data.load_demos(str(tmp_path / "missing.npz"), task="lh_aloha")


def test_same_seed_same_loss_trajectory():
    feats, act, win, _ = toy_memory_task()

    def run(seed):
        cfg = toy_cfg(steps=6, log_every=1, seed=seed)
        torch.manual_seed(seed)
        _, curve, _ = train.fit(cfg, small_model(obs_dim=4), diffusion.DiffusionSchedule(), policy.ptp_loss,
                                lambda oi: feats[oi], act, win)
        return [loss for _, loss, _ in curve]
    first = run(0)
    assert first == run(0) and first != run(1)


@pytest.mark.parametrize("kw", [dict(history=16, past_tokens=16), dict(history=3), dict(history=1), dict(dropout=0.95)])
def test_main_rejects_bad_flags(tmp_path, kw):
    with pytest.raises(cli.UserError):
        head.main(head.Config(runs=str(tmp_path), **kw))


def test_same_seed_same_rollouts_and_each_episode_its_own_draws(tiny_runs, monkeypatch):
    """Stronger than equal successes: two runs with one seed save byte-identical rollouts (DDPM, the default
    sampler, draws fresh noise at every step). And each episode draws from its own generators: episode 0 of
    the 2-episode run is the 1-episode run's (up to float rounding of the larger batch); with one shared
    generator it would not be. Episodes of 3 queries: every query after the first draws from the same streams."""
    monkeypatch.setattr(envs.LhAloha, "max_steps", 48)
    head = os.path.join(tiny_runs, "lh_aloha", "head_h4_ptp_w16_l1_nh2_s0.pt")
    cfg = infer.Config(task="lh_aloha", runs=tiny_runs, head=head, episodes=2, samples=3, chunk=16, gifs=0, seed=5)
    a = infer.evaluate(cfg, quiet=True)
    roll = np.load(infer.output_stem(cfg, "h4_ptp_w16_l1_nh2_s0") + ".npz")
    b = infer.evaluate(cfg, quiet=True)
    assert a["episodes"] == b["episodes"] and a["rollouts_hash"] == b["rollouts_hash"]
    assert roll["action"].shape[1] == 8
    one = replace(cfg, episodes=1)
    c = infer.evaluate(one, quiet=True)
    first = np.load(infer.output_stem(one, "h4_ptp_w16_l1_nh2_s0") + ".npz")["action"]
    assert c["episodes"][0] == a["episodes"][0]
    assert np.abs(first - roll["action"][:roll["episode_ends"][0]]).max() < 1e-3  # one shared generator: ~1


def test_stale_cache_is_rebuilt(tiny_runs, capsys):
    d = os.path.join(tiny_runs, "lh_aloha")
    z = dict(np.load(os.path.join(d, "cache.npz")))
    cli.atomic_savez(os.path.join(d, "cache.npz"), emb=z["emb"] * 0, encoder_hash=np.array("0" * 16),
                     demos_hash=z["demos_hash"])
    assert cache.check_cache(tiny_runs, "lh_aloha") == "built from another encoder.pt"
    cache.ensure_cache(tiny_runs, "lh_aloha")
    assert "building it" in capsys.readouterr().out
    assert np.allclose(np.load(os.path.join(d, "cache.npz"))["emb"], z["emb"])


# Runs every bad-input case through the real command line (the file's `if __name__ == "__main__"` block,
# argv, argparse, cli.run_main) in ONE interpreter: a fresh one per case would cost ~2 s of imports
# each. Warnings are made to show every time and anything uncaught prints its traceback, as it would
# at the shell. Prints one JSON line per case: exit code and stderr.
CLI_DRIVER = r"""
import contextlib, io, json, runpy, sys, traceback, warnings
warnings.simplefilter("always")
sys.path.insert(0, sys.argv[1])
for argv in json.loads(sys.stdin.read()):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        sys.argv, code = argv, 0
        try:
            runpy.run_path(argv[0], run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else int(e.code is not None)
        except BaseException:
            traceback.print_exc()
            code = 1
    print(json.dumps([code, err.getvalue()]), flush=True)
"""


def run_cli_cases(cases):
    """[argv] -> [(exit code, stderr)], through CLI_DRIVER."""
    r = subprocess.run([sys.executable, "-c", CLI_DRIVER, HERE], input=json.dumps(cases), capture_output=True,
                       text=True, cwd=HERE, env={**os.environ, "OMP_NUM_THREADS": "1"})
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(results) == len(cases), r.stderr[-3000:]
    return results


def assert_one_line_error(code, stderr, needle, where=""):
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], \
        f"{where}: exit {code}, stderr: {stderr}"


def snapshot(folder):
    """{relative path: (sha1, size, mtime_ns)} of every file below folder: 'untouched' means equal."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            st = os.stat(p)
            digest = hashlib.sha1(open(p, "rb").read()).hexdigest()
            out[os.path.relpath(p, folder)] = (digest, st.st_size, st.st_mtime_ns)
    return out


def damage(path, how):
    b = bytearray(open(path, "rb").read())
    if how == "truncate":
        b = b[:len(b) // 2]
    else:  # flip one byte in the middle of the largest member's data (the tensors, the images), where the
        # zip's structure still parses; PITFALL: the file's middle byte may be record padding no CRC covers
        with zipfile.ZipFile(path) as zf:
            member = max(zf.infolist(), key=lambda i: i.compress_size)
        name_len, extra_len = struct.unpack("<HH", b[member.header_offset + 26:member.header_offset + 30])
        b[member.header_offset + 30 + name_len + extra_len + member.compress_size // 2] ^= 0xFF
    open(path, "wb").write(bytes(b))


@pytest.fixture(scope="module")
def bad_runs(tiny_runs, tmp_path_factory):
    """Copies of the tiny runs folder, each with one thing wrong (the fixture's own files stay intact)."""
    root = tmp_path_factory.mktemp("bad")
    src = os.path.join(tiny_runs, "lh_aloha")
    keep = ["demos.npz", "encoder.pt", "cache.npz", "head_h4_ptp_w16_l1_nh2_s0.pt"]

    def variant(name, files=keep):
        d = root / name / "lh_aloha"
        d.mkdir(parents=True)
        for f in files:
            shutil.copy2(os.path.join(src, f), d / f)
        return d
    variant("ok")
    variant("no_encoder", ["demos.npz"])
    damage(variant("enc_truncated") / "encoder.pt", "truncate")
    damage(variant("demos_flipped") / "demos.npz", "flip")
    d = variant("new_demos")                       # the demos changed after the encoder was trained
    z = dict(np.load(d / "demos.npz"))
    cli.atomic_savez(str(d / "demos.npz"), **{**z, "settings": np.array(str(z["settings"]) + " ")})
    d = variant("new_encoder")                     # the encoder changed after the head was trained
    ck = torch.load(d / "encoder.pt", weights_only=True)
    ck["encoder"]["proj.bias"] += 1.0
    cli.atomic_save(ck, str(d / "encoder.pt"))
    d = variant("renamed")                         # an h4 head copied over the default h16 head's name
    shutil.copy2(d / "head_h4_ptp_w16_l1_nh2_s0.pt", d / "head_h16_ptp_s0.pt")
    other = root / "other"
    other.mkdir()
    for how in ("truncate", "flip"):
        shutil.copy2(os.path.join(src, "head_h4_ptp_w16_l1_nh2_s0.pt"), other / f"head_{how}.pt")
        damage(str(other / f"head_{how}.pt"), how)
    ck = torch.load(os.path.join(src, "head_h4_ptp_w16_l1_nh2_s0.pt"), weights_only=True)
    ck["config"]["task"] = "lh_square"
    torch.save(ck, other / "head_lh_square.pt")
    (root / "a_file").write_text("a regular file: nothing can be created below it")
    return root


R = "{runs}"  # placeholders filled in by the test: the bad_runs variants, the extra files


BAD_INPUT = [  # (script, arguments, runs variant, words the one-line error must contain)
    ("data.py", "--task nope", "ok", "unknown --task 'nope'"),
    ("data.py", "--episodes 0", "ok", "--episodes must be between 1 and 10000"),
    ("data.py", "--image-size 8", "ok", "--image-size"),
    ("data.py", "--gif-size 0", "ok", "--gif-size"),
    ("data.py", "--runs {root}/a_file/runs", None, "cannot write to"),
    ("encoder.py", "--task nope", "ok", "unknown --task"),
    ("encoder.py", "--subsample 0", "ok", "--subsample must be >= 1"),
    ("encoder.py", "--subsample 100", "ok", "would all be padding; lower --subsample"),
    ("encoder.py", "--steps 0", "ok", "--steps must be >= 1"),
    ("encoder.py", "--emb-dim 0", "ok", "--emb-dim"),
    ("encoder.py", "--lr -1", "ok", "--lr"),
    ("encoder.py", "--device tpu", "ok", "--device must be cpu or cuda"),
    ("encoder.py", "--seed -1", "ok", "--seed must be >= 0"),
    ("encoder.py", "--resume", "ok", "no interrupted run"),
    ("encoder.py", "", "demos_flipped", "damaged"),
    ("encoder.py", "--runs {root}/a_file/runs", None, "cannot write to"),
    ("cache.py", "--task nope", "ok", "unknown --task"),
    ("cache.py", "--batch-size 0", "ok", "--batch-size"),
    ("cache.py", "", "no_encoder", "make it with: python encoder.py --task lh_aloha"),
    ("cache.py", "", "enc_truncated", "damaged"),
    ("cache.py", "", "new_demos", "trained on other demos"),
    ("cache.py", "", "demos_flipped", "damaged"),
    ("head.py", "--task nope", "ok", "unknown --task"),
    ("head.py", "--history 5", "ok", "not in the paper's table"),
    ("head.py", "--history 1", "ok", "--history must be >= 2"),
    ("head.py", "--history 4 --future -5", "ok", "--future"),
    ("head.py", "--history 4 --past-tokens 4", "ok", "--past-tokens must be between -1 and 3"),
    ("head.py", "--history 4 --subsample 0", "ok", "--subsample"),
    ("head.py", "--history 16 --subsample 20", "ok", "would all be padding; lower --subsample or --history"),
    ("head.py", "--history 4 --steps 0", "ok", "--steps"),
    ("head.py", "--history 4 --batch-size 0", "ok", "--batch-size"),
    ("head.py", "--history 4 --width 30", "ok", "multiple of --heads"),
    ("head.py", "--history 4 --name ../x", "ok", "--name"),
    ("head.py", "--history 4 --seed -1", "ok", "--seed must be >= 0"),
    ("head.py", "--history 4 --episodes -1", "ok", "--episodes must be >= 0"),
    ("head.py", "--history 4 --episodes 999", "ok", "--episodes 999: the demos hold only"),
    ("head.py", "--history 4 --resume", "ok", "no interrupted run"),
    ("head.py", "--task lh_square --history 4", "ok", "make them with: python data.py --task lh_square"),
    ("head.py", "--history 4", "no_encoder", "make it with: python encoder.py --task lh_aloha"),
    ("head.py", "--history 4", "new_demos", "trained on other demos"),
    ("head.py", "--history 4 --no-cache", "new_demos", "trained on other demos"),
    ("head.py", "--history 4", "enc_truncated", "damaged"),
    ("head.py", "--history 4 --runs {root}/a_file/runs", None, "not found"),
    ("infer.py", "--task nope", "ok", "unknown --task"),
    ("infer.py", "--samples 0", "ok", "--samples"),
    ("infer.py", "--episodes 0", "ok", "--episodes"),
    ("infer.py", "--chunk 0 --history 4 --head {runs}/lh_aloha/head_h4_ptp_w16_l1_nh2_s0.pt", "ok", "--chunk"),
    ("infer.py", "--chunk 18 --history 4 --head {runs}/lh_aloha/head_h4_ptp_w16_l1_nh2_s0.pt", "ok", "between 1 and 17"),
    ("infer.py", "--denoise-steps 0", "ok", "--denoise-steps"),
    ("infer.py", "--gifs -1", "ok", "--gifs"),
    ("infer.py", "--history 1", "ok", "--history"),
    ("infer.py", "--seed -1", "ok", "--seed must be >= 0"),
    ("infer.py", "--past-given --samples 3", "ok", "pass --samples 1, not --samples 3"),
    ("infer.py", "--action-noise 0.5", "ok", "--action-noise"),
    ("infer.py", "", "ok", "make it with: python head.py --task lh_aloha --history 16"),
    ("infer.py", "--head {root}/other/head_lh_square.pt", "ok", "a head for task 'lh_square', not --task 'lh_aloha'"),
    ("infer.py", "--history 2 --head {runs}/lh_aloha/head_h4_ptp_w16_l1_nh2_s0.pt", "ok", "--history 4, not --history 2"),
    ("infer.py", "", "renamed", "trained as 'h4_ptp_w16_l1_nh2_s0'"),
    ("infer.py", "--head {root}/other/head_truncate.pt", "ok", "damaged"),
    ("infer.py", "--head {root}/other/head_flip.pt", "ok", "damaged"),
    ("infer.py", "--head {runs}/lh_aloha/encoder.pt", "ok", "not a valid head checkpoint (it lacks model)"),
    ("infer.py", "--history 4 --head {runs}/lh_aloha/head_h4_ptp_w16_l1_nh2_s0.pt", "new_encoder", "another encoder"),
    ("infer.py", "--history 4 --head {runs}/lh_aloha/head_h4_ptp_w16_l1_nh2_s0.pt", "enc_truncated", "damaged"),
    ("predictability.py", "--episodes won", "ok", "argument --episodes: invalid choice: 'won'"),
    ("infer.py", "--select best", "ok", "argument --select: invalid choice: 'best'"),
    ("head.py", "--history four", "ok", "argument --history: invalid int value: 'four'"),
    ("head.py", "--histroy 4", "ok", "unrecognized arguments: --histroy 4; see "),
]


def test_bad_input_one_line_exit_2_nothing_touched(bad_runs):
    cases = []
    for script, args, variant, _ in BAD_INPUT:
        runs = str(bad_runs / variant) if variant else ""
        argv = [os.path.join(HERE, script)] + (["--runs", runs] if runs else [])
        argv += [a.format(runs=runs, root=bad_runs) for a in args.split()]
        if script in ("encoder.py", "head.py"):  # should a case wrongly train, keep it short
            argv += [a for flag, v in (("--steps", "2"), ("--batch-size", "4")) if flag not in args for a in (flag, v)]
        cases.append(argv)
    before = snapshot(bad_runs)
    for (script, args, variant, needle), (code, stderr) in zip(BAD_INPUT, run_cli_cases(cases)):
        assert_one_line_error(code, stderr, needle, f"{script} {args} [{variant}]")
    assert snapshot(bad_runs) == before  # no case wrote, deleted or touched a file


@contextlib.contextmanager
def unwritable(folder):
    """The folder made unwritable, for root too: chmod does not stop root, the immutable flag does."""
    if os.geteuid() != 0:
        os.chmod(folder, 0o555)
        undo = lambda: os.chmod(folder, 0o755)
    elif shutil.which("chattr") and subprocess.run(["chattr", "+i", folder], capture_output=True).returncode == 0:
        undo = lambda: subprocess.run(["chattr", "-i", folder], check=True)
    else:
        pytest.skip("cannot make a folder unwritable here (root without chattr); the a_file cases cover part")
    try:
        try:
            open(os.path.join(folder, "probe"), "w").close()
            os.remove(os.path.join(folder, "probe"))
            pytest.skip("this filesystem ignores the folder's write protection")
        except OSError:
            pass
        yield
    finally:
        undo()


def test_unwritable_runs_folder_fails_before_any_work(bad_runs, tmp_path):
    runs = str(tmp_path / "runs")
    shutil.copytree(bad_runs / "ok", runs)
    d = os.path.join(runs, "lh_aloha")
    cases = [["data.py", "--episodes", "1"], ["encoder.py", "--steps", "2"], ["cache.py"],
             ["head.py", "--history", "4", "--steps", "2"], ["infer.py", "--history", "4", "--episodes", "1", "--head",
              os.path.join(runs, "lh_aloha", "head_h4_ptp_w16_l1_nh2_s0.pt")]]
    before = snapshot(d)
    with unwritable(d):
        results = run_cli_cases([[os.path.join(HERE, c[0]), "--runs", runs] + c[1:] for c in cases])
    for c, (code, stderr) in zip(cases, results):
        assert_one_line_error(code, stderr, f"cannot write to {d}", c[0])
    assert snapshot(d) == before


def test_sigkill_during_save_keeps_the_previous_checkpoint(tmp_path):
    path = str(tmp_path / "head.pt")
    good, new = {"w": torch.zeros(300_000)}, {"w": torch.ones(300_000)}
    cli.atomic_save(good, path)
    buf = __import__("io").BytesIO()
    torch.save(new, buf)
    (tmp_path / "new.bin").write_bytes(buf.getvalue())
    # 1) killed for certain in the middle of writing: half the new file is on disk when the kill comes
    mid_write = ("import sys, time; sys.path.insert(0, sys.argv[1]); import cli\n"
                 "blob = open(sys.argv[3], 'rb').read()\n"
                 "def write(fh):\n"
                 "    fh.write(blob[:len(blob) // 2]); fh.flush(); print('half', flush=True); time.sleep(60)\n"
                 "cli._atomic_write(sys.argv[2], write)\n")
    p = subprocess.Popen([sys.executable, "-c", mid_write, HERE, path, str(tmp_path / "new.bin")],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "half"
    p.kill()
    p.wait()
    leftovers = [f for f in os.listdir(tmp_path) if f not in ("head.pt", "new.bin")]
    assert leftovers and all(f.startswith(".tmp_") for f in leftovers)  # the half file exists, under a temp name
    assert torch.equal(cli.load_torch(path, "head", "-")["w"], good["w"])
    # 2) a loop of real saves killed at an arbitrary moment: the file is one whole version or the other
    loop = ("import sys, torch; sys.path.insert(0, sys.argv[1]); import cli\n"
            "print('ready', flush=True)\n"
            "for i in range(10**6):\n"
            "    cli.atomic_save({'w': torch.full((300_000,), float(i % 2))}, sys.argv[2])\n")
    p = subprocess.Popen([sys.executable, "-c", loop, HERE, path], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    p.send_signal(signal.SIGKILL)
    p.wait()
    w = cli.load_torch(path, "head", "-")["w"]
    assert torch.equal(w, good["w"]) or torch.equal(w, new["w"])
    assert all(f.startswith(".tmp_") for f in os.listdir(tmp_path) if f not in ("head.pt", "new.bin"))


def sigint_at_call(monkeypatch, n, fn=None):
    """Patch policy.ptp_loss to deliver a real SIGINT (Ctrl-C) during its n-th call, or to call fn there."""
    real, calls = policy.ptp_loss, []

    def patched(*args):
        calls.append(1)
        if len(calls) == n:
            fn() if fn else signal.raise_signal(signal.SIGINT)
        return real(*args)
    monkeypatch.setattr(policy, "ptp_loss", patched)


def state_of(path, key):
    return torch.load(path, weights_only=True)[key]


def assert_same_weights(a, b):
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_head_interrupt_then_resume_is_bit_identical(tmp_path, monkeypatch):
    # with dropout, whose masks come from the global RNG: the resumable state must carry it too
    base = dict(history=4, steps=12, batch_size=16, log_every=3, width=16, layers=1, heads=2, dropout=0.1)
    runs_a, task = fake_runs(tmp_path / "a")
    head.main(head.Config(task=task, runs=runs_a, **base))                 # straight through
    straight = torch.load(f"{runs_a}/{task}/head_h4_ptp_w16_l1_nh2_do0.1_s0.pt", weights_only=True)

    runs_b, _ = fake_runs(tmp_path / "b")
    name = "head_h4_ptp_w16_l1_nh2_do0.1_s0"
    final, resume = f"{runs_b}/{task}/{name}.pt", f"{runs_b}/{task}/{name}.resume.pt"
    handler = signal.getsignal(signal.SIGINT)
    sigint_at_call(monkeypatch, 6)                                           # Ctrl-C during step 6
    with pytest.raises(cli.Interrupted, match="at step 6 of 12.*--resume"):
        head.main(head.Config(task=task, runs=runs_b, **base))
    monkeypatch.undo()
    assert os.path.exists(resume) and not os.path.exists(final)
    assert signal.getsignal(signal.SIGINT) is handler                        # Ctrl-C's handler was put back
    with pytest.raises(cli.UserError, match="holds an interrupted run"):   # a fresh run would lose it
        head.main(head.Config(task=task, runs=runs_b, **base))
    with pytest.raises(cli.UserError, match="other settings.*lr"):
        head.main(head.Config(task=task, runs=runs_b, **{**base, "lr": 2e-3}, resume=True))
    head.main(head.Config(task=task, runs=runs_b, **base, resume=True))
    resumed = torch.load(final, weights_only=True)
    assert not os.path.exists(resume)                                        # superseded by the final file
    assert_same_weights(straight["model"], resumed["model"])                 # the EMA weights, bit for bit
    assert [c[:2] for c in straight["curve"]] == [c[:2] for c in resumed["curve"]]

    # a hard crash (think SIGKILL) at step 7 loses only what followed the periodic save at step 4
    runs_c, _ = fake_runs(tmp_path / "c")
    def crash():
        raise RuntimeError("simulated crash")
    sigint_at_call(monkeypatch, 7, crash)
    with pytest.raises(RuntimeError):
        head.main(head.Config(task=task, runs=runs_c, **base, save_every=4))
    monkeypatch.undo()
    assert state_of(f"{runs_c}/{task}/{name}.resume.pt", "step") == 4
    head.main(head.Config(task=task, runs=runs_c, **base, save_every=4, resume=True))
    assert_same_weights(straight["model"], state_of(f"{runs_c}/{task}/{name}.pt", "model"))


def test_foreach_update_is_bit_identical_to_loops():
    """train.fit updates AdamW and the EMA with foreach kernels; the Python loops over the weight
    tensors it replaced must give the same weights bit for bit, or the README's tables would not re-run."""
    g = torch.Generator().manual_seed(0)
    To, H, E, A, N = 4, 8, 6, 3, 64
    feats, actions = torch.randn(N, E, generator=g), torch.rand(N, A, generator=g) * 2 - 1
    win = {"obs_idx": torch.randint(0, N, (N, To), generator=g), "act_idx": torch.randint(0, N, (N, H), generator=g),
           "act_pad_before": torch.zeros(N, H, dtype=torch.bool)}
    cfg = head.Config(steps=8, batch_size=16, warmup=2, log_every=2, save_every=0)
    out = {}
    for foreach in (True, False):
        torch.manual_seed(0)
        model = policy.Denoiser(policy.DenoiserConfig(E, A, To, H, 16, 1, 2, To - 1))
        start = {k: v.clone() for k, v in model.state_dict().items()}
        ema, curve, _ = train.fit(cfg, model, diffusion.DiffusionSchedule(), policy.ptp_loss, lambda oi: feats[oi],
                                  actions, win, foreach=foreach)
        out[foreach] = (model.state_dict(), ema.state_dict(), [c[1] for c in curve])
        assert not torch.equal(start["act_in.weight"], model.state_dict()["act_in.weight"])  # it did train
    assert_same_weights(out[True][0], out[False][0])   # the raw weights (AdamW)
    assert_same_weights(out[True][1], out[False][1])   # the EMA weights, the ones saved
    assert out[True][2] == out[False][2]


def test_encoder_interrupt_then_resume_is_bit_identical(tmp_path, monkeypatch):
    base = dict(steps=6, batch_size=4, emb_dim=8)   # fake_runs' 16-pixel frames: crops of 15, random in training
    runs_a, task = fake_runs(tmp_path / "a")
    encoder.main(encoder.Config(task=task, runs=runs_a, **base))
    runs_b, _ = fake_runs(tmp_path / "b")
    sigint_at_call(monkeypatch, 3)
    with pytest.raises(cli.Interrupted, match="at step 3 of 6"):
        encoder.main(encoder.Config(task=task, runs=runs_b, **base))
    monkeypatch.undo()
    encoder.main(encoder.Config(task=task, runs=runs_b, **base, resume=True))
    # equal weights need the crop generator restored too: other crops, other gradients
    assert_same_weights(state_of(f"{runs_a}/{task}/encoder.pt", "encoder"),
                        state_of(f"{runs_b}/{task}/encoder.pt", "encoder"))
    assert not os.path.exists(f"{runs_b}/{task}/encoder.resume.pt")
    # the one thing a seed does not pin: the thread count orders the float sums, so the checkpoint records it
    assert torch.load(f"{runs_b}/{task}/encoder.pt", weights_only=False)["torch_threads"] == torch.get_num_threads()


def test_nan_loss_stops_and_keeps_the_good_checkpoint(tmp_path, monkeypatch):
    runs, task = fake_runs(tmp_path)
    cfg = head.Config(task=task, runs=runs, history=4, steps=6, batch_size=16, width=16, layers=1, heads=2,
                      save_every=2)
    head.main(cfg)
    path = f"{runs}/{task}/head_h4_ptp_w16_l1_nh2_s0.pt"
    before = snapshot(f"{runs}/{task}")
    real = policy.ptp_loss
    calls = []

    def nan_at_5(*args):
        calls.append(1)
        return real(*args) * (float("nan") if len(calls) == 5 else 1.0)
    monkeypatch.setattr(policy, "ptp_loss", nan_at_5)
    with pytest.raises(cli.UserError, match="diverged at step 5"):
        head.main(cfg)
    after = snapshot(f"{runs}/{task}")
    assert after[os.path.basename(path)] == before[os.path.basename(path)]  # the good head, untouched
    resume = torch.load(f"{runs}/{task}/head_h4_ptp_w16_l1_nh2_s0.resume.pt", weights_only=True)
    assert resume["step"] == 4 and all(v.isfinite().all() for v in resume["model"].values())  # last good state


def test_same_seed_same_head_weights(tmp_path):
    base = dict(history=4, steps=5, batch_size=16, width=16, layers=1, heads=2)
    weights = []
    for run, seed in (("a", 0), ("b", 0), ("c", 1)):
        runs, task = fake_runs(tmp_path / run)
        head.main(head.Config(task=task, runs=runs, seed=seed, **base))
        weights.append(state_of(f"{runs}/{task}/head_h4_ptp_w16_l1_nh2_s{seed}.pt", "model"))
    assert_same_weights(weights[0], weights[1])
    assert not all(torch.equal(weights[0][k], weights[2][k]) for k in weights[0])


def test_ctrl_c_through_the_cli_saves_a_resumable_state(bad_runs, tmp_path):
    runs = str(tmp_path / "runs")
    shutil.copytree(bad_runs / "ok", runs)
    d = os.path.join(runs, "lh_aloha")
    before = snapshot(d)
    p = subprocess.Popen([sys.executable, os.path.join(HERE, "head.py"), "--runs", runs, "--history", "4",
                          "--steps", "100000", "--batch-size", "4", "--log-every", "5", *TINY_HEAD], cwd=HERE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"})
    for line in p.stdout:  # wait until training really runs
        if line.startswith("step"):
            break
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    last = err.replace("\r", "\n").strip().splitlines()[-1]
    assert p.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert last.startswith("error: interrupted at step") and "--resume" in last
    st = cli.load_torch(os.path.join(d, "head_h4_ptp_w16_l1_nh2_s0.resume.pt"), "resume", "-")
    assert st["step"] >= 5 and st["config"]["steps"] == 100000
    assert snapshot(d)["head_h4_ptp_w16_l1_nh2_s0.pt"] == before["head_h4_ptp_w16_l1_nh2_s0.pt"]   # the finished head, untouched


def test_eval_names_keep_results_apart():
    """Every flag that changes an evaluation's result changes its file name: a 200-episode run or a random-pick
    control never overwrites the default 50-episode eval that experiments.py and the report read."""
    base = infer.Config(task="lh_aloha")
    changes = [{}, {"episodes": 200}, {"select": "random"}, {"chunk": 1}, {"seed": 1}, {"corrupt_history": "shuffle"},
               {"method": "ddim"}, {"method": "ddim", "denoise_steps": 20}, {"samples": 1}]
    stems = [infer.output_stem(replace(base, **kw), "h16_ptp_s0") for kw in changes]
    assert len(set(stems)) == len(changes)
    assert stems[0] == os.path.join("runs", "lh_aloha", "eval_h16_ptp_s0_5")
    assert stems[1].endswith("eval_h16_ptp_s0_5_n200")
    assert stems[6].endswith("eval_h16_ptp_s0_5_ddim10") and stems[7].endswith("eval_h16_ptp_s0_5_ddim20")
    # DDPM runs all T steps whatever --denoise-steps says: the same result, so the same file
    assert infer.output_stem(replace(base, denoise_steps=20), "h16_ptp_s0") == stems[0]


def test_eval_records_what_it_evaluated(tiny_runs):
    d = os.path.join(tiny_runs, "lh_aloha")
    ev = json.load(open(os.path.join(d, "eval_h4_ptp_w16_l1_nh2_s0_3_n2.json")))
    assert ev["head_hash"] == cli.file_hash(os.path.join(d, "head_h4_ptp_w16_l1_nh2_s0.pt"))
    assert ev["encoder_hash"] == cli.file_hash(os.path.join(d, "encoder.pt"))
    assert ev["rollouts_hash"] == cli.file_hash(os.path.join(d, "eval_h4_ptp_w16_l1_nh2_s0_3_n2.npz"))


def test_damaged_cache_is_rebuilt(tmp_path, bad_runs, capsys):
    runs = str(tmp_path / "runs")
    shutil.copytree(bad_runs / "ok", runs)
    path = os.path.join(runs, "lh_aloha", "cache.npz")
    good = np.load(path)["emb"]
    damage(path, "flip")
    assert cache.check_cache(runs, "lh_aloha").startswith("unreadable")
    cache.ensure_cache(runs, "lh_aloha")
    assert "unreadable" in capsys.readouterr().out and np.array_equal(np.load(path)["emb"], good)


# ==============================================================================================
# variants.py: our diagnostics and variants, and the seam that hooks them into the core
# ==============================================================================================
@pytest.mark.parametrize("zero_unsupervised", [False, True])
def test_no_ptp_past_inputs_as_the_papers_code(zero_unsupervised):
    """The paper's no-PTP feeds the noised TRUE past actions to its unsupervised past tokens (so they change
    the loss through attention); the zeroed-input variant gives them no input (so they cannot)."""
    model = small_model(c=0, zero_unsupervised=zero_unsupervised)
    sched, g = diffusion.DiffusionSchedule(), torch.Generator().manual_seed(6)
    obs, act = torch.randn(3, 4, 6, generator=g), torch.rand(3, 8, 2, generator=g) * 2 - 1
    no_pad = torch.zeros(3, 8, dtype=torch.bool)
    loss = lambda a: policy.ptp_loss(model, sched, obs, a, no_pad, torch.Generator().manual_seed(9))
    changed = act.clone()
    changed[:, :3] = -act[:, :3]  # the 3 past tokens are unsupervised with c = 0
    assert torch.equal(loss(changed), loss(act)) == zero_unsupervised
    cand = sample(model, obs, 2, torch.Generator().manual_seed(0), "ddim")  # (3, 2, 8, 2)
    assert cand[:, :, :3].isnan().all() and cand[:, :, 3:].isfinite().all()  # never trained: not returned
    raw = sample(model, obs, 2, torch.Generator().manual_seed(0), "ddim", keep_untrained=True)
    assert raw[:, :, :3].isfinite().all() != zero_unsupervised  # what the reverse process put there, if anything
    assert torch.equal(raw[:, :, 3:], cand[:, :, 3:])


def test_past_given_closes_the_gap_only_where_the_past_is_read():
    """infer.py --past-given: the paper's no-PTP head's current tokens change with the given past; a head
    whose past gets no input (zeroed) samples exactly as without it, from the same noise."""
    obs = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(1))
    given = torch.rand(3, 3, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    for zero in (False, True):
        model = small_model(c=0, zero_unsupervised=zero)
        a, b = (sample(model, obs, 2, [torch.Generator().manual_seed(n) for n in range(3)], "ddim", past_given=p)
                for p in (None, given))
        assert torch.equal(a[:, :, 3:], b[:, :, 3:]) == zero


def test_hidden_past_features_reach_no_token_and_the_current_frame_keeps_them():
    """hidden_past = (lo, hi) (head.py --hide-past-proprio): features lo:hi of the past observation tokens
    change no output at all; the same features of the current token, or another feature of a past
    token, still do."""
    To, lo, hi = 4, 4, 6
    obs = torch.randn(3, To, 6, generator=torch.Generator().manual_seed(1))
    noisy, t = torch.randn(3, 8, 2, generator=torch.Generator().manual_seed(2)), torch.tensor([5, 50, 99])
    model = small_model(To=To, hidden_past=(lo, hi))
    out = lambda o: model(noisy, t, model.encode_obs(o))  # (3, H, A)
    for token, feats, reaches in ((0, slice(lo, hi), False), (To - 2, slice(lo, hi), False),
                                  (To - 1, slice(lo, hi), True), (0, slice(0, lo), True)):
        moved = obs.clone()
        moved[:, token, feats] += 1.0
        assert ((out(moved) - out(obs)).abs().max() > 1e-4) == reaches, (token, feats)
    assert head.variant_name(replace(head.Config(history=16, future=16, past_tokens=0),
                                     hide_past_proprio=True)) == "h16_noptp_hideprop_s0"


def test_corrupt_history_shuffle_and_truncate():
    ct = torch.tensor([0, 0, 3, 6, 9])                                   # To=5, s=3, t=9: one slot before the start
    valid = torch.tensor([[False, True, True, True]])
    seen, v = variants.corrupt(ct, valid, "none", 3, [torch.Generator().manual_seed(0)])
    assert torch.equal(seen[0], ct) and torch.equal(v, valid)
    seen, v = variants.corrupt(ct, valid, "shuffle", 3, [torch.Generator().manual_seed(0)])
    assert seen[0, -1] == 9 and seen[0, 0] == 0 and sorted(seen[0, 1:4].tolist()) == [0, 3, 6]
    assert torch.equal(v, valid)
    seen, v = variants.corrupt(ct, valid, "truncate", 3, [torch.Generator().manual_seed(0)])
    assert seen[0].tolist() == [6, 6, 6, 6, 9] and v[0].tolist() == [False, False, False, True]


def test_hide_past_proprio_hides_the_proprio_columns_and_nothing_else(tmp_path):
    """--hide-past-proprio names the proprio's columns of an observation token: after the E embedding
    features, before the actions that --past-actions appends."""
    runs, task = fake_runs(tmp_path)
    head.main(head.Config(task=task, runs=runs, history=4, steps=2, batch_size=4, width=16, layers=1, heads=2,
                          past_actions=True, hide_past_proprio=True))
    _, _, ckpt = head.load_head(f"{runs}/{task}/head_h4_ptp_pa_hideprop_w16_l1_nh2_s0.pt")
    assert tuple(ckpt["model_config"]["hidden_past"]) == (8, 8 + 2)      # E = 8, P = 2, then A = 3


def test_nuisance_features_are_the_episodes_own_and_agree_in_training_and_rollouts():
    """variants.episode_nuisance: a function of the episode's seed alone, whatever the length asked for (a demo's L
    rows are a rollout's first L), unit scale, smooth over steps, and another seed gives another signal."""
    a, b = variants.episode_nuisance(5, 40, 64), variants.episode_nuisance(5, 200, 64)
    assert a.dtype == np.float32 and np.array_equal(a, b[:40])
    assert not np.allclose(a, variants.episode_nuisance(6, 40, 64))
    assert 0.7 < b.std() < 1.3 and abs(b.mean()) < 0.2
    assert np.corrcoef(b[1:].ravel(), b[:-1].ravel())[0, 1] > 0.8      # smooth: a step changes it a little
    flat = variants.nuisance_frames([3, 9], [30, 50], 4)                  # two episodes, 30 and 20 frames
    assert np.array_equal(flat[:30], variants.episode_nuisance(3, 30, 4))
    assert np.array_equal(flat[30:], variants.episode_nuisance(9, 20, 4))
    assert variants.nuisance_frames([3, 9], [30, 50], 0).shape == (50, 0)


def test_nuisance_head_reads_them_between_the_embedding_and_the_proprio(tmp_path, monkeypatch):
    """--nuisance n: each frame's features are (E, n, P), the n from the frame's episode seed; the proprio stays
    last, so --hide-past-proprio still names its columns."""
    runs, task = fake_runs(tmp_path, n_episodes=6, L=30)
    seen, real_fit = {}, train.fit
    monkeypatch.setattr(train, "fit", lambda cfg, model, sched, loss_fn, obs_fn, *a, **kw: (
        seen.update(obs_fn=obs_fn), real_fit(cfg, model, sched, loss_fn, obs_fn, *a, **kw))[1])
    head.main(head.Config(task=task, runs=runs, history=4, steps=2, batch_size=4, width=16, layers=1, heads=2,
                          nuisance=5, hide_past_proprio=True))
    _, _, ckpt = head.load_head(f"{runs}/{task}/head_h4_ptp_hideprop_w16_l1_nh2_nz5_s0.pt")
    assert ckpt["model_config"]["obs_dim"] == 8 + 5 + 2 and tuple(ckpt["model_config"]["hidden_past"]) == (13, 15)
    seeds = data.load_demos(os.path.join(runs, task, "demos.npz"))["seeds"]
    rows = seen["obs_fn"](torch.tensor([[31, 32, 33, 34]]))[0, :, 8:13]  # frames 1..4 of episode 1
    assert torch.equal(rows, torch.from_numpy(variants.episode_nuisance(int(seeds[1]), 5, 5)[1:5]))


def test_nuisance_head_evaluates(tiny_runs):
    head.main(head.Config(task="lh_aloha", runs=tiny_runs, history=4, steps=2, batch_size=8, nuisance=6,
                          width=16, layers=1, heads=2))
    path = os.path.join(tiny_runs, "lh_aloha", "head_h4_ptp_w16_l1_nh2_nz6_s0.pt")
    res = infer.evaluate(infer.Config(task="lh_aloha", runs=tiny_runs, head=path, episodes=1, samples=2, gifs=0,
                                      method="ddim", denoise_steps=2), quiet=True)
    assert res["head_config"]["nuisance"] == 6 and len(res["episodes"]) == 1


def test_old_model_configs_load_through_the_seam():
    """A head's model_config keeps the keys it always held (obs_mask, zero_unsupervised, hidden_past): with every
    variant off it rebuilds the paper's plain Denoiser, with one on a VariantDenoiser of the same weights' names."""
    core = policy.DenoiserConfig(6, 2, 4, 8, 16, 1, 2, 0)
    old = {**asdict(core), "obs_mask": True, "zero_unsupervised": False, "hidden_past": []}
    plain = variants.build_denoiser(old)
    assert type(plain) is policy.Denoiser and type(variants.build_denoiser(asdict(core))) is policy.Denoiser
    for key, value in (("obs_mask", False), ("zero_unsupervised", True), ("hidden_past", [4, 6])):
        m = variants.build_denoiser({**old, key: value})
        assert isinstance(m, variants.VariantDenoiser) and m.state_dict().keys() == plain.state_dict().keys()
        assert m.load_state_dict(plain.state_dict()) is not None and getattr(m.cfg, key) == (
            tuple(value) if key == "hidden_past" else value)
    assert set(asdict(variants.VariantConfig(**asdict(core)))) == set(old)  # what head.py saves: the old keys


def test_flags_keep_their_names_and_defaults_and_the_core_names_no_variant():
    """head.Config and infer.Config list our variants' flags under their old names and defaults; policy.py,
    diffusion.py, head.py and infer.py name a variant only on a line that calls the seam."""
    for cls, ours in ((head.Config, variants.HeadVariants), (infer.Config, variants.EvalVariants)):
        have = {f.name: f.default for f in fields(cls)}
        assert all(have[f.name] == f.default for f in fields(ours))
    assert {f.name for f in fields(variants.HeadVariants)} == {"no_obs_mask", "zero_unsupervised",
                                                               "hide_past_proprio", "nuisance"}
    assert {f.name for f in fields(variants.EvalVariants)} == {"corrupt_history", "past_given", "action_noise",
                                                               "branch_at", "branch_candidate"}
    names = ("hide_past_proprio", "hidden_past", "nuisance", "past_given", "keep_untrained", "zero_unsupervised",
             "corrupt_history", "obs_mask", "action_noise", "plan_change", "branch(", "branch_")
    for path in ("policy.py", "diffusion.py", "head.py", "infer.py"):
        for k, line in enumerate(open(os.path.join(HERE, path)), 1):
            assert not any(n in line for n in names) or "variants." in line, f"{path}:{k}: {line.strip()}"


# ==============================================================================================
# pinned numbers: short runs whose outputs the committed results were made with
# ==============================================================================================
PIN_HEADS = {  # name -> head.Config flags: the paper's options and our variants, each trained 3 steps
    "ptp": {}, "noptp": dict(past_tokens=0), "hideprop": dict(hide_past_proprio=True), "nuisance": dict(nuisance=3),
    "past_actions": dict(past_actions=True), "zeroin": dict(past_tokens=0, zero_unsupervised=True),
    "nomask": dict(no_obs_mask=True), "reg": dict(regression=True)}


PIN_EVALS = {  # name -> (head, infer.Config flags): one 16-step episode each
    "ptp_b3": ("ptp", dict(samples=3)), "ptp_b3_random": ("ptp", dict(samples=3, select="random")),
    "ptp_b3_ddim": ("ptp", dict(samples=3, method="ddim", denoise_steps=3)),
    "ptp_shuffle": ("ptp", dict(samples=3, corrupt_history="shuffle", method="ddim", denoise_steps=3)),
    "ptp_truncate": ("ptp", dict(samples=1, corrupt_history="truncate", method="ddim", denoise_steps=3)),
    "noptp_given": ("noptp", dict(samples=1, past_given=True, method="ddim", denoise_steps=3)),
    "noptp_b3": ("noptp", dict(samples=3, method="ddim", denoise_steps=3)),
    "hideprop": ("hideprop", dict(samples=3, method="ddim", denoise_steps=3)),
    "nuisance": ("nuisance", dict(samples=3, method="ddim", denoise_steps=3)),
    "past_actions": ("past_actions", dict(samples=3, method="ddim", denoise_steps=3)),
    "zeroin": ("zeroin", dict(samples=2, method="ddim", denoise_steps=3)),
    "nomask": ("nomask", dict(samples=3, method="ddim", denoise_steps=3)),
    "reg": ("reg", dict(samples=3))}


def pinned_runs(tmp_path, monkeypatch):
    """Train every PIN_HEADS head on random lh_aloha-shaped demos, roll each PIN_EVALS evaluation out for 16
    steps -> {name: numbers}: the training losses, the executed actions' sums and first values."""
    runs, task = fake_runs(tmp_path, task="lh_aloha", n_episodes=4, L=30, A=8, P=8)
    monkeypatch.setattr(envs.LhAloha, "max_steps", 16)
    got, paths = {}, {}
    for name, kw in PIN_HEADS.items():
        cfg = head.Config(task=task, runs=runs, history=4, subsample=2, steps=3, batch_size=8, log_every=1, width=16,
                          layers=1, heads=2, name=f"pin_{name}", **kw)
        head.main(cfg)
        paths[name] = f"{runs}/{task}/head_pin_{name}.pt"
        ckpt = torch.load(paths[name], weights_only=True)
        got["loss_" + name] = [loss for _, loss, _ in ckpt["curve"]] + [sum(float(v.abs().sum()) for v in
                                                                            ckpt["model"].values())]
    for name, (h, kw) in PIN_EVALS.items():
        cfg = infer.Config(task=task, runs=runs, head=paths[h], episodes=2, gifs=0, **kw)
        res = infer.evaluate(cfg, quiet=True)
        with np.load(infer.output_stem(cfg, f"pin_{h}") + ".npz") as z:
            act = z["action"]  # (2 x 16, A): the executed actions
        got["eval_" + name] = [float(act.sum()), float((act * np.arange(act.size).reshape(act.shape)).sum() / act.size),
                               *map(float, act[[0, 5, 17, 31], [0, 3, 7, 2]]),
                               *[r["steps"] for r in res["episodes"]], *[r["success"] for r in res["episodes"]]]
    return got


def pinned_sampling():
    """Direct sampling calls of small untrained denoisers, each variant and diagnostic -> {name: numbers}."""
    from repro import mechanism
    obs, valid = torch.randn(3, 4, 6, generator=torch.Generator().manual_seed(1)), torch.ones(3, 3, dtype=torch.bool)
    valid[0, :2] = False  # query 0 starts an episode
    given = torch.randn(3, 3, 2, generator=torch.Generator().manual_seed(2)).clamp(-1, 1)
    models = {"ptp": small_model(), "noptp": small_model(c=0), "zeroin": small_model(c=0, zero_unsupervised=True),
              "hidden": small_model(hidden_past=(4, 6)), "nomask": small_model(obs_mask=False)}
    fingerprint = lambda x: [float(x.nansum()), float((x.nan_to_num() * torch.arange(x.numel()).view(x.shape)).sum()
                                                      / x.numel()), int(x.isnan().sum())]
    got = {}
    for name, m in models.items():
        for method in ("ddpm", "ddim"):
            x = sample(m, obs, 2, torch.Generator().manual_seed(0), method, 4, past_valid=valid)
            got[f"{name}_{method}"] = fingerprint(x)
    sched, g = diffusion.DiffusionSchedule(), lambda: torch.Generator().manual_seed(0)
    got["noptp_kept"] = fingerprint(sample(models["noptp"], obs, 2, g(), "ddpm", past_valid=valid,
                                           keep_untrained=True))
    got["noptp_given"] = fingerprint(sample(models["noptp"], obs, 1, g(), "ddim", 4, past_valid=valid, past_given=given))
    got["noptp_given_gens"] = fingerprint(sample(models["noptp"], obs, 1, [g(), g(), g()], "ddpm", past_valid=valid,
                                                 past_given=given))
    true, hv = torch.randn(3, 8, 2, generator=g()).clamp(-1, 1), torch.ones(3, 8, dtype=torch.bool)
    for name in ("ptp", "noptp", "zeroin", "hidden"):
        got["reliance_" + name] = [mechanism.reliance(models[name], sched, obs, true, hv, g())]
    loss_g = torch.Generator().manual_seed(3)
    pad = torch.zeros(3, 8, dtype=torch.bool)
    pad[0, :2] = True
    got["losses"] = [float(policy.ptp_loss(m, sched, obs, true, pad, loss_g).detach()) for m in models.values()]
    return got


PINNED = {
    'loss_ptp': [1.2865129709243774, 1.1528795957565308, 0.9881971478462219, 815.611798916012],
    'loss_noptp': [1.2840741872787476, 1.172376275062561, 0.9650962948799133, 815.7412947677076],
    'loss_hideprop': [1.2882342338562012, 1.1528805494308472, 0.9863631129264832, 815.5561549216509],
    'loss_nuisance': [1.5411404371261597, 1.3238492012023926, 1.1512322425842285, 819.0446875318885],
    'loss_past_actions': [1.2149455547332764, 1.1007835865020752, 0.9549591541290283, 824.4336717277765],
    'loss_zeroin': [1.2722249031066895, 1.1566239595413208, 0.9522451758384705, 815.9221743755043],
    'loss_nomask': [1.2862200736999512, 1.1530953645706177, 0.9873958230018616, 815.6007904037833],
    'loss_reg': [0.42791640758514404, 0.35228297114372253, 0.3472265899181366, 814.6057365164161],
    'eval_ptp_b3': [150.24676513671875, 77.5835518091917, -1.9567298889160156, 2.7941246032714844, -0.9155703783035278, 0.9276620149612427, 16, 16, False, False],
    'eval_ptp_b3_random': [83.67988586425781, 28.78353922232054, 2.988239288330078, -1.6750743389129639, -0.534602165222168, -1.8261219263076782, 16, 16, False, False],
    'eval_ptp_b3_ddim': [192.20407104492188, 109.57848058408126, -1.9567298889160156, -1.7439136505126953, -1.982594609260559, 2.951772689819336, 16, 16, False, False],
    'eval_ptp_shuffle': [192.20401000976562, 109.57833013543859, -1.9567298889160156, -1.7439136505126953, -1.982594609260559, 2.9517626762390137, 16, 16, False, False],
    'eval_ptp_truncate': [132.8358612060547, 79.04123193910345, -1.9567298889160156, -1.7439136505126953, -1.982594609260559, 2.9936842918395996, 16, 16, False, False],
    'eval_noptp_given': [171.0677947998047, 103.29125651530921, -1.9567298889160156, -1.7457751035690308, -1.982594609260559, 2.9936842918395996, 16, 16, False, False],
    'eval_noptp_b3': [164.26373291015625, 78.181408689823, -1.9567298889160156, -1.7457751035690308, -1.982594609260559, -1.935076355934143, 16, 16, False, False],
    'eval_hideprop': [192.301513671875, 109.64076917152852, -1.9567298889160156, -1.7502877712249756, -1.982594609260559, 2.9563040733337402, 16, 16, False, False],
    'eval_nuisance': [163.09576416015625, 83.14355211821385, -1.9567298889160156, 2.9652462005615234, 2.974027633666992, -1.9894994497299194, 16, 16, False, False],
    'eval_past_actions': [142.01519775390625, 54.36792951170355, -1.9567298889160156, 2.9652462005615234, -1.982594609260559, -1.9894994497299194, 16, 16, False, False],
    'eval_zeroin': [154.88095092773438, 81.7007550848648, -1.9567298889160156, -1.9218446016311646, -1.982594609260559, 2.9936842918395996, 16, 16, False, False],
    'eval_nomask': [192.2110595703125, 109.57983614644036, -1.9567298889160156, -1.7446677684783936, -1.982594609260559, 2.950674533843994, 16, 16, False, False],
    'eval_reg': [101.96481323242188, 51.31104442058131, 0.8218870162963867, 0.46259939670562744, 0.9547935724258423, 0.18461143970489502, 16, 16, False, False],
}


PINNED_SAMPLING = {
    'ptp_ddpm': [-21.742019653320312, -8.886326789855957, 8],
    'ptp_ddim': [-7.6629109382629395, -4.251117706298828, 8],
    'noptp_ddpm': [-16.943756103515625, -7.291707992553711, 36],
    'noptp_ddim': [-3.8357176780700684, -1.8072853088378906, 36],
    'zeroin_ddpm': [-18.48941421508789, -8.322000503540039, 36],
    'zeroin_ddim': [-5.898295879364014, -2.851618528366089, 36],
    'hidden_ddpm': [-22.294170379638672, -9.111034393310547, 8],
    'hidden_ddim': [-9.711875915527344, -4.775692462921143, 8],
    'nomask_ddpm': [-22.091842651367188, -8.7890043258667, 8],
    'nomask_ddim': [-8.985011100769043, -4.947844982147217, 8],
    'noptp_kept': [-21.742019653320312, -8.886326789855957, 8],
    'noptp_given': [-1.6595144271850586, 0.3754153251647949, 18],
    'noptp_given_gens': [4.756080627441406, 3.9054763317108154, 18],
    'reliance_ptp': [1.0241104371167191],
    'reliance_noptp': [1.0241104371167191],
    'reliance_zeroin': [1.0],
    'reliance_hidden': [1.0223430338246717],
    'losses': [0.5867652297019958, 0.9221013188362122, 0.6166332364082336, 1.112321138381958, 1.1344605684280396],
}


def test_pinned_numbers_of_the_committed_results(tmp_path, monkeypatch):
    """The heads and evaluations the committed results were made with give, to 1e-5 (a sum, to float32's 1e-6 of
    itself: AVX2 and AVX-512 kernels round it differently), the numbers they gave then: a refactor that changes a
    loss, a drawn candidate or a pick fails here."""
    got = pinned_runs(tmp_path, monkeypatch)
    assert got.keys() == PINNED.keys()
    for k in PINNED:
        assert np.allclose(got[k], PINNED[k], rtol=1e-6, atol=1e-5), (k, got[k], PINNED[k])


def test_pinned_numbers_of_sampling_and_its_diagnostics():
    got = pinned_sampling()
    assert got.keys() == PINNED_SAMPLING.keys()
    for k in PINNED_SAMPLING:
        assert np.allclose(got[k], PINNED_SAMPLING[k], rtol=0, atol=1e-5), (k, got[k], PINNED_SAMPLING[k])


# ==============================================================================================
# --device: every tensor a stage makes lands on the device it was given (no GPU needed to check it)
# ==============================================================================================
STAGE_FILES = {os.path.join(os.path.dirname(os.path.abspath(__file__)), f) for f in (
    "cache.py", "cli.py", "data.py", "diffusion.py", "encoder.py", "head.py", "infer.py", "policy.py",
    "predictability.py", "train.py", "variants.py")}


class DefaultDeviceElsewhere(TorchFunctionMode):
    """As if the default device were not the chosen one, which is what --device cuda does: every tensor that
    a stage file creates WITHOUT naming its device (torch.zeros, arange, randn, tensor, as_tensor, ...) is
    created on "meta" instead, while the stage runs with device "cpu". Such a tensor then fails the first op
    that mixes it with the stage's tensors, as a CPU tensor would next to CUDA ones, and its place is
    recorded in .sent. Exempt: torch's own code, and tensors made while an nn.Module is built (its
    .to(device) moves them)."""

    def __init__(self):
        super().__init__()
        self.sent, self.factories = [], _device_constructors()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        if func in self.factories and kwargs.get("device") is None and not (args and torch.is_tensor(args[0])):
            caller = sys._getframe(1)  # the code that called the factory (it is a C function: no frame between)
            if caller.f_code.co_filename in STAGE_FILES and not self.building_a_module(caller):
                kwargs["device"] = "meta"
                self.sent.append(f"{os.path.basename(caller.f_code.co_filename)}:{caller.f_lineno} "
                                 f"({caller.f_code.co_name}: torch.{func.__name__})")
        return func(*args, **kwargs)

    @staticmethod
    def building_a_module(frame):
        while frame is not None:
            if frame.f_code.co_name == "__init__" and isinstance(frame.f_locals.get("self"), torch.nn.Module):
                return True
            frame = frame.f_back
        return False


def test_the_device_check_catches_a_tensor_made_on_the_default_device():
    """The check itself: a stage file's tensor made without a device is caught (token_loss_mask's, called
    outside the module that holds it as a buffer), the same call while a module is built is not, and neither
    are the test's own tensors nor one that names its device (sinusoidal's). Not run here, as its first call
    costs 1.5 s: a meta tensor in an op with CPU ones raises "Tensor on device meta is not on the expected
    device cpu!", as a CPU tensor does among CUDA ones."""
    with DefaultDeviceElsewhere() as mode:
        assert policy.sinusoidal(torch.arange(4), 8).device.type == "cpu"
        assert policy.token_loss_mask(2, 1, 1).device.type == "meta"
        assert policy.Denoiser(policy.DenoiserConfig(4, 2, 2, 3, 8, 1, 2)).supervised.device.type == "cpu"
    assert mode.sent == ["policy.py:52 (token_loss_mask: torch.zeros)"]


class FakeEnv:
    """What infer.rollout needs of an environment (envs.py's interface), without a simulator: short episodes."""
    max_steps, success = 7, False

    def __init__(self, S, P):
        self.S, self.P, self.t = S, P, 0

    def _obs(self):
        g = np.random.default_rng(self.t)
        return {"image": g.integers(0, 255, (self.S, self.S, 3), dtype=np.uint8),
                "proprio": g.standard_normal(self.P).astype(np.float32)}

    def reset(self, seed=None):
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        assert action.shape == (3,) and np.isfinite(action).all()
        self.t += 1
        return self._obs(), 0.0, False, self.t >= self.max_steps, {"success": False}

    def render(self, size):
        return np.zeros((size, size, 3), np.uint8)

    def outcome(self):
        return "fake"

    def route(self):
        return None


def test_every_stage_creates_its_tensors_on_the_chosen_device(tmp_path, monkeypatch):
    """Each stage's own code (encoder.main, the cache, head.main with each feature path, train.fit with a
    resumable save and a resume, infer's rollout with every selection, sampler and diagnostic) names the device
    of every tensor it makes. No GPU here: DefaultDeviceElsewhere stands for one."""
    runs, task = fake_runs(tmp_path)
    small = dict(task=task, runs=runs, steps=2, batch_size=4)
    tiny = dict(small, history=4, width=16, layers=1, heads=2, log_every=1)
    with DefaultDeviceElsewhere() as mode:
        encoder.main(encoder.Config(**small, emb_dim=8, save_every=1, device="cpu"))  # stage 1 (its own demos)
        for kw in (dict(save_every=1), dict(no_cache=True, regression=True), dict(past_actions=True, nuisance=2),
                   dict(past_tokens=0, zero_unsupervised=True, hide_past_proprio=True, no_obs_mask=True)):
            head.main(head.Config(**tiny, **kw, device="cpu"))          # stage 3; the first builds stage 2's cache
        assert os.path.exists(cache.cache_path(runs, task))
        with monkeypatch.context() as m:                                # a run that stops after its save at step 2
            m.setattr(train, "save_final", lambda *a: None)
            head.main(head.Config(**{**tiny, "steps": 3}, save_every=2, seed=1, device="cpu"))
        head.main(head.Config(**{**tiny, "steps": 3}, save_every=2, seed=1, device="cpu", resume=True))
        for name, kw in [("h4_ptp_w16_l1_nh2_s0", dict(method="ddim", denoise_steps=2)),
                         ("h4_ptp_w16_l1_nh2_s0", dict(select="random", corrupt_history="shuffle")),  # DDPM
                         ("h4_reg_ptp_w16_l1_nh2_s0_nocache", dict(corrupt_history="truncate")),
                         ("h4_ptp_pa_w16_l1_nh2_nz2_s0", dict(method="ddim", denoise_steps=1)),
                         ("h4_noptp_nomask_zeroin_hideprop_w16_l1_nh2_s0", dict(samples=1, past_given=True,
                                                                                method="ddim", denoise_steps=1))]:
            cfg = infer.Config(task=task, runs=runs, head=os.path.join(runs, task, f"head_{name}.pt"), episodes=2,
                               samples=kw.pop("samples", 2), chunk=3, gifs=1, gif_size=16, device="cpu", **kw)
            path, model, sched, ckpt, enc = infer.load_policy(cfg, "cpu")
            pool = [FakeEnv(enc.cfg.image_size, 2) for _ in range(cfg.episodes)]
            run = infer.rollout(cfg, pool, [data.EVAL_SEED_BASE, data.EVAL_SEED_BASE + 1], model, sched, enc, ckpt,
                                "cpu", quiet=True)
            summary = infer.save_results(cfg, path, cli.file_hash(path), ckpt, run, quiet=True)
            assert [e["steps"] for e in summary["episodes"]] == [7, 7] and run.done_act.isfinite().all(), name
    assert mode.sent == [], "tensors made on the default device, not the chosen one:\n" + "\n".join(mode.sent)


def test_cuda_asked_for_but_absent_falls_back_to_the_cpu_with_one_line(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert cli.pick_device("cuda") == "cpu" and cli.pick_device("cpu") == "cpu"
    assert capsys.readouterr().out == "note: CUDA is not available, using the CPU\n"
    assert head.resolve(head.Config(device="cuda")).device == "cpu"  # what a head's checkpoint records
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert cli.pick_device("cuda") == "cuda" and capsys.readouterr().out.count("note:") == 1
    with pytest.raises(cli.UserError, match="--device must be cpu or cuda, got 'meta'"):
        cli.pick_device("meta")


# ==============================================================================================
# README.md: the links and the commands cannot rot silently (repro/test_repro.py checks its repro commands)
# ==============================================================================================
README = open(os.path.join(HERE, "README.md")).read()


STAGE_SCRIPTS = ["data.py", "encoder.py", "cache.py", "head.py", "infer.py", "predictability.py"]  # top level


def definition_lines(path, dotted):
    """The 1-based lines of `path` that define `dotted`: a def, a class, a module-level assignment or a
    dataclass field. "fit" must be top-level; "DiffusionSchedule.sample" or "Config.lr" must sit inside
    that class; a leading module name ("encoder.main" in encoder.py) is dropped."""
    *outer, name = dotted.split(".")
    if outer and outer[0] + ".py" == os.path.basename(path):
        outer = outer[1:]
    n = re.escape(name)
    defines = re.compile(rf"^(\s*)(?:(?:async\s+)?def\s+{n}\b|class\s+{n}\b|{n}\s*(?::[^=]*)?=(?!=))")
    lines, found = open(path).read().split("\n"), []
    for i, line in enumerate(lines):
        m = defines.match(line)
        if not m:
            continue
        enclosing, level = [], len(m.group(1))  # the names of the defs and classes around line i, outermost first
        for prev in reversed(lines[:i]):
            pm = re.match(r"^(\s*)(?:async\s+)?(?:def|class)\s+(\w+)", prev)
            if pm and len(pm.group(1)) < level:
                enclosing.insert(0, pm.group(2))
                level = len(pm.group(1))
        if enclosing == outer:
            found.append(i + 1)
    return found


def test_readme_source_links_point_at_the_definitions():
    """Every `name` the README places in a source file ("`ptp_loss` in [`policy.py`](policy.py)") is defined
    there, and every [name](file.py#Lnn) opens the line where `name` is defined. (That every relative link
    opens a file: repro/test_readme.py.)"""
    named = re.findall(r"`([A-Za-z_][\w.]*)`(?:\(\))? in \[`?([\w.-]+\.py)`?\]\(\2\)", README)
    assert len(named) >= 5
    for name, path in named:
        assert definition_lines(os.path.join(HERE, path), name), f"`{name}` in {path}: not defined there"
    for text, path, line in re.findall(r"\[([^\]]+)\]\(([\w.-]+\.py)#L(\d+)\)", README):
        name = text.strip("`").removesuffix("()")
        where = definition_lines(os.path.join(HERE, path), name)
        assert int(line) in where, f"[{text}]({path}#L{line}): {name} is defined at line(s) {where} of {path}"
    linked = {name.split(".")[-1] for name, _ in named}
    assert {"window_indices", "verify_select"} <= linked  # the timeline, the verifier
    for name, path in (("ptp_loss", "policy.py"), ("build_cache", "cache.py")):  # the PTP loss, the cache
        assert f"`{name}`" in README and definition_lines(os.path.join(HERE, path), name)


def readme_commands():
    """(script, argv) of every `python <script>.py ...` in README.md's code blocks."""
    found = []
    for block in re.findall(r"```[^\n]*\n(.*?)```", README, re.S):
        for part in re.split(r"&&|;|\n", block):
            if part.strip().startswith("python ") and ".py" in part.split()[1]:
                words = shlex.split(part, comments=True)
                found.append((words[1], words[2:]))
    return found


def markdown_table(text, header_start):
    """The markdown table whose header line starts with header_start -> {row label: {column: cell}}; a label's
    trailing "(ours)" or "(the paper's)" is dropped."""
    lines = text[text.index(header_start):].splitlines()
    rows = []
    for line in lines:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    header = rows[0]
    return {re.sub(r" \((ours|the paper's)\)$", "", r[0]): dict(zip(header[1:], r[1:])) for r in rows[2:]}


def test_readme_main_table_is_the_reports():
    """The README's main table is a copy of docs/results.md's, which repro.report writes from the artefacts:
    every cell must start as the report's ("0.96 (48/50)" of "0.96 (48/50, CI 0.87–0.99)"), so that the
    README cannot keep numbers of an earlier recipe."""
    start = "| method | LH ALOHA (ours) |"
    readme = markdown_table(README, start)
    report = markdown_table(open(os.path.join(HERE, "docs", "results.md")).read(), start)
    assert readme and all(cells for cells in readme.values())
    for label, cells in readme.items():
        for column, cell in cells.items():
            mine, theirs = cell.replace("**", "").rstrip(")"), report[label][column]
            if mine == "—":  # our cells wait for the re-measured records (the paper's are compared)
                continue
            assert theirs.startswith(mine), f"README's {label} / {column}: {cell!r}, the report's {theirs!r}"


def test_readme_commands_parse():
    """Each command the README shows is accepted by that script's own argument parser (nothing runs)."""
    commands = readme_commands()
    assert {s for s, _ in commands} == set(STAGE_SCRIPTS)
    for script, argv in commands:
        config_class = re.search(r"cli\.parse_config\((\w+)", open(os.path.join(HERE, script)).read()).group(1)
        cls = getattr(importlib.import_module(script[:-3]), config_class)
        try:
            cli.parse_config(cls, argv)
        except SystemExit:
            pytest.fail(f"README command does not parse: python {script} {' '.join(argv)}")


def test_every_stage_help_exits_0():
    results = run_cli_cases([[os.path.join(HERE, s), "--help"] for s in STAGE_SCRIPTS])
    for script, (code, stderr) in zip(STAGE_SCRIPTS, results):
        assert code == 0 and not stderr.strip(), f"{script} --help: exit {code}, stderr: {stderr}"


def test_readme_file_tree_lists_every_source_file():
    """The file map under "## Reading order" names every top-level .py file and the repro/ folder."""
    tree = README[README.index("## Reading order"):]
    tree = tree[tree.index("```") + 3:]
    listed = {line.split()[0] for line in tree[:tree.index("```")].splitlines() if line.strip()}
    sources = {f for f in os.listdir(HERE) if f.endswith(".py")} | {"repro/"}
    assert sources <= listed, f"README's file tree misses {sorted(sources - listed)}"
