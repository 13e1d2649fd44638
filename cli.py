"""The plumbing every stage shares: its command line, its errors and its files on disk.

Not part of the method; read it once. A stage file ends with

    if __name__ == "__main__":
        cli.run_main(main, cli.parse_config(Config))

so that a stage's flags are its @dataclass Config's fields, and a mistake the user can fix (a bad flag, a
missing or damaged artefact) is raised as UserError anywhere below main and printed as ONE line,
`error: ...`, with exit code 2, before any file was touched. Every artefact is written through
a temporary file and a rename, so a crash or a kill mid-write leaves the previous version, and records
the hash of its inputs (file_hash), so that artefacts of different runs are never mixed.
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import sys
import tempfile
import zipfile

import numpy as np


# ----------------------------------------------------------------------------------------------
# Errors and the command line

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
        out = main(cfg)
        sys.stdout.flush()  # a reader that went away shows here, inside the try, not as noise at Python's exit
        return out
    except UserError as e:
        cli_error(str(e), e.exit_code)
    except BrokenPipeError:  # piped into `head` or the like, which stopped reading: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the exit's own flush stays quiet
        sys.exit(141)  # what a shell reports for a process killed by SIGPIPE
    except KeyboardInterrupt:  # outside training (which saves first): every write is atomic, so no half files
        cli_error("interrupted; files on disk are either complete or as they were", 130)


class OneLineParser(argparse.ArgumentParser):
    """argparse whose own errors (unknown flag, bad value, bad choice) are one line too, like UserError's."""

    def error(self, message):  # argparse prints the whole usage first, which buries the error
        cli_error(f"{message}; see {'' if self.prog.startswith('python') else 'python '}{self.prog} --help")


def parse_config(cls, argv=None, description=None):
    """Turn a @dataclass into argparse flags: field `history_len` -> `--history-len`.

    Each field's metadata={"help": ...} becomes the flag's help, and its metadata={"choices": [...]} the
    values allowed; bool fields become switches.
    """
    parser = OneLineParser(description=description or (cls.__doc__ or "").strip())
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


# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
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
