"""The experiment grid on a Ray cluster (repro/ray_runner.py): the tiny plan's jobs as Ray tasks write the records
the local runner writes. Named to run after test_repro.py: by then conftest's background build is done, and the
local cluster has both cores.

    python -m pytest -q repro/test_runner_ray.py
"""
import glob
import json
import os
import re
import shutil
import sys

import pytest

import cli
from conftest import run_script, tiny_table_args
from repro import experiments, jobs

REDONE, BROKEN = "h16_reg_ptp_s0", "h2_reg_ptp_s0"  # rows of the tiny table that Ray trains again / that fail there
BOOKKEEPING = ("seconds", "finished", "cpu", "cores", "commit")  # meta that says when and on what, not what


def test_ray_not_installed_is_a_one_line_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails as it does where ray is not installed
    monkeypatch.delitem(sys.modules, "repro.ray_runner", raising=False)
    with pytest.raises(cli.UserError, match=r"--ray: ray is not installed; pip install -r requirements-optional"):
        experiments.main(experiments.RunConfig(only="main", task="lh_aloha", runs=str(tmp_path), ray="local",
                                               docs=str(tmp_path / "docs")))
    assert not os.path.exists(os.path.join(tmp_path, experiments.LOCK))


def _comparable(rec, head_hashes):
    """A record without what differs between any two runs: its bookkeeping, its timings, and the hash of a head
    file (a checkpoint holds its training seconds), mapped to the local run's."""
    rec = json.loads(json.dumps(rec))
    for key in BOOKKEEPING:
        rec["meta"].pop(key)
    rec["outcome"].pop("train_seconds", None)
    rec["outcome"].pop("seconds", None)  # an evaluation's own wall time
    for key in [k for k in rec["outcome"] if k.startswith("query_ms")]:
        rec["outcome"].pop(key)
    text = json.dumps(rec, sort_keys=True)
    for ray_hash, local_hash in head_hashes.items():
        text = text.replace(ray_hash, local_hash)
    return json.loads(text)


def test_ray_runs_the_tiny_plan_with_the_local_runners_records(tiny_table):
    """The tiny table's folder, at the same path, with one row's head and evaluation gone and another row's head
    left with a damaged resumable state, run by `--ray local` (a local cluster of this machine's 2 cores): the row
    is trained and evaluated again, its evaluation only after its head, with the local runner's records; the
    damaged head fails with its log, and its evaluation never starts."""
    pytest.importorskip("ray", reason="ray is not installed: pip install -r requirements-optional.txt")
    runs = tiny_table[0]
    local, d = runs + ".local", os.path.join(runs, "lh_aloha")
    os.rename(runs, local)
    try:
        shutil.copytree(local, runs)
        for name in (REDONE, BROKEN):
            for f in glob.glob(os.path.join(runs, "**", f"*{name}*"), recursive=True):
                os.remove(f)  # artefacts, records and logs
        open(os.path.join(d, f"head_{BROKEN}.resume.pt"), "wb").close()
        r = run_script(*tiny_table_args(runs), "--ray", "local")
        out = r.stdout
        assert r.returncode == 2 and "8 jobs planned, 4 already done, 4 to run" in out, out + r.stderr[-3000:]
        assert re.search(r"Ray cluster at local: \d+ CPUs, up to \d+ jobs at once of 1 thread", out), out
        assert "Traceback" not in r.stderr
        lines = out.splitlines()
        at = lambda word, what: next(i for i, line in enumerate(lines) if line.split()[1:2] == [word] and what in line)
        assert at("done", "--history 16 --regression") < at("start", f"head_{REDONE}.pt")  # after its input
        assert os.path.getsize(experiments.log_path(runs, f"{runs}/lh_aloha head {REDONE}")) > 0
        log = experiments.log_path(runs, f"{runs}/lh_aloha head {BROKEN}")
        assert "FAILED python head.py --task lh_aloha --history 2 --regression" in out and f"see {log}" in out
        assert "damaged" in open(log).read()                                # the job's own error, in its log
        assert f"skip {runs}/lh_aloha eval eval_{BROKEN}_1_n2: an input failed" in out
        assert not glob.glob(os.path.join(runs, "logs", f"*eval_{BROKEN}*"))  # never started
        by_ray, by_local = jobs.records_dir(jobs.Config(runs=runs)), jobs.records_dir(jobs.Config(runs=local))
        names = lambda root: {os.path.relpath(f, root) for f in glob.glob(os.path.join(root, "**", "*.json"),
                                                                           recursive=True)}
        broken = {f"lh_aloha/head_{BROKEN}.json", f"lh_aloha/eval_{BROKEN}_1_n2.json"}
        assert names(by_ray) == names(by_local) - broken
        read = lambda root, rel: json.load(open(os.path.join(root, rel)))
        head = f"lh_aloha/head_{REDONE}.json"
        hashes = {read(by_ray, head)["outcome"]["file_hash"]: read(by_local, head)["outcome"]["file_hash"]}
        for rel in sorted(names(by_ray) - {"invocations.json"}):  # the redone row's two, and those left as they were
            assert _comparable(read(by_ray, rel), hashes) == _comparable(read(by_local, rel), hashes), rel
        run = read(by_ray, "invocations.json")["runs"][-1]
        assert run["argv"][-2:] == ["--ray", "local"] and run["jobs_run"] == 3 and len(run["failed"]) == 2
    finally:
        shutil.rmtree(runs, ignore_errors=True)
        os.rename(local, runs)
