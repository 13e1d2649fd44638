"""The tests: every stage against something true (closed-form equations, invariants, hand-computed
indices, bit-identical reruns, a loss bound, a tiny end-to-end run through the real CLI).

    python -m pytest -q test_all.py
"""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import cache
import data
import encoder
import envs
import head
import infer


# ==============================================================================================
# envs.py: tasks, experts, success rules, determinism
# ==============================================================================================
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


# ==============================================================================================
# data.py: windows and masks, normalisation, demos on disk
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
    assert data.file_hash(path) == data.file_hash(path2)


@pytest.mark.parametrize("args, needle", [
    (["--task", "nope"], "unknown --task"),
    (["--episodes", "0"], "--episodes"),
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
    with pytest.raises(data.UserError, match="damaged"):
        data.load_demos(str(p))
    with pytest.raises(data.UserError, match="python data.py"):
        data.load_demos(str(tmp_path / "missing.npz"), task="lh_aloha")


# ==============================================================================================
# head.py: scheduler, denoiser, PTP loss, sampling, verification, training
# ==============================================================================================
torch.set_num_threads(1)  # the tests are tiny: one thread is as fast and leaves the other core free


def small_model(To=4, F=4, obs_dim=6, A=2, c=-1, regression=False, width=32, layers=2, seed=0):
    torch.manual_seed(seed)
    return head.Denoiser(head.HeadConfig(obs_dim, A, To, To + F, width, layers, 2, c, regression))


def cosine_abar(T=100):  # Nichol & Dhariwal's alpha-bar, written again in numpy
    f = lambda u: np.cos((u + 0.008) / 1.008 * np.pi / 2) ** 2
    betas = np.minimum(1 - f(np.arange(1, T + 1) / T) / f(np.arange(T) / T), 0.999)
    return betas, np.cumprod(1 - betas)


# ------------------------------------------------------------------------------------- diffusion
def test_betas_match_cosine_formula():
    sched = head.DiffusionSchedule()
    betas, abar = cosine_abar()
    assert np.allclose(sched.betas.numpy(), betas, rtol=1e-12, atol=1e-12)
    assert np.allclose(sched.abar.numpy(), abar, rtol=1e-10)
    assert sched.betas[-1] == 0.999 and 0 < sched.betas[0] < 1e-3  # capped at the end, tiny at the start


def test_add_noise_is_q_xt_given_x0():
    sched, (_, abar) = head.DiffusionSchedule(), cosine_abar()
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(5, 8, 3, generator=g) * 2 - 1, torch.randn(5, 8, 3, generator=g)
    t = torch.tensor([0, 10, 50, 98, 99])
    a = torch.tensor(abar, dtype=torch.float32)[t].view(-1, 1, 1)
    assert torch.allclose(sched.add_noise(x0, eps, t), a.sqrt() * x0 + (1 - a).sqrt() * eps, atol=1e-6)


def test_ddpm_step_is_the_posterior():
    sched, (betas, abar) = head.DiffusionSchedule(), cosine_abar()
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


@pytest.mark.parametrize("method,steps", [("ddim", 100), ("ddim", 10), ("ddim", 3), ("ddpm", 100)])
def test_oracle_epsilon_recovers_x0(method, steps):
    sched = head.DiffusionSchedule()
    g = torch.Generator().manual_seed(2)
    x0 = torch.rand(6, 8, 3, generator=g) * 2 - 1

    def oracle(x, t):  # the epsilon that explains x from the known x0 (eq. 4 solved for eps)
        a = sched.abar[t].float().view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()
    out = sched.sample(oracle, x0.shape, g, method=method, steps=steps)
    assert torch.allclose(out, x0, atol=1e-5)


# ---------------------------------------------------------------------------------------- model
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
    assert head.token_loss_mask(To, F, c).tolist() == expected


def test_token_loss_mask_rejects_too_many_past_tokens():
    with pytest.raises(AssertionError):
        head.token_loss_mask(4, 16, 4)


# ----------------------------------------------------------------------------------------- loss
@pytest.mark.parametrize("regression", [False, True])
def test_loss_ignores_pad_before_counts_pad_after(regression):
    model, g = small_model(regression=regression), torch.Generator().manual_seed(4)
    obs, act = torch.randn(5, 4, 6, generator=g), torch.rand(5, 8, 2, generator=g) * 2 - 1
    pad_before = torch.zeros(5, 8, dtype=torch.bool)
    pad_before[0, :3], pad_before[1, :1] = True, True  # the first tokens of two samples precede the episode
    loss = lambda a: head.head_loss(model, head.DiffusionSchedule(), obs, a, pad_before, torch.Generator().manual_seed(9))
    ref = loss(act)
    changed = act.clone()
    changed[pad_before] = 5.0  # nonsense targets where the episode has not started
    assert torch.equal(loss(changed), ref)
    changed = act.clone()
    changed[2, -2:] = 0.9  # the last tokens of sample 2 (after its end: hold-the-last-action) count
    assert not torch.allclose(loss(changed), ref)


def test_loss_is_mean_over_valid_entries():
    model, sched, g = small_model(c=1), head.DiffusionSchedule(), torch.Generator().manual_seed(5)
    obs, act = torch.randn(3, 4, 6, generator=g), torch.rand(3, 8, 2, generator=g) * 2 - 1
    pad_before = torch.zeros(3, 8, dtype=torch.bool)
    pad_before[0, :3] = True
    loss = head.head_loss(model, sched, obs, act, pad_before, torch.Generator().manual_seed(11))
    g2 = torch.Generator().manual_seed(11)  # replay the same draws: eps, then t
    eps, t = torch.randn(act.shape, generator=g2), torch.randint(0, 100, (3,), generator=g2)
    w = torch.tensor([[0, 0, 0, 1, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1, 1, 1], [0, 0, 1, 1, 1, 1, 1, 1]], dtype=torch.float32)
    pred = model(sched.add_noise(act, eps, t) * w[..., None], t, model.encode_obs(obs))
    sq = (pred - eps) ** 2  # (3, 8, 2)
    expected = sum(sq[b, j, a] for b in range(3) for j in range(8) for a in range(2) if w[b, j]) / (w.sum() * 2)
    assert torch.allclose(loss, expected, atol=1e-6)


def test_untrained_tokens_get_no_input():  # the train/test-gap pitfall: no-PTP past tokens never leak
    model, sched, g = small_model(c=0), head.DiffusionSchedule(), torch.Generator().manual_seed(6)
    obs, act = torch.randn(3, 4, 6, generator=g), torch.rand(3, 8, 2, generator=g) * 2 - 1
    no_pad = torch.zeros(3, 8, dtype=torch.bool)
    loss = lambda a: head.head_loss(model, sched, obs, a, no_pad, torch.Generator().manual_seed(9))
    changed = act.clone()
    changed[:, :3] = -act[:, :3]  # the 3 past tokens are unsupervised with c = 0
    assert torch.equal(loss(changed), loss(act))
    cand = head.sample_actions(model, sched, obs, 2, torch.Generator().manual_seed(0))  # (3, 2, 8, 2)
    assert cand[:, :, :3].isnan().all() and cand[:, :, 3:].isfinite().all()


# --------------------------------------------------------------------------- sampling and verify
def test_batched_sampling_equals_one_candidate_at_a_time():
    model, sched, g = small_model(), head.DiffusionSchedule(), torch.Generator().manual_seed(7)
    N, B = 3, 4
    obs, noise = torch.randn(N, 4, 6, generator=g), torch.randn(N * B, 8, 2, generator=g)
    calls = []
    encode = model.encode_obs
    model.encode_obs = lambda o: calls.append(o.shape) or encode(o)
    batched = head.sample_actions(model, sched, obs, B, g, steps=10, noise=noise)  # (N, B, H, A)
    assert batched.shape == (N, B, 8, 2) and calls == [(N, 4, 6)]  # the memory is built once per call
    model.encode_obs = encode
    for n in range(N):
        for b in range(B):
            one = head.sample_actions(model, sched, obs[n:n + 1], 1, g, steps=10, noise=noise[n * B + b:n * B + b + 1])
            assert torch.allclose(batched[n, b], one[0, 0], atol=1e-5)
    # reference: recompute the observation memory inside every denoising step
    obs_rep = obs.repeat_interleave(B, 0)
    ref = sched.sample(lambda x, t: model(x, t, model.encode_obs(obs_rep)), (N * B, 8, 2), g, steps=10, noise=noise)
    assert torch.allclose(batched, ref.view(N, B, 8, 2), atol=1e-5)


def test_sampling_masks_padded_past_tokens():
    model, sched, g = small_model(), head.DiffusionSchedule(), torch.Generator().manual_seed(8)
    obs, noise = torch.randn(2, 4, 6, generator=g), torch.randn(2, 8, 2, generator=g)
    past_valid = torch.tensor([[False, True, True], [True, True, True]])
    out = head.sample_actions(model, sched, obs, 1, g, noise=noise, past_valid=past_valid)
    assert out[0, 0, 0].isnan().all() and out[0, 0, 1:].isfinite().all() and out[1].isfinite().all()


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
    idx = head.verify_select(cand, executed, valid)
    for n in range(N):  # brute force
        scores = [sum(((cand[n, b, j] - executed[n, j]) ** 2).sum().item() for j in range(To - 1) if valid[n, j]) for b in range(B)]
        assert idx[n].item() == int(np.argmin(scores))
    assert idx[0] == 2 and idx[3] == 0


def test_verify_select_skips_untrained_tokens():
    executed = torch.zeros(1, 3, 2)
    cand = torch.zeros(1, 3, 8, 2)
    cand[:, :, :2] = float("nan")  # c = 1: only the most recent past token was trained
    cand[0, 0, 2], cand[0, 1, 2], cand[0, 2, 2] = 0.5, 0.1, 0.9
    assert head.verify_select(cand, executed, torch.ones(1, 3, dtype=torch.bool)).item() == 1


# ------------------------------------------------------------------------------------- training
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
    return head.Config(history=4, future=4, steps=kw.pop("steps", 700), batch_size=64, lr=3e-3, warmup=50,
                       log_every=kw.pop("log_every", 100), width=48, layers=2, heads=2, **kw)


def test_training_learns_the_memory_task_and_past_tokens():
    feats, act, win, t = toy_memory_task()
    cfg = toy_cfg()
    torch.manual_seed(cfg.seed)
    model, sched = small_model(obs_dim=4, width=48, layers=2), head.DiffusionSchedule()
    ema, curve, _ = head.train(cfg, model, sched, lambda oi: feats[oi], act, win)  # ~10 s
    assert curve[0][1] > 0.3 and curve[-1][1] < 0.08, curve  # eps-MSE starts near 1 (measured: ~0.05 at the end)
    rows = torch.from_numpy(np.flatnonzero(t >= 12))  # the goal is only in the history here
    cand = head.sample_actions(ema, sched, feats[win["obs_idx"][rows]], 1, torch.Generator().manual_seed(0),
                               past_valid=~win["act_pad_before"][rows, :3])[:, 0]  # (n, H, A)
    target = act[win["act_idx"][rows]]  # (n, H, A)
    err = (cand - target) ** 2  # (n, H, A); no padding for t >= 12
    past_err, future_err = err[:, :3].mean(), err[:, 3:].mean()
    # targets' variance is 0.32 and the wrong goal costs ~1.3; measured over 3 seeds: past 0.011, future 0.008
    assert past_err < 0.03 and future_err < 0.03 and err.mean((1, 2)).max() < 0.4, (past_err, future_err)


def test_same_seed_same_loss_trajectory():
    feats, act, win, _ = toy_memory_task()

    def run(seed):
        cfg = toy_cfg(steps=6, log_every=1, seed=seed)
        torch.manual_seed(seed)
        _, curve, _ = head.train(cfg, small_model(obs_dim=4), head.DiffusionSchedule(), lambda oi: feats[oi], act, win)
        return [loss for _, loss, _ in curve]
    first = run(0)
    assert first == run(0) and first != run(1)


# --------------------------------------------------------------------------- checkpoint and main
def fake_runs(tmp_path, task="toy", n_episodes=6, L=30, S=16, A=3, P=2):
    """A runs folder with demos.npz, a small real encoder.pt (random weights) and nothing else."""
    import encoder
    g = np.random.default_rng(0)
    d = tmp_path / task
    d.mkdir(parents=True)
    N = n_episodes * L
    data.atomic_savez(str(d / "demos.npz"), image=g.integers(0, 255, (N, S, S, 3), dtype=np.uint8),
                      proprio=g.standard_normal((N, P)).astype(np.float32),
                      action=g.uniform(-2, 3, (N, A)).astype(np.float32),
                      episode_ends=np.arange(1, n_episodes + 1) * L, seeds=np.arange(n_episodes),
                      task=np.array(task), settings=np.array("{}"))
    torch.manual_seed(0)
    mcfg = encoder.EncoderModelConfig(image_size=S, crop=12, channels=(8, 8, 8), emb_dim=8)
    enc = encoder.Encoder(mcfg)
    data.atomic_save({"model_config": {**mcfg.__dict__, "channels": list(mcfg.channels)}, "encoder": enc.state_dict(),
                      "demos_hash": data.file_hash(str(d / "demos.npz"))}, str(d / "encoder.pt"))
    return str(tmp_path), task


def test_checkpoint_round_trip(tmp_path):
    model = small_model()
    path = str(tmp_path / "head.pt")
    data.atomic_save({"config": {}, "model_config": head.asdict(model.cfg), "model": model.state_dict()}, path)
    loaded, sched, ckpt = head.load_head(path)
    obs, noise = torch.randn(2, 4, 6), torch.randn(6, 8, 2)
    a = head.sample_actions(model, sched, obs, 3, torch.Generator(), noise=noise)
    b = head.sample_actions(loaded, sched, obs, 3, torch.Generator(), noise=noise)
    assert torch.equal(a, b)


def test_main_end_to_end_and_no_cache_matches_cache(tmp_path):
    runs, task = fake_runs(tmp_path)
    base = dict(task=task, runs=runs, history=4, steps=8, batch_size=16, log_every=2, width=16, layers=1, heads=2)
    head.main(head.Config(**base))
    model, sched, ckpt = head.load_head(f"{runs}/{task}/head_h4_ptp_s0.pt")
    assert ckpt["config"]["future"] == 16 and ckpt["config"]["past_tokens"] == 3 and ckpt["step"] == 8
    assert ckpt["model_config"]["obs_dim"] == 8 + 2 and ckpt["model_config"]["horizon"] == 20
    assert len(ckpt["curve"]) == 4 and ckpt["cache_hash"] == data.file_hash(f"{runs}/{task}/cache.npz")
    lo, hi = np.asarray(ckpt["stats"]["action"]["min"]), np.asarray(ckpt["stats"]["action"]["max"])
    demos = data.load_demos(f"{runs}/{task}/demos.npz")
    assert np.allclose(lo, demos["action"].min(0)) and np.allclose(hi, demos["action"].max(0))
    cand = head.sample_actions(model, sched, torch.randn(2, 4, 10), 3, torch.Generator().manual_seed(0))
    assert cand.shape == (2, 3, 20, 3) and cand.isfinite().all() and cand.abs().max() <= 1
    # the frozen encoder in the loop sees the same inputs as the cache: the same losses
    head.main(head.Config(**base, no_cache=True))
    ckpt2 = torch.load(f"{runs}/{task}/head_h4_ptp_s0_nocache.pt", weights_only=True)
    assert np.allclose([l for _, l, _ in ckpt2["curve"]], [l for _, l, _ in ckpt["curve"]], atol=1e-5)
    head.main(head.Config(**base, past_tokens=0, regression=True))
    assert torch.load(f"{runs}/{task}/head_h4_reg_noptp_s0.pt", weights_only=True)["model_config"]["regression"]


@pytest.mark.parametrize("kw", [dict(history=16, past_tokens=16), dict(history=3), dict(history=1)])
def test_main_rejects_bad_flags(tmp_path, kw):
    with pytest.raises(data.UserError):
        head.main(head.Config(runs=str(tmp_path), **kw))


def test_variant_names():
    C = head.Config
    assert head.variant_name(C(history=16, future=16, past_tokens=15)) == "h16_ptp_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=0)) == "h16_noptp_s0"
    assert head.variant_name(C(history=2, future=14, past_tokens=1)) == "h2_ptp_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=15, regression=True)) == "h16_reg_ptp_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=8)) == "h16_ptp_c8_s0"
    assert head.variant_name(C(history=16, future=16, past_tokens=15, no_cache=True, seed=2)) == "h16_ptp_s2_nocache"


