"""Demonstrations, and the windowed dataset both training stages draw their batches from.

Idea: roll a noisy scripted expert (envs.py) in each task, keep the successful episodes, and store
them flat (all frames of all episodes one after another, with episode boundaries), so that one
training sample is just a handful of integer indices into those flat arrays (window_indices).

Reads   nothing
Writes  runs/<task>/demos.npz = {image (N, S, S, 3) uint8, proprio (N, P), action (N, A), episode_ends (E,),
        seeds (E,), task, settings, and with --styles 2 styles (E,)}, byte-identical for the same settings;
        runs/<task>/demo.gif

    python data.py --task lh_aloha --episodes 100      # encoder.py runs it when demos.npz is missing
    python data.py --task lh_square --styles 2 --runs runs/verify_modes   # two ways onto the peg: several modes

The window of one sample at time t (history To, subsample s, F future tokens, H = To + F):

    frames seen      o[t-(To-1)s] ... o[t-2s] o[t-s] o[t]
    action tokens    a[t-(To-1)s] ... a[t-2s] a[t-s] a[t] a[t+1] ... a[t+F]
                     |<---- past tokens (To-1) ---->|cur|<-- future (F) -->|
    before the episode start: index clamped to the first frame, flagged  *_pad / act_pad_before
    after the episode end:    index clamped to the last frame, flagged   act_pad_after
"""
from __future__ import annotations

import io
import json
import os
import time
import zipfile
from dataclasses import dataclass, field

import numpy as np

import cli

# Seeds: demonstrations and evaluation never share an initial state.
DEMO_SEED_BASE = 0            # demo episode i is reset with seed DEMO_SEED_BASE + i (tried in order)
EVAL_SEED_BASE = 1_000_000    # evaluation episode i uses EVAL_SEED_BASE + i
MAX_DEMO_TRIES = 100_000      # demos may skip failed seeds, but never reach the evaluation range

# The paper's context-length table (appendix, "Settings for different context lengths"):
# observation steps To -> future tokens F; horizon H = To + F = 16, 20, 24, 32.
FUTURE_TOKENS = {2: 14, 4: 16, 8: 16, 16: 16}


# ----------------------------------------------------------------------------------------------
# Normalisation: every action / proprio dimension to [-1, 1] from the dataset's min and max.
# PITFALL: the statistics travel inside each checkpoint; never recompute them at inference.

def minmax_stats(x) -> dict:
    x = np.asarray(x, dtype=np.float32)           # stats are float32 so normalised arrays stay float32
    return {"min": x.min(axis=0), "max": x.max(axis=0)}


def _scale(stats, like):
    lo, hi = stats["min"], stats["max"]
    if not isinstance(like, np.ndarray):      # torch tensor
        import torch
        lo = torch.as_tensor(np.asarray(lo), dtype=like.dtype, device=like.device)
        hi = torch.as_tensor(np.asarray(hi), dtype=like.dtype, device=like.device)
    rng = hi - lo
    # constant dimensions (e.g. an idle gripper) would divide by zero: give them unit range
    rng = rng + (rng < 1e-6).astype(rng.dtype) if isinstance(rng, np.ndarray) else rng + (rng < 1e-6).to(rng.dtype)
    return lo, rng


def normalize(x, stats):
    lo, rng = _scale(stats, x)
    return (x - lo) / rng * 2.0 - 1.0


def unnormalize(x, stats):
    lo, rng = _scale(stats, x)
    return (x + 1.0) / 2.0 * rng + lo


# ----------------------------------------------------------------------------------------------
# The windowed dataset: one sample per frame, described by integer indices and padding masks.

def window_offsets(To: int, s: int, F: int):
    """The timeline above as offsets from the sample's frame t -> (obs (To,), act (H,)) int64: the frames at
    -(To-1)s ... -s, 0; the action targets at the same past times, then 1 .. F. Training (window_indices)
    and the rollouts (infer.py) both take them from here."""
    past = -(np.arange(To)[::-1] * s)                                    # (To,) -(To-1)s ... -s, 0
    return past, np.concatenate([past, np.arange(1, F + 1)])             # (To,), (H,) past, current, future


