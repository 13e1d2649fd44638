"""Tests across stages: the cache equals the encoder, a tiny end-to-end run through the real CLI."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import cache
import data
import encoder
import infer

HERE = os.path.dirname(os.path.abspath(__file__))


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