# ==============================================================================================
# across stages: cache vs encoder, a tiny end-to-end run through the real CLI
# ==============================================================================================


def cli(*args, cwd=None):
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd or HERE,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    return r


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """Every stage through its real command line, at a tiny budget (the artefacts, not the skill)."""
    runs = str(tmp_path_factory.mktemp("runs"))
    steps = [
        ["data.py", "--task", "lh_aloha", "--episodes", "3", "--runs", runs, "--gif-size", "32"],
        ["encoder.py", "--task", "lh_aloha", "--steps", "4", "--batch-size", "4", "--runs", runs],
        ["cache.py", "--task", "lh_aloha", "--runs", runs],
        ["head.py", "--task", "lh_aloha", "--history", "4", "--steps", "4", "--batch-size", "8", "--runs", runs],
        ["infer.py", "--task", "lh_aloha", "--head", os.path.join(runs, "lh_aloha", "head_h4_ptp_s0.pt"),
         "--episodes", "2", "--samples", "3", "--gifs", "1", "--gif-size", "32", "--runs", runs],
    ]
    for s in steps:
        r = cli(os.path.join(HERE, s[0]), *s[1:])
        assert r.returncode == 0, f"{s[0]} failed:\n{r.stderr[-2000:]}"
    return runs


def test_tiny_end_to_end_artefacts(tiny_runs):
    d = os.path.join(tiny_runs, "lh_aloha")
    demos = data.load_demos(os.path.join(d, "demos.npz"), images=True)
    enc, ckpt = encoder.load_encoder(os.path.join(d, "encoder.pt"))
    assert ckpt["demos_hash"] == demos["hash"] and ckpt["step"] == 4
    z = np.load(os.path.join(d, "cache.npz"))
    assert z["emb"].shape == (len(demos["image"]), enc.cfg.emb_dim)
    assert str(z["encoder_hash"]) == data.file_hash(os.path.join(d, "encoder.pt"))
    h = torch.load(os.path.join(d, "head_h4_ptp_s0.pt"), weights_only=True)
    assert h["config"]["history"] == 4 and h["config"]["past_tokens"] == 3
    assert h["model_config"]["horizon"] == 4 + data.FUTURE_TOKENS[4]
    assert h["cache_hash"] == data.file_hash(os.path.join(d, "cache.npz"))
    ev = json.load(open(os.path.join(d, "eval_h4_ptp_s0_3.json")))
    assert [e["seed"] for e in ev["episodes"]] == [data.EVAL_SEED_BASE, data.EVAL_SEED_BASE + 1]
    assert all(1 <= e["steps"] <= 160 for e in ev["episodes"])
    lo, hi = ev["ci95"]
    assert 0 <= lo <= ev["success_rate"] <= hi <= 1
    roll = np.load(os.path.join(d, "eval_h4_ptp_s0_3.npz"))
    assert roll["episode_ends"][-1] == len(roll["action"]) == sum(e["steps"] for e in ev["episodes"])
    assert any(f.startswith("eval_h4_ptp_s0_3_ep0_") and f.endswith(".gif") for f in os.listdir(d))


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


