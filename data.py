"""Demonstrations and the windowed dataset every training stage reads.

Idea: roll a noisy scripted expert in each task, keep the successful episodes, and store them
flat (all frames of all episodes one after another, with episode boundaries) so that a training
sample is just a handful of integer indices into those flat arrays.

    python data.py --task lh_aloha --episodes 100      # -> runs/lh_aloha/demos.npz (+ demo.gif)

Reads nothing; writes runs/<task>/demos.npz and runs/<task>/demo.gif. Measured time: see README.

The file also holds the small artefact helpers every stage shares (config -> argparse, one-line
CLI errors, flag checks, atomic saves, checked loads, file hashes), so that no stage writes them again.

The window of one sample at time t (history To, subsample s, F future tokens, H = To + F):

    frames seen      o[t-(To-1)s] ... o[t-2s] o[t-s] o[t]
    action tokens    a[t-(To-1)s] ... a[t-2s] a[t-s] a[t] a[t+1] ... a[t+F]
                     |<---- past tokens (To-1) ---->|cur|<-- future (F) -->|
    before the episode start: index clamped to the first frame, flagged  *_pad / act_pad_before
    after the episode end:    index clamped to the last frame, flagged   act_pad_after
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import os
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass, field

import numpy as np

# Seeds: demonstrations and evaluation never share an initial state.
DEMO_SEED_BASE = 0            # demo episode i is reset with seed DEMO_SEED_BASE + i (tried in order)
EVAL_SEED_BASE = 1_000_000    # evaluation episode i uses EVAL_SEED_BASE + i
MAX_DEMO_TRIES = 100_000      # demos may skip failed seeds, but never reach the evaluation range

# The paper's context-length table (appendix, "Settings for different context lengths"):
# observation steps To -> future tokens F; horizon H = To + F = 16, 20, 24, 32.
FUTURE_TOKENS = {2: 14, 4: 16, 8: 16, 16: 16}


# ----------------------------------------------------------------------------------------------
# Artefact and CLI helpers shared by every stage

class UserError(Exception):
    """A mistake the user can fix (bad flag, missing artefact): reported as one line, exit 2."""
    exit_code = 2


class Interrupted(UserError):
    """Ctrl-C during training, after the progress was saved: one line, and Ctrl-C's usual exit code."""
    exit_code = 130


def cli_error(msg: str, code: int = 2):
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(code)


def run_main(main, cfg):
    """Run a stage's main(cfg), turning UserError into a one-line message and exit code 2."""
    try:
        return main(cfg)
    except UserError as e:
        cli_error(str(e), e.exit_code)
    except KeyboardInterrupt:  # outside training (which saves first): every write is atomic, so no half files
        cli_error("interrupted; files on disk are either complete or as they were", 130)


def parse_config(cls, argv=None, description=None):
    """Turn a @dataclass into argparse flags: field `history_len` -> `--history-len`.

    Each field's metadata={"help": ...} becomes the flag's help; bool fields become switches.
    """
    parser = argparse.ArgumentParser(description=description or (cls.__doc__ or "").strip())
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        help_ = f.metadata.get("help", "") + f" (default: {default})"
        if f.type in (bool, "bool"):
            parser.add_argument(flag, dest=f.name, action="store_true", default=default, help=help_)
        else:
            typ = {"int": int, "float": float, "str": str}.get(f.type, f.type)
            kw = {"choices": f.metadata["choices"]} if "choices" in f.metadata else {}
            parser.add_argument(flag, dest=f.name, type=typ, default=default, help=help_, **kw)
    return cls(**vars(parser.parse_args(argv)))


# Flag checks. Every stage checks all its flags BEFORE it reads or writes anything, so that a typo costs
# one line of stderr and never a file (nor an hour of training that then fails to save).

def check_range(flag: str, value, lo, hi=None):
    """UserError unless lo <= value (<= hi); NaN fails too."""
    if not (lo <= value and (hi is None or value <= hi)):
        raise UserError(f"{flag} must be {f'>= {lo}' if hi is None else f'between {lo} and {hi}'}, got {value}")


def check_task(task: str):
    import envs
    if task not in envs.TASKS:
        raise UserError(f"unknown --task {task!r}; choose one of: {', '.join(sorted(envs.TASKS))}")


def check_window(To: int, s: int, episode_ends, fix="lower --subsample"):
    """A history longer than every demo would be all padding: legal tensors, a silently useless policy."""
    longest = int(np.diff(np.r_[0, episode_ends]).max())
    if (To - 1) * s >= longest:
        raise UserError(f"the past frames reach (To-1)*s = {(To - 1) * s} control steps back, but the longest "
                        f"demo has {longest}: they would all be padding; {fix}")


