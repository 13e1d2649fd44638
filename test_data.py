"""Tests of data.py: windows and masks against hand-computed cases, normalisation, demos on disk."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import data
import envs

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