def window_indices(episode_ends, To: int, s: int, F: int) -> dict:
    """Indices of the frames and action targets of every sample (see the timeline above).

    episode_ends: (E,) exclusive cumulative ends. Returns, with N = total frames, H = To + F:
      obs_idx (N, To), obs_pad (N, To), act_idx (N, H), act_pad_before (N, H), act_pad_after (N, H)
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    starts = np.concatenate([[0], ends[:-1]])
    lengths = ends - starts
    N = int(ends[-1])
    t = np.arange(N)                                                     # (N,) flat frame index
    ep = np.repeat(np.arange(len(ends)), lengths)                        # (N,) episode of each frame
    start, end = starts[ep][:, None], ends[ep][:, None]                  # (N, 1)

    obs_off, act_off = window_offsets(To, s, F)                          # (To,), (H,)
    obs_raw = t[:, None] + obs_off[None, :]                              # (N, To)
    act_raw = t[:, None] + act_off[None, :]                              # (N, H)
    return {
        "obs_idx": np.clip(obs_raw, start, end - 1),
        "obs_pad": obs_raw < start,
        "act_idx": np.clip(act_raw, start, end - 1),
        "act_pad_before": act_raw < start,
        "act_pad_after": act_raw >= end,
    }


def check_window(To: int, s: int, episode_ends, fix="lower --subsample"):
    """A history longer than every demo would be all padding: legal tensors, a silently useless policy."""
    longest = int(np.diff(np.r_[0, episode_ends]).max())
    if (To - 1) * s >= longest:
        raise cli.UserError(f"the past frames reach (To-1)*s = {(To - 1) * s} control steps back, but the "
                            f"longest demo has {longest}: they would all be padding; {fix}")


def training_tensors(demos: dict, To: int, s: int, F: int, device="cpu"):
    """What both training stages (encoder.py, head.py) draw their batches from.

    Returns actions (N, A) and proprio (N, P) scaled to [-1, 1], the window index and mask tensors of
    window_indices, and the scaling statistics as lists, ready to travel inside a checkpoint.
    """
    import torch
    stats = {k: minmax_stats(demos[k]) for k in ("action", "proprio")}
    unit = {k: torch.as_tensor(normalize(demos[k], st), dtype=torch.float32, device=device) for k, st in stats.items()}
    win = {k: torch.from_numpy(v).to(device) for k, v in window_indices(demos["episode_ends"], To, s, F).items()}
    saved = {k: {m: v.tolist() for m, v in st.items()} for k, st in stats.items()}
    return unit["action"], unit["proprio"], win, saved


# ----------------------------------------------------------------------------------------------
# Demonstrations on disk

def task_dir(runs: str, task: str) -> str:
    return os.path.join(runs, task)


def demos_path(runs: str, task: str) -> str:
    return os.path.join(runs, task, "demos.npz")


def load_demos(path: str, images: bool = False, task: str | None = None) -> dict:
    """Read demos.npz. images=False skips the (large) image array: npz members load lazily."""
    make = f"python data.py --task {task or '<task>'}"
    if not os.path.exists(path):
        if task is not None:
            cli.check_task(task)  # a typo in --task reads better as such than as missing demos
        raise cli.UserError(f"demos not found at {path}; make them with: {make}")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = ["proprio", "action", "episode_ends", "seeds"] + (["image"] if images else [])
            out = {k: z[k] for k in keys}
            out["task"] = str(z["task"])
            out["settings"] = str(z["settings"])
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as e:
        raise cli.UserError(f"demos at {path} are damaged or incomplete ({type(e).__name__}); "
                            f"remake them with: {make}")
    if task is not None and out["task"] != task:
        raise cli.UserError(f"{path} holds demos of task {out['task']!r}, not {task!r}")
    out["hash"] = cli.file_hash(path)
    return out


def demo_settings(path: str) -> dict:
    """The settings data.py wrote into a demos file (how it was collected: image size, styles, ...)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["settings"]))


def first_episodes(demos: dict, n: int) -> dict:
    """The first n episodes of a demos dict (n = 0: all of them), sliced frame for frame: a smaller dataset
    as if only n demos had been collected (the paper's LH ALOHA has 50). Its hash stays the file's."""
    ends = demos["episode_ends"]
    if n == 0 or n == len(ends):
        return demos
    if n > len(ends):
        raise cli.UserError(f"--episodes {n}: the demos hold only {len(ends)} episodes; pass at most {len(ends)}, "
                            f"or 0 for all")
    frames = int(ends[n - 1])
    sliced = {k: v[:frames] for k, v in demos.items() if k in ("image", "proprio", "action")}
    return {**demos, **sliced, "episode_ends": ends[:n], "seeds": demos["seeds"][:n]}