def check_writable(folder: str):
    """Create `folder` and a scratch file in it now, rather than fail at the final save."""
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise UserError(f"cannot write to {folder} ({e.strerror}); pass a writable --runs folder")


def pick_device(name: str) -> str:
    """'cpu' or 'cuda'; CUDA requested but absent falls back to the CPU with a note."""
    if name not in ("cpu", "cuda"):
        raise UserError(f"--device must be cpu or cuda, got {name!r}")
    import torch
    if name == "cuda" and not torch.cuda.is_available():
        print("note: CUDA is not available, using the CPU")
        return "cpu"
    return name


# Artefacts on disk. Every file is written through a temporary file and a rename (a crash or a kill
# mid-write leaves the previous version, never half a file) and records the hash of its inputs.

def _atomic_write(path: str, write_fn):
    """Write through a temporary file in the same folder, then rename: a crash mid-write never
    leaves a half-written file in place of the last good one."""
    folder = os.path.dirname(os.path.abspath(path))
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=os.path.basename(path))
    except OSError as e:
        raise UserError(f"cannot write to {folder} ({e.strerror}); pass a writable --runs folder")
    try:
        with os.fdopen(fd, "wb") as fh:
            umask = os.umask(0)
            os.umask(umask)
            os.fchmod(fh.fileno(), 0o666 & ~umask)  # mkstemp's 0600 would make every artefact private
            write_fn(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        dir_fd = os.open(folder, os.O_RDONLY)      # make the rename itself durable (power loss)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except BaseException as e:
        if os.path.exists(tmp):
            os.remove(tmp)
        if isinstance(e, OSError):                 # disk full, a folder where the file should go, ...
            raise UserError(f"cannot write {path} ({e.strerror or e}); the previous version is unchanged")
        raise


def atomic_save(obj, path: str):
    """torch.save, atomically."""
    import torch
    _atomic_write(path, lambda fh: torch.save(obj, fh))


def atomic_savez(path: str, **arrays):
    """np.savez-compatible (np.load reads it), atomic, and byte-reproducible: np.savez stamps each
    member with the current time, so the same data saved twice would hash differently."""
    def write(fh):
        with zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, arr in arrays.items():
                info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                with zf.open(info, "w", force_zip64=True) as member:
                    np.lib.format.write_array(member, np.asanyarray(arr), allow_pickle=False)
    _atomic_write(path, write)


def atomic_write_bytes(path: str, data: bytes):
    _atomic_write(path, lambda fh: fh.write(data))


def file_hash(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def task_dir(runs: str, task: str) -> str:
    return os.path.join(runs, task)


def demos_path(runs: str, task: str) -> str:
    return os.path.join(runs, task, "demos.npz")


def load_torch(path: str, what: str, make_cmd: str, keys=()):
    """torch.load(weights_only=True) with user-facing errors for missing, damaged or wrong files.

    torch.load itself does not check the zip's CRCs (a flipped byte in a tensor loads silently as a
    different weight): zipfile.testzip does, so a corrupted checkpoint is refused, not used."""
    import torch
    if not os.path.isfile(path):
        raise UserError(f"{what} not found at {path}; make it with: {make_cmd}")
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
        if bad is not None:
            raise ValueError(f"bad CRC in {bad}")
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, flipped bytes, not a checkpoint at all, ...
        raise UserError(f"{what} at {path} is damaged or not a valid {what} ({type(e).__name__}); "
                        f"rebuild it with: {make_cmd}")
    missing = [k for k in keys if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise UserError(f"{path} is not a valid {what} (it lacks {', '.join(missing)}); make one with: {make_cmd}")
    return ckpt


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

    past = -(np.arange(To)[::-1] * s)                                    # (To,) -(To-1)s ... -s, 0
    obs_raw = t[:, None] + past[None, :]                                 # (N, To)
    act_off = np.concatenate([past, np.arange(1, F + 1)])                # (H,) past, current, future
    act_raw = t[:, None] + act_off[None, :]                              # (N, H)
    return {
        "obs_idx": np.clip(obs_raw, start, end - 1),
        "obs_pad": obs_raw < start,
        "act_idx": np.clip(act_raw, start, end - 1),
        "act_pad_before": act_raw < start,
        "act_pad_after": act_raw >= end,
    }


def training_tensors(demos: dict, To: int, s: int, F: int, device="cpu"):
    """What both training stages (encoder.py, head.py) draw their batches from.

    Returns actions (N, A) and proprio (N, P) scaled to [-1, 1], the window index and mask tensors of
    window_indices, and the scaling statistics as lists, ready to travel inside a checkpoint.
    """
    import torch
    stats = {k: minmax_stats(demos[k]) for k in ("action", "proprio")}
    unit = {k: torch.as_tensor(normalize(demos[k], st), dtype=torch.float32).to(device) for k, st in stats.items()}
    win = {k: torch.from_numpy(v).to(device) for k, v in window_indices(demos["episode_ends"], To, s, F).items()}
    saved = {k: {m: v.tolist() for m, v in st.items()} for k, st in stats.items()}
    return unit["action"], unit["proprio"], win, saved


# ----------------------------------------------------------------------------------------------
# Demonstrations on disk

def load_demos(path: str, images: bool = False, task: str | None = None) -> dict:
    """Read demos.npz. images=False skips the (large) image array: npz members load lazily."""
    make = f"python data.py --task {task or '<task>'}"
    if not os.path.exists(path):
        if task is not None:
            check_task(task)  # a typo in --task reads better as such than as missing demos
        raise UserError(f"demos not found at {path}; make them with: {make}")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = ["proprio", "action", "episode_ends", "seeds"] + (["image"] if images else [])
            out = {k: z[k] for k in keys}
            out["task"] = str(z["task"])
            out["settings"] = str(z["settings"])
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as e:
        raise UserError(f"demos at {path} are damaged or incomplete ({type(e).__name__}); "
                        f"remake them with: {make}")
    if task is not None and out["task"] != task:
        raise UserError(f"{path} holds demos of task {out['task']!r}, not {task!r}")
    out["hash"] = file_hash(path)
    return out


def write_gif(path: str, frames, fps: int = 10):
    """Frames (T, S, S, 3) uint8 -> an animated GIF, written atomically."""
    from PIL import Image
    ims = [Image.fromarray(np.asarray(f)) for f in frames]
    buf = io.BytesIO()
    ims[0].save(buf, format="GIF", save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
    atomic_write_bytes(path, buf.getvalue())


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
    task: str = field(default="lh_aloha", metadata={"help": "task: lh_aloha, lh_square or square"})
    episodes: int = field(default=100, metadata={"help": "number of successful demos to keep"})
    image_size: int = field(default=64, metadata={"help": "policy image size in pixels"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    gif_size: int = field(default=192, metadata={"help": "size of the demo GIF frames"})


def collect(cfg: DataConfig, quiet: bool = False) -> str:
    """Roll the expert on seeds DEMO_SEED_BASE, +1, ... keeping successes; write demos.npz."""
    import json
    import envs
    from tqdm import tqdm
    check_task(cfg.task)
    check_range("--episodes", cfg.episodes, 1, 10_000)
    check_range("--image-size", cfg.image_size, 16, 256)
    check_range("--gif-size", cfg.gif_size, 16, 1024)
    check_writable(task_dir(cfg.runs, cfg.task))
    path = demos_path(cfg.runs, cfg.task)
    env = envs.make(cfg.task, image_size=cfg.image_size)
    t0 = time.time()
    episodes, seeds, tried = [], [], 0
    bar = tqdm(total=cfg.episodes, desc=f"demos {cfg.task}", disable=quiet)
    while len(episodes) < cfg.episodes:
        if tried >= MAX_DEMO_TRIES:
            raise UserError(f"only {len(episodes)} of {tried} expert episodes succeeded; the expert is broken")
        seed = DEMO_SEED_BASE + tried
        tried += 1
        ok, arrays = envs.run_expert(env, seed)
        if ok:
            episodes.append(arrays)
            seeds.append(seed)
            bar.update(1)
        bar.set_postfix(kept=f"{len(episodes)}/{tried}")
    bar.close()
    settings = {"image_size": cfg.image_size, "control_dt": envs.CONTROL_DT, "tried": tried,
                "kept": len(episodes), "action_low": env.action_low.tolist(),
                "action_high": env.action_high.tolist(), "max_steps": env.max_steps}
    cat = {k: np.concatenate([e[k] for e in episodes]) for k in ("image", "proprio", "action")}
    atomic_savez(path, **cat, episode_ends=np.cumsum([len(e["action"]) for e in episodes]),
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


def ensure_demos(runs: str, task: str, episodes: int = 100) -> str:
    """Demos are cheap and deterministic: build them when missing (with the default settings)."""
    path = demos_path(runs, task)
    if not os.path.exists(path):
        print(f"{path} is missing: collecting {episodes} demos first")
        collect(DataConfig(task=task, episodes=episodes, runs=runs))
    return path


def main(cfg: DataConfig):
    collect(cfg)


if __name__ == "__main__":
    run_main(main, parse_config(DataConfig))