def test_eval_is_deterministic(tiny_runs):
    head = os.path.join(tiny_runs, "lh_aloha", "head_h4_ptp_s0.pt")
    cfg = infer.Config(task="lh_aloha", runs=tiny_runs, head=head, episodes=2, samples=3, gifs=0, seed=5)
    a = infer.evaluate(cfg, quiet=True)
    b = infer.evaluate(cfg, quiet=True)
    assert a["episodes"] == b["episodes"]
    ra = np.load(infer.output_stem(cfg, "h4_ptp_s0") + ".npz")["action"]
    assert ra.shape[1] == 8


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


def test_stale_cache_is_rebuilt(tiny_runs, capsys):
    d = os.path.join(tiny_runs, "lh_aloha")
    z = dict(np.load(os.path.join(d, "cache.npz")))
    data.atomic_savez(os.path.join(d, "cache.npz"), emb=z["emb"] * 0, encoder_hash=np.array("0" * 16),
                      demos_hash=z["demos_hash"])
    assert cache.check_cache(tiny_runs, "lh_aloha") == "built from another encoder.pt"
    cache.ensure_cache(tiny_runs, "lh_aloha")
    assert "building it" in capsys.readouterr().out
    assert np.allclose(np.load(os.path.join(d, "cache.npz"))["emb"], z["emb"])
