"""Tests of head.py against something true: closed-form diffusion equations, invariants (causal mask,
masks, batching), a reference argmin, a checkpoint round trip, a learning bound, bit-identical reruns
and a tiny end-to-end run.  `pytest -q test_head.py` (~30 s on 2 cores)."""
import math

import numpy as np
import pytest
import torch

import data
import head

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