def write_gif(path: str, frames, fps: int = 10):
    """Frames (T, S, S, 3) uint8 -> an animated GIF, written atomically."""
    from PIL import Image
    ims = [Image.fromarray(np.asarray(f)) for f in frames]
    buf = io.BytesIO()
    ims[0].save(buf, format="GIF", save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
    cli.atomic_write_bytes(path, buf.getvalue())


def replay(env, seed: int, actions, size: int | None = None):
    """Reset with `seed` and play `actions`; return (success, frames at `size` or the obs size)."""
    obs, _ = env.reset(seed=seed)
    frames = [obs["image"] if size is None else env.render(size)]
    for a in actions:
        obs, _, terminated, truncated, _ = env.step(a)
        frames.append(obs["image"] if size is None else env.render(size))
        if terminated or truncated:
            break
    return env.success, np.stack(frames)


# ----------------------------------------------------------------------------------------------
# The demo-collection command

@dataclass
class DataConfig:
    """Collect noisy scripted-expert demonstrations of one task."""
    task: str = field(default="lh_aloha", metadata={"help": "task: lh_aloha, lh_square, square or lh_aloha_region"})
    episodes: int = field(default=100, metadata={"help": "number of successful demos to keep"})
    image_size: int = field(default=64, metadata={"help": "policy image size in pixels"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    gif_size: int = field(default=192, metadata={"help": "size of the demo GIF frames"})
    styles: int = field(default=1, metadata={"help": "the expert's styles, one drawn per demo: 2 mixes two ways "
                                                     "onto the goal, from above and from the side (lh_aloha, "
                                                     "lh_square: demos with several modes)"})


def collect(cfg: DataConfig, quiet: bool = False) -> str:
    """Roll the expert on seeds DEMO_SEED_BASE, +1, ... keeping successes; write demos.npz."""
    import envs  # here, not at the top: the training stages import data.py and never need MuJoCo
    import sim
    from tqdm import tqdm
    cli.check_task(cfg.task)
    cli.check_range("--episodes", cfg.episodes, 1, 10_000)
    cli.check_range("--image-size", cfg.image_size, 16, 256)
    cli.check_range("--gif-size", cfg.gif_size, 16, 1024)
    if not 1 <= cfg.styles <= envs.TASKS[cfg.task].STYLES:
        raise cli.UserError(f"--styles must be between 1 and {envs.TASKS[cfg.task].STYLES} for {cfg.task}, got "
                            f"{cfg.styles} (two styles: {', '.join(t for t, c in envs.TASKS.items() if c.STYLES > 1)})")
    cli.check_writable(task_dir(cfg.runs, cfg.task))
    path = demos_path(cfg.runs, cfg.task)
    env = envs.make(cfg.task, image_size=cfg.image_size)
    t0 = time.time()
    episodes, seeds, tried = [], [], 0
    bar = tqdm(total=cfg.episodes, desc=f"demos {cfg.task}", disable=quiet)
    while len(episodes) < cfg.episodes:
        if tried >= MAX_DEMO_TRIES:
            raise cli.UserError(f"only {len(episodes)} of {tried} expert episodes succeeded; the expert is broken")
        seed = DEMO_SEED_BASE + tried
        tried += 1
        ok, arrays = envs.run_expert(env, seed, styles=cfg.styles)
        if ok:
            episodes.append(arrays)
            seeds.append(seed)
            bar.update(1)
        bar.set_postfix(kept=f"{len(episodes)}/{tried}")
    bar.close()
    settings = {"image_size": cfg.image_size, "control_dt": sim.CONTROL_DT, "tried": tried,
                "kept": len(episodes), "action_low": env.action_low.tolist(),
                "action_high": env.action_high.tolist(), "max_steps": env.max_steps}
    mixed = {"styles": np.array([e["style"] for e in episodes])} if cfg.styles > 1 else {}  # one-style files
    settings.update({"styles": cfg.styles} if mixed else {})                                 # stay as they were
    cat = {k: np.concatenate([e[k] for e in episodes]) for k in ("image", "proprio", "action")}
    cli.atomic_savez(path, **cat, **mixed, episode_ends=np.cumsum([len(e["action"]) for e in episodes]),
                 seeds=np.array(seeds, dtype=np.int64), task=np.array(cfg.task),
                 settings=np.array(json.dumps(settings)))
    elapsed = time.time() - t0
    # a GIF of the first demo, replayed from its seed at a human-friendly size
    _, frames = replay(env, seeds[0], episodes[0]["action"], size=cfg.gif_size)
    write_gif(os.path.join(task_dir(cfg.runs, cfg.task), "demo.gif"), frames)
    steps = len(cat["action"])
    if not quiet:
        print(f"kept {len(episodes)} of {tried} expert episodes ({steps} steps, "
              f"{steps / elapsed:.0f} steps/s) in {elapsed:.1f} s -> {path}")
    env.close()
    return path


def ensure_demos(runs: str, task: str, episodes: int = DataConfig.episodes) -> str:
    """Demos are cheap and deterministic: build them when missing (with the default settings)."""
    path = demos_path(runs, task)
    if not os.path.exists(path):
        print(f"{path} is missing: collecting {episodes} demos first")
        collect(DataConfig(task=task, episodes=episodes, runs=runs))
    return path


def main(cfg: DataConfig):
    collect(cfg)


if __name__ == "__main__":
    cli.run_main(main, cli.parse_config(DataConfig))

