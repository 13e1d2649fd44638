"""What test_all.py and repro/test_repro.py share: tiny runs of the real command lines, built in the background.

pytest runs the tests one at a time, on one core. The slow chains of commands (every stage once,
experiments.py's main table, a quick bench, the README's commands) run in one child process (one interpreter)
on the other core, started as soon as collection shows that a chosen test needs them, in the order the tests need
them; a fixture waits for its folder, and the tests that wait on no build run first.
"""
import contextlib
import io
import os
import runpy
import shutil
import subprocess
import sys
import tempfile
import time
import traceback

import pytest

ROOT = os.path.dirname(os.path.abspath(__file__))  # the repository: the stage scripts and the repro package
TINY_HEAD = ["--width", "16", "--layers", "1", "--heads", "2"]  # sampling's cost is per layer: a small head's evals are quick
DONE = ".built"  # written into a build's folder when it is complete
_bg = {}  # the background child: its root folder and process


def run_script(*args, cwd=None):
    """`python <args>` in a fresh interpreter, from the repository root unless told otherwise, on one thread."""
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd or ROOT,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


def demos_step(runs):
    return ["data.py", "--task", "lh_aloha", "--episodes", "3", "--runs", runs, "--gif-size", "32"]


def tiny_runs_steps(runs):
    """Every stage's command at a tiny budget (the artefacts, not the skill)."""
    return [
        demos_step(runs),
        ["encoder.py", "--task", "lh_aloha", "--steps", "4", "--batch-size", "4", "--runs", runs],
        ["cache.py", "--task", "lh_aloha", "--runs", runs],
        ["head.py", "--task", "lh_aloha", "--history", "4", "--steps", "4", "--batch-size", "8", *TINY_HEAD,
         "--runs", runs],
        ["infer.py", "--task", "lh_aloha", "--head", os.path.join(runs, "lh_aloha", "head_h4_ptp_w16_l1_nh2_s0.pt"),
         "--episodes", "2", "--samples", "3", "--gifs", "1", "--gif-size", "32", "--runs", runs],
    ]


def tiny_table_args(runs):
    """experiments.py's main table at a tiny budget: the regression rows, whose evaluations are one pass a query."""
    return ["-m", "repro.experiments", "--only", "main", "--family", "regression", "--task", "lh_aloha",
            "--episodes", "2", "--gifs", "0", "--head-steps", "3", "--encoder-steps", "3", "--runs", runs,
            "--jobs", "1", "--threads", "1", "--docs", os.path.join(runs, "docs")]


def bench_quick_args(runs):
    """repro.bench --quick at a test's size: every section, To = 16 only, a 4-environment evaluation batch."""
    return ["-m", "repro.bench", "--quick", "--out", os.path.join(runs, "bench.json"), "--runs",
            os.path.join(runs, "no_runs"), "--threads", "1", "--histories", "16", "--cached-steps", "3",
            "--uncached-steps", "2", "--frames", "140", "--queries", "1", "--eval-envs", "4", "--encoder-reps", "2",
            "--env-rounds", "2", "--env-steps", "10", "--peer-sizes", "32x1", "--peer-reps", "1", "--machine-reps", "1"]


BUILDS = {  # fixture name -> the commands that build its folder, in the order the tests need them
    "tiny_runs": tiny_runs_steps,                          # test_all.py's end-to-end tests
    "bench_quick": lambda runs: [bench_quick_args(runs)],  # repro's first tests; its timings are rough beside the
    "readme_run": lambda runs: [["-m", "repro.test_readme", runs]],  # tests, and none is checked; the README's
                                         # commands in order at a tiny size, then repro.mechanism on a past-action head
    "tiny_table": lambda runs: [demos_step(runs), tiny_table_args(runs)],  # last: the Ray test then has both cores
}
FAILED = ".failed"  # written into a build's folder instead of DONE: the failing command and its output


