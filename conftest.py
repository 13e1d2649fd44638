"""What test_all.py and repro/test_repro.py share: a tiny run of every stage through its real command line."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.abspath(__file__))  # the repository: the stage scripts and the repro package


def run_script(*args, cwd=None):
    """`python <args>` in a fresh interpreter, from the repository root unless told otherwise, on one thread."""
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd or ROOT,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


TINY_HEAD = ["--width", "16", "--layers", "1", "--heads", "2"]  # sampling's cost is per layer: a small head's evals are quick


@pytest.fixture(scope="package")
def tiny_runs(tmp_path_factory):
    """Every stage through its real command line, at a tiny budget (the artefacts, not the skill), built once
    for both test files. A test may add files to it; none may change or remove the ones built here."""
    runs = str(tmp_path_factory.mktemp("runs"))
    steps = [
        ["data.py", "--task", "lh_aloha", "--episodes", "3", "--runs", runs, "--gif-size", "32"],
        ["encoder.py", "--task", "lh_aloha", "--steps", "4", "--batch-size", "4", "--runs", runs],
        ["cache.py", "--task", "lh_aloha", "--runs", runs],
        ["head.py", "--task", "lh_aloha", "--history", "4", "--steps", "4", "--batch-size", "8", *TINY_HEAD, "--runs", runs],
        ["infer.py", "--task", "lh_aloha", "--head", os.path.join(runs, "lh_aloha", "head_h4_ptp_s0.pt"),
         "--episodes", "2", "--samples", "3", "--gifs", "1", "--gif-size", "32", "--runs", runs],
    ]
    for s in steps:
        r = run_script(os.path.join(ROOT, s[0]), *s[1:])
        assert r.returncode == 0, f"{s[0]} failed:\n{r.stderr[-2000:]}"
    return runs
