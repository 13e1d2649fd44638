"""Stage 2 of PTP: freeze the encoder and cache the embedding of every demo frame.

Idea: the long-context head sees each frame in up to To windows and every epoch; encoding it once
here instead of To times per batch is what makes long-context training cheap (the paper's
multistage recipe). The head then trains on (N, E) floats instead of (N, S, S, 3) pixels.

Reads   runs/<task>/encoder.pt, runs/<task>/demos.npz
Writes  runs/<task>/cache.npz = {emb (N, E) float32, encoder_hash, demos_hash}

    python cache.py --task lh_aloha       # head.py also builds it on the way when it is missing or stale

PITFALL: the cache must come from the encoder in eval mode (centre crop, no augmentation) - the
same function infer.py applies to live frames. A cache built from another encoder, or from other
demos, silently trains the head on the wrong features: both hashes are checked on every use.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch

import cli
import data
import encoder as encoder_lib

BATCH_SIZE = 512  # frames per encoder call: large for speed, small enough to bound the memory


@dataclass
class Config:
    """Stage 2: embed every demo frame with the frozen encoder."""
    task: str = field(default="lh_aloha", metadata={"help": "task: lh_aloha, lh_square, square or lh_aloha_region"})
    runs: str = field(default="runs", metadata={"help": "root folder of all artefacts"})
    batch_size: int = field(default=BATCH_SIZE, metadata={"help": "frames per encoder call"})
    device: str = field(default="cpu", metadata={"help": "cpu or cuda"})


def cache_path(runs: str, task: str) -> str:
    return os.path.join(runs, task, "cache.npz")


@torch.no_grad()
def embed_frames(enc, images, batch_size: int = BATCH_SIZE, device="cpu") -> np.ndarray:
    """(N, S, S, 3) uint8 numpy -> (N, E) float32 numpy, encoder in eval mode."""
    enc.eval()
    out = [enc(torch.from_numpy(images[i:i + batch_size]).to(device)).cpu()
           for i in range(0, len(images), batch_size)]
    return torch.cat(out).numpy().astype(np.float32)


def build_cache(runs: str, task: str, device="cpu", batch_size: int = BATCH_SIZE) -> str:
    enc_path = os.path.join(runs, task, "encoder.pt")
    demos = data.load_demos(data.demos_path(runs, task), images=True, task=task)
    enc, ckpt = encoder_lib.load_encoder(enc_path, device, task, demos_hash=demos["hash"])
    cli.check_writable(data.task_dir(runs, task))
    t0 = time.time()
    emb = embed_frames(enc, demos["image"], batch_size, device)                 # (N, E)
    path = cache_path(runs, task)
    cli.atomic_savez(path, emb=emb, encoder_hash=np.array(cli.file_hash(enc_path)),
                     demos_hash=np.array(demos["hash"]))
    print(f"cached {len(emb)} frames x {emb.shape[1]} dims in {time.time() - t0:.1f} s -> {path}")
    return path


def check_cache(runs: str, task: str) -> str | None:
    """None if the cache exists and matches the current encoder and demos, else the reason why not."""
    path = cache_path(runs, task)
    if not os.path.exists(path):
        return "missing"
    try:
        with np.load(path) as z:  # reading emb in full also checks its CRC: a damaged cache gets rebuilt
            enc_hash, demos_hash = str(z["encoder_hash"]), str(z["demos_hash"])
            n = z["emb"].shape[0]
    except Exception as e:
        return f"unreadable ({type(e).__name__})"
    enc_path = os.path.join(runs, task, "encoder.pt")
    if not os.path.exists(enc_path):
        raise cli.UserError(f"encoder not found at {enc_path}; make it with: python encoder.py --task {task}")
    if enc_hash != cli.file_hash(enc_path):
        return "built from another encoder.pt"
    if demos_hash != cli.file_hash(data.demos_path(runs, task)):
        return "built from other demos"
    return None if n > 0 else "empty"


def ensure_cache(runs: str, task: str, device="cpu") -> str:
    """The cache is cheap and deterministic: (re)build it when missing or stale, saying why."""
    reason = check_cache(runs, task)
    if reason is not None:
        print(f"cache for {task} is {reason}: building it")
        build_cache(runs, task, device)
    return cache_path(runs, task)


def main(cfg: Config):
    cli.check_range("--batch-size", cfg.batch_size, 1)
    build_cache(cfg.runs, cfg.task, cli.pick_device(cfg.device), cfg.batch_size)


if __name__ == "__main__":
    cli.run_main(main, cli.parse_config(Config))