def run_here(argv):
    """`python <argv>` inside this process, as the shell would run it (argv, __main__, its exit code): every build
    step shares one interpreter, so torch is imported once, not once a step -> (exit code, stdout, stderr)."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    sys.argv = argv[1:] if argv[0] == "-m" else [os.path.join(ROOT, argv[0]), *argv[1:]]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            if argv[0] == "-m":
                runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
            else:
                runpy.run_path(sys.argv[0], run_name="__main__")
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else int(e.code is not None)
        except Exception:
            traceback.print_exc()
            code = 1
    return code, out.getvalue(), err.getvalue()


def build(root, names):
    """Each build in turn: DONE with its last command's output, or FAILED with the failing command's (and the
    builds after it still run)."""
    for name in names:
        runs = os.path.join(root, name)
        os.makedirs(runs, exist_ok=True)
        for step in BUILDS[name](runs):
            t0 = time.time()
            code, stdout, stderr = run_here(step)  # "head.py ..." and "-m repro.bench ..." alike
            print(f"{name}: {time.time() - t0:5.1f} s  {' '.join(step)[:100]}", flush=True)  # the build log
            if code != 0:
                with open(os.path.join(runs, FAILED), "w") as fh:
                    fh.write(f"{name}: {' '.join(step)} failed:\n{stdout[-2000:]}\n{stderr[-3000:]}")
                break
            last = stdout
        else:
            with open(os.path.join(runs, DONE), "w") as fh:
                fh.write(last)  # the last command's output, for the tests to read


def waits_on(item) -> int:
    """1 + the index in BUILDS of the last build a test waits for; 0: none."""
    return max((i + 1 for i, b in enumerate(BUILDS) if b in getattr(item, "fixturenames", ())), default=0)


@pytest.hookimpl(trylast=True)  # after -k and -m have deselected what will not run
def pytest_collection_modifyitems(config, items):
    items.sort(key=waits_on)  # stable: the tests that need no build first, while the builds run beside them
    wanted = [b for b in BUILDS if any(b in getattr(item, "fixturenames", ()) for item in items)]
    if wanted:
        _bg["root"] = tempfile.mkdtemp(prefix="tiny_builds_")
        _bg["log"] = open(os.path.join(_bg["root"], "build.log"), "w+")
        _bg["proc"] = subprocess.Popen([sys.executable, __file__, _bg["root"], *wanted], stdout=_bg["log"],
                                       stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})


def pytest_unconfigure(config):
    if "proc" in _bg:
        _bg["proc"].kill()  # an aborted run must not leave it training
        _bg["proc"].wait()
        _bg["log"].close()
        shutil.rmtree(_bg["root"], ignore_errors=True)


def wait_for(name):
    """Block until the background child has built `name` -> (its folder, the output of its last command)."""
    runs = os.path.join(_bg["root"], name)
    while not os.path.exists(os.path.join(runs, DONE)):
        if os.path.exists(os.path.join(runs, FAILED)):
            pytest.fail(f"the background build of {open(os.path.join(runs, FAILED)).read()}")
        if _bg["proc"].poll() is not None and not os.path.exists(os.path.join(runs, DONE)):
            _bg["log"].seek(0)
            pytest.fail(f"the background build of {name} failed:\n{_bg['log'].read()[-4000:]}")
        time.sleep(0.2)
    return runs, open(os.path.join(runs, DONE)).read()


@pytest.fixture(scope="package")
def tiny_runs():
    """The tiny run's folder, shared by both test files: a test may add files to it, and none may change or
    remove the ones built here."""
    return wait_for("tiny_runs")[0]


@pytest.fixture
def tiny_table():
    """(the folder of experiments.py's tiny main table, run once; experiments.py's output)."""
    return wait_for("tiny_table")


@pytest.fixture
def readme_run():
    """(its folder, the JSON `python -m repro.test_readme` printed: the README's commands at a tiny size, run in
    order, and the past-action head's mechanism after them)."""
    return wait_for("readme_run")


@pytest.fixture
def bench_quick():
    """(the folder of a quick bench run, holding its bench.json; bench's output)."""
    return wait_for("bench_quick")


if __name__ == "__main__":  # the background child: python conftest.py <root> <build names>
    build(sys.argv[1], sys.argv[2:])
