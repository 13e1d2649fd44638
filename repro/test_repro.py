"""The tests of the reproduction machinery: the experiments' plan and runner, the report, its figures,
the benchmark and the pipeline diagram (test_all.py tests the method itself).

    python -m pytest -q test_all.py repro
"""
import collections
import fnmatch
import glob
import importlib
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, field, fields, make_dataclass, replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

import cli
import data
import encoder
import envs
import head
import diffusion
import infer
import predictability
import train
import variants
from conftest import ROOT, run_script, tiny_table_args
from repro import bench, diagram, experiments, jobs, mechanism, peers, plots, records, render, report, roofline
from repro import test_readme
from repro import (branch_headroom, exp_ablations, exp_budget, exp_caching, exp_diagnostic, exp_main, exp_performance,
                   exp_predictability, exp_scale, exp_verify)

README = open(os.path.join(ROOT, "README.md")).read()
REPRO_MODULES = ["repro.experiments", "repro.report", "repro.bench", "repro.diagram"]  # the ones with a command line


# ----------------------------------------------------------------------------------------------
# the command lines: python -m repro.X from the repository root

# Runs `python -m <module> --help` for each module in ONE interpreter (each would otherwise pay torch's
# imports), in an order where no module runs as __main__ after another one imported it.
HELP_DRIVER = r"""
import contextlib, io, json, runpy, sys
for name in json.loads(sys.stdin.read()):
    out, err, code = io.StringIO(), io.StringIO(), 0
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        sys.argv = [name, "--help"]
        try:
            runpy.run_module(name, run_name="__main__", alter_sys=True)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else int(e.code is not None)
    print(json.dumps([code, out.getvalue(), err.getvalue()]), flush=True)
"""


def test_every_repro_command_help_exits_0_and_names_its_command():
    order = ["repro.diagram", "repro.bench", "repro.report", "repro.experiments"]  # experiments imports report
    assert sorted(order) == sorted(REPRO_MODULES)
    r = subprocess.run([sys.executable, "-c", HELP_DRIVER], input=json.dumps(order), capture_output=True, text=True,
                       cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    results = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(results) == len(order), r.stderr[-3000:]
    for name, (code, out, err) in zip(order, results):
        assert code == 0 and not err.strip(), f"{name} --help: exit {code}, stderr: {err}"
        assert out.startswith(f"usage: python -m {name} "), out[:200]


def readme_repro_commands():
    """(module, argv) of every `python -m repro.<module> ...` in README.md's code blocks."""
    found = []
    for block in re.findall(r"```[^\n]*\n(.*?)```", README, re.S):
        for part in re.split(r"&&|;|\n", block):
            if part.strip().startswith("python -m repro."):
                words = shlex.split(part, comments=True)
                found.append((words[2], words[3:]))
    return found


def test_readme_repro_commands_parse():
    """Each `python -m repro.X` command the README shows is accepted by that module's argument parser."""
    commands = readme_repro_commands()
    assert {m for m, _ in commands} >= {"repro.experiments", "repro.report"}
    for module, argv in commands:
        source = open(os.path.join(ROOT, *module.split(".")) + ".py").read()
        config_class = re.search(r"cli\.parse_config\((\w+)", source).group(1)
        try:
            cli.parse_config(getattr(importlib.import_module(module), config_class), argv)
        except SystemExit:
            pytest.fail(f"README command does not parse: python -m {module} {' '.join(argv)}")


def test_output_into_a_closed_pipe_ends_quietly(tmp_path):
    """`python -m repro.experiments --dry-run | head -1`: the reader stops early and the write fails with EPIPE.
    That is the user's choice, not our error: no traceback, and the SIGPIPE exit status a shell expects."""
    proc = subprocess.Popen([sys.executable, "-m", "repro.experiments", "--dry-run", "--only", "main",
                             "--task", "lh_aloha", "--runs", str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    proc.stdout.close()                          # gone before the plan is printed (its imports take seconds)
    err = proc.stderr.read()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err and "Exception ignored" not in err, err


def test_peak_rss_sees_an_allocation():
    base = bench.reset_peak_rss()
    block = np.ones(100 * 2 ** 20 // 8)  # 100 MB, touched
    del block
    assert bench.peak_rss() - base >= 90  # the peak, after the memory was given back


def test_bench_quick_writes_every_section(bench_quick):
    """conftest runs bench_quick_args in the background: every section reaches the JSON and its table."""
    runs, stdout = bench_quick
    saved = json.load(open(os.path.join(runs, "bench.json")))
    assert "bench done in" in stdout and (saved["config"]["histories"], saved["config"]["eval_envs"]) == ("16", 4)
    assert saved["command"].startswith("python -m repro.bench --out ") and " --quick " in saved["command"] \
        and saved["command"].endswith(" --peer-reps 1 --machine-reps 1")  # the flags given, in Config's order
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d", saved["finished"])  # the report dates its rows by it
    assert saved["table"] == json.loads(json.dumps(bench.table_rows(saved, (16,))))   # the table is the JSON's
    tags = {"caching": "caching", "verification": "verify", "rolling_buffer": "rolling", "environment": "env",
            "stages": "stages", "peers": "peers", "roofline": "machine"}  # JSON section -> its rows' tag in the table
    for section, tag in tags.items():
        assert section in saved and any(row[0] == tag for row in saved["table"]), section
    assert {"threads", "cores", "load_at_start"} <= set(saved["machine"])  # the host, which the report cites

    def numbers(x):
        if isinstance(x, dict):
            return [n for v in x.values() for n in numbers(v)]
        if isinstance(x, list):
            return [n for v in x for n in numbers(v)]
        return [x] if isinstance(x, (int, float)) and not isinstance(x, bool) else []
    for section in ("caching", "verification", "rolling_buffer", "environment"):
        vals = numbers(saved[section])
        assert vals and all(math.isfinite(v) and v >= 0 for v in vals), section
    c = saved["caching"]["by_history"]["16"]
    assert c["cached"]["samples_per_s"] > 0 and c["uncached"]["samples_per_s"] > 0
    assert c["uncached"]["peak_rss_delta_mb"] > c["cached"]["peak_rss_delta_mb"] > 0  # the encoder's activations
    assert set(saved["verification"]["ddim10"]) >= {"B1", "B5", "B10", "B5_over_B1"}
    assert set(saved["verification"]["ddim10_4envs"]) >= {"B1", "B10", "B10_over_B1"}
    assert set(saved["environment"]) == set(envs.TASKS)
    assert all(saved["stages"][s]["seconds"] is None and "not recorded" in saved["stages"][s]["note"]
               for s in ("demos", "encoder", "cache", "head", "eval"))  # no runs folder: nothing to read


def test_bench_quick_keeps_the_flags_given_on_the_command_line():
    """--quick replaces the knobs left at their defaults, never one given explicitly, even at its default value
    (`--quick --lever-steps 12` must run 12 steps, though 12 is the default)."""
    given = bench.flags_given(["--quick", "--lever-steps", "12", "--rounds=6"])
    assert given == {"quick", "lever_steps", "rounds"}
    cfg = bench.resolve(bench.Config(quick=True, lever_steps=12, rounds=6), given)
    assert (cfg.lever_steps, cfg.rounds, cfg.queries) == (12, 6, bench.QUICK["queries"])
    assert bench.resolve(bench.Config(quick=True)).lever_steps == bench.QUICK["lever_steps"] != 12
    assert bench.resolve(bench.Config(lever_steps=12), given).lever_steps == 12   # no --quick: nothing changes
    # the record's command: the flags given, with their values, and no other (--quick's own knobs stay implied)
    assert bench.command_line(cfg, given) == "python -m repro.bench --quick --rounds 6 --lever-steps 12"
    assert bench.command_line(bench.Config(), set()) == "python -m repro.bench"


def test_bench_levers_time_the_real_training_step():
    """--levers: each variant runs train.fit's cached step in this process; the baseline is 1.0x by definition,
    and its rows reach the table. (compile is left out here: inductor's compilation alone takes ~20-40 s.)"""
    cfg = bench.Config(levers="loops", lever_steps=3, rounds=1)  # the cheapest lever: fp32, no compile
    bench.check_config(cfg)
    res = bench.levers(cfg)
    assert list(res["by_lever"]) == ["as it is", "loops"] and res["To"] == 16 and res["batch"] == head.Config.batch_size
    base, loops = res["by_lever"]["as it is"], res["by_lever"]["loops"]
    assert base["speedup"] == 1.0 and base["step_ms"] > 0 and base["first_call_s"] > 0
    assert math.isclose(loops["speedup"], base["step_ms"] / loops["step_ms"], rel_tol=1e-9)
    rows = bench.lever_rows(res)
    assert [r[1] for r in rows] == ["To=16 cached step, as it is", "To=16 cached step, loops"]
    assert rows[1][3].endswith(f"; {loops['speedup']:.2f}x as it is")
    with pytest.raises(cli.UserError, match="--levers"):
        bench.check_config(bench.Config(levers="loops,fused"))


def test_diffusers_loops_match_our_sampler():
    """diffusers' DDPMScheduler and DDIMScheduler, configured as repro.peers does, driving our denoiser from the same
    generator, give our sampler's actions to 1e-5: the same betas, clipping, variance and steps."""
    pytest.importorskip("diffusers")
    model, _, To, H = bench.default_head()
    obs = torch.randn(3, To, model.cfg.obs_dim, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        memory = model.encode_obs(obs)
        denoise = lambda x, t: model(x, t, memory)
        for method, eta in (("ddpm", 0.0), ("ddim", 0.0), ("ddim", 1.0), ("ddim", 0.5)):  # infer.py --eta: DDIM's
            sched = diffusion.DiffusionSchedule(method=method, eta=eta)
            ours = sched.sample(denoise, (3, H, bench.A), torch.Generator().manual_seed(0))
            theirs = peers.diffusers_sample(sched, denoise, (3, H, bench.A), torch.Generator().manual_seed(0))
            assert ours.abs().max() > 0.5 and (ours - theirs).abs().max() < 1e-5, (method, eta)
        # diffusers' DDIM runs our 10 timesteps, 11 apart (its own spacings would step 10 apart)
        ddim = peers.diffusers_scheduler(diffusion.DiffusionSchedule(method="ddim"))[0]
        assert ddim.timesteps.tolist() == [99, 88, 77, 66, 55, 44, 33, 22, 11, 0]


def test_peer_network_has_the_heads_size_and_masks():
    """The TransformerForDiffusion-style peer: within 0.1% of our parameters, and its memory mask is ours, so a past
    token cannot read later frames there either (its output at token 0 ignores observation 1 onwards)."""
    model, _, To, H = bench.default_head()
    peer = peers.TFDPeer(model.cfg).eval()
    n_ours, n_peer = (sum(p.numel() for p in m.parameters()) for m in (model, peer))
    assert abs(n_peer - n_ours) / n_ours < 1e-3
    obs = torch.randn(2, To, model.cfg.obs_dim)
    later = obs.clone()
    later[:, 1:] += 1.0
    x, t = torch.randn(2, H, bench.A), torch.tensor([5, 50])
    with torch.no_grad():
        a, b = peer(x, t, obs), peer(x, t, later)
    assert torch.allclose(a[:, 0], b[:, 0], atol=1e-6) and not torch.allclose(a[:, -1], b[:, -1], atol=1e-3)


def test_bench_peers_without_diffusers_say_they_skipped(monkeypatch):
    """No diffusers: the peer rows keep our network against the peer's, and one row says the loops were skipped."""
    monkeypatch.setattr(peers, "have_diffusers", lambda: False)
    cfg = bench.Config(peer_sizes="32x1", peer_reps=1)
    rows = bench.peer_rows(bench.peer_comparison(cfg))
    assert any("TFD peer" in r[1] for r in rows) and not any("diffusers" in r[1] and "ours" in r[1] for r in rows)
    assert rows[-1][0] == "peers" and "skipped" in rows[-1][3]
    for bad in ("64", "64x", "30x2", "64x3,0x1"):
        with pytest.raises(cli.UserError, match="--peer-sizes"):
            bench.check_config(bench.Config(peer_sizes=bad))


def test_roofline_counts_the_cpu_attention_and_replays_every_kernel():
    """FlopCounterMode knows only CUDA's attention kernels: roofline registers the CPU's, so a query's FLOPs are
    its matmuls' plus its attention's, and the replay of its kernels takes time."""
    from torch.utils.flop_counter import FlopCounterMode
    q = torch.randn(2, 4, 32, 16)
    with FlopCounterMode(display=False) as fc:
        torch.nn.functional.scaled_dot_product_attention(q, q, q, is_causal=True)
    assert fc.get_total_flops() == 4 * 2 * 4 * 32 * 32 * 16  # QK^T and AV
    query = roofline.query(2, 3)
    calls = roofline.record_kernels(query)
    ops = {str(func.overloadpacket) for func, _, _ in calls}
    assert {"aten.addmm", "aten._scaled_dot_product_flash_attention_for_cpu"} <= ops
    assert roofline.count_flops(query) > 0 and roofline.replay_seconds(calls, 1) > 0 and query.passes == 10


def test_pipeline_png_is_what_diagram_py_draws():
    committed = Image.open(os.path.join(ROOT, "assets", "pipeline.png")).convert("RGB")
    drawn = diagram.draw()
    assert committed.size == drawn.size and committed.tobytes() == drawn.tobytes(), \
        "assets/pipeline.png is stale: redraw it with python -m repro.diagram"


def test_branch_runs_share_their_past_and_the_pick_s_own_branch_is_the_rollout(tmp_path, tiny_runs, monkeypatch):
    """--branch-at: the B branch runs of an episode are one run up to the branch, they log the same PTP pick, and
    at chunk 8 (BRANCH_STEPS, so the branch runs one chunk) the run of the pick's own candidate IS the plain
    rollout, while another candidate's departs from it at the branch. repro.branch_headroom's values are the
    runs' outcomes."""
    runs, name = str(tmp_path), "head_h4_ptp_w16_l1_nh2_s0.pt"
    monkeypatch.setattr(envs.LhAloha, "max_steps", 24)  # the branch (steps 8-15) and 8 steps after it
    os.makedirs(os.path.join(runs, "lh_aloha"))
    for f in ("encoder.pt", name):
        shutil.copy(os.path.join(tiny_runs, "lh_aloha", f), os.path.join(runs, "lh_aloha", f))
    cfg = infer.Config(task="lh_aloha", runs=runs, head=os.path.join(runs, "lh_aloha", name), samples=3, chunk=8,
                       episodes=2, method="ddim", denoise_steps=2, gifs=0, branch_at=8)
    assert variants.BRANCH_STEPS == cfg.chunk
    plain = infer.evaluate(replace(cfg, branch_at=-1), quiet=True)
    evals = branch_headroom.branch_evals(cfg)
    def acts(run, summary):  # the executed actions of each episode of a run: [(steps, A)] * episodes
        npz = np.load(infer.output_stem(run, infer.head_name_of(run.head)) + ".npz")
        return np.split(npz["action"], np.cumsum([ep["steps"] for ep in summary["episodes"]])[:-1])
    base, picks = acts(replace(cfg, branch_at=-1), plain), evals[0]["branch"]["ptp_pick"]
    assert plain["branch"] is None and all(e["branch"]["ptp_pick"] == picks for e in evals) and None not in picks
    for b, e in enumerate(evals):
        for i, (mine, theirs) in enumerate(zip(acts(replace(cfg, branch_candidate=b), e), base)):
            assert np.array_equal(mine[:8], theirs[:8])                           # one run up to the branch
            assert np.array_equal(mine, theirs) == (b == picks[i]), (b, i)        # the pick's own branch: the rollout
    res = branch_headroom.headroom(evals)
    assert res["episodes"] == 2 and res["pick"] == np.mean([ep["success"] for ep in plain["episodes"]])
    assert res["random"] <= res["oracle"] and np.shape(res["values"]) == (2, 3)
    # the report reads the group back from the records of the B by-hand evaluations, and only a complete one
    recs = {records.record_relpath(runs, f): {"outcome": json.load(open(f))}
            for f in glob.glob(os.path.join(runs, "lh_aloha", "eval_*_branch8c*.json"))}
    R = SimpleNamespace(store=SimpleNamespace(all=recs), used=[])
    line = branch_headroom.report_lines(R)[0].split("\n\n")[1]  # the header, then one line per group
    assert "chunk 8, branch at step 8: 2 episodes still running there" in line and len(R.used) == 3
    assert f"of the pick {res['pick']:.3f}" in line and "`python -m repro.branch_headroom --task lh_aloha " in line
    del recs[min(recs)]
    assert branch_headroom.report_lines(SimpleNamespace(store=SimpleNamespace(all=recs), used=[])) == []
    with pytest.raises(cli.UserError, match="--chunk"):
        variants.check_eval(replace(cfg, chunk=3))
    with pytest.raises(cli.UserError, match="--select ptp"):
        variants.check_eval(replace(cfg, select="random"))


def test_pipeline_diagram_names_the_files_a_run_writes(tiny_runs):
    written = os.listdir(os.path.join(tiny_runs, "lh_aloha"))
    patterns = [re.sub(r"<[^>]+>", "*", f) for files, _ in diagram.ARTEFACTS for f in files]
    for p in patterns:
        assert any(fnmatch.fnmatch(f, p) for f in written), f"the diagram names {p}, which no stage writes"
    for f in written:
        assert any(fnmatch.fnmatch(f, p) for p in patterns), f"{f} is written but missing from the diagram"
    assert [script for script, _, _ in diagram.STAGES] == ["data.py", "encoder.py", "cache.py", "head.py", "infer.py"]
    assert all(os.path.exists(os.path.join(ROOT, script)) for script, _, _ in diagram.STAGES)


def test_experiments_plan_pairs_every_policy_and_shares_jobs(monkeypatch):
    cfg = jobs.Config()
    plan = jobs.build_plan(cfg, jobs.EXPERIMENTS, jobs.TASKS)
    assert len({e["key"] for e in plan.evals}) == sum(1 for j in plan.jobs.values() if j.argv[0] == "infer.py")
    users = {e["exp"] for e in plan.evals if e["head_key"] == "runs/lh_aloha head h16_ptp_s0"}
    assert users == set(jobs.EXPERIMENTS) - {"scale", "verify", "performance"}  # trained once; those three have
    own = {"verify": "runs/verify/lh_aloha head h16_ptp_s0",                     # folders of their own
           "performance": "runs/recipe_today_e0/lh_aloha head h16_ptp_s0"}
    assert all(any(e["exp"] == x and e["head_key"] == k for e in plan.evals) for x, k in own.items())
    confirmed = {(t, s[1], s[2]) for t, s in exp_verify.CONFIRMED}  # (task, head, chunk)
    for e in plan.evals:  # every eval: the same held-out seeds, the first 50 of them where a result is confirmed
        argv, confirming = plan.jobs[e["key"]].argv, e["episodes"] != 50
        assert argv[argv.index("--episodes") + 1] == str(e["episodes"]) and "--seed" not in argv
        assert not confirming or (e["episodes"] == exp_verify.CONFIRM_EPISODES and e["exp"] == "verify"
                                  and (e["task"], e["name"][:-3] + "_s0", e["chunk"]) in confirmed)
        assert e["head_key"] in plan.jobs[e["key"]].deps
    confirming = [e for e in plan.evals if e["episodes"] == exp_verify.CONFIRM_EPISODES]  # each B, both picks
    assert len(confirming) == len(confirmed) * exp_verify.CONFIRM_SEEDS * (2 * len(exp_verify.SAMPLES) - 1)
    assert {e["name"][-3:] for e in confirming} == {f"_s{s}" for s in range(exp_verify.CONFIRM_SEEDS)}
    with pytest.raises(cli.UserError, match="--only"):
        jobs.parse_list("main,nope", jobs.EXPERIMENTS, "--only")
    rows = jobs.build_plan(jobs.Config(seeds=3, rows="h16_ptp,h16_reg_noptp"), ["main"], ["lh_square"])
    assert [e["name"] for e in rows.evals] == [f"h16_{k}_s{s}" for s in range(3) for k in ("ptp", "reg_noptp")]
    rows = jobs.build_plan(jobs.Config(seeds=3, rows="h16_noptp_nz64,h16_ptp_nz64"), ["scale"], ["lh_square"])
    assert [e["name"] for e in rows.evals] == [f"h16_{k}_nz64_s{s}" for s in range(3) for k in ("ptp", "noptp")]
    assert [jobs.main_row_name("x", kw) for _, kw in jobs.MAIN] == [
        "h16_ptp", "h16_noptp", "h2_ptp", "h16_noptp_zeroin", "h16_reg_ptp", "h16_reg_noptp", "h2_reg_ptp"]
    with pytest.raises(cli.UserError, match="--rows: unknown 'h16_foo'"):
        experiments.main(jobs.Config(only="main", rows="h16_ptp,h16_foo", dry_run=True))
    variant = jobs.build_plan(jobs.Config(), jobs.EXPERIMENTS, ["lh_aloha_region"])  # the main table only
    assert {e["exp"] for e in variant.evals} == {"main"} and len(variant.evals) == len(jobs.MAIN)
    assert "lh_aloha_region" not in {e["task"] for e in plan.evals}                 # not in the default tasks
    with pytest.raises(cli.UserError, match="--task lh_aloha_region: runs the main table only"):
        experiments.main(jobs.Config(only="verify", task="lh_aloha_region", dry_run=True))
    # verify: closed loop (chunk 1) samples with DDIM-10 for its cost, in its own files, for the PTP head and its
    # no-mask twin; the under-trained head at chunk 8 keeps DDPM
    verify = [e for e in plan.evals if e["exp"] == "verify" and e["task"] == "lh_aloha"]
    assert len(verify) == 91 and {e["sampler"] for e in verify if e["chunk"] == 1} == {"ddim10", "ddim10_eta1"}
    assert sorted((e["name"], e["chunk"], e["sampler"], e["action_noise"]) for e in verify) == sorted(
        [("h16_ptp_s0", 1, "ddim10", 0.0)] * 7 + [("h16_ptp_nomask_s0", 1, "ddim10", 0.0)] * 7
        + [(f"h16_ptp_s0_{n}steps", 8, "ddpm", 0.0) for n in (200, 400, 1000)] * 7
        + [("h16_ptp_hideprop_s0", 1, "ddim10", 0.0)] * 7
        + [("h16_ptp_hideprop_s0", 1, "ddim10_eta1", 0.0)] * 7 + [("h16_ptp_hideprop_s0", 8, "ddpm", 0.0)] * 7
        + [("h16_ptp_s0", 8, "ddpm", exp_verify.NOISE)] * 7 + [("h16_ptp_s0", 1, "ddim10", exp_verify.NOISE)] * 7
        + [("h16_ptp_modes_s0", 8, "ddpm", 0.0)] * 7 + [("h16_ptp_modes_s0", 1, "ddim10", 0.0)] * 7
        + [("h16_ptp_st1_s0", 1, "ddim10_eta1", 0.0)] * 7)
    assert {e["runs"] for e in verify if e["name"] != exp_verify.MODES} == {os.path.join("runs", jobs.VERIFY_RUNS)}
    modes = plan.jobs[plan.jobs[next(e["head_key"] for e in verify if e["name"] == exp_verify.MODES)].deps[0]]
    assert plan.jobs[modes.deps[0]].deps[0].endswith("lh_aloha demos")  # head <- cache <- encoder <- two-style demos
    assert plan.jobs[plan.jobs[modes.deps[0]].deps[0]].command == \
        f"python data.py --task lh_aloha --styles 2 --runs {os.path.join('runs', jobs.VERIFY_MODES_RUNS)}"
    assert not [e for e in plan.evals if e["task"] == "square" and e["name"] == exp_verify.MODES]  # one style
    nomask = plan.jobs[next(e["head_key"] for e in verify if e["name"] == "h16_ptp_nomask_s0")].argv
    assert "--no-obs-mask" in nomask and "--past-tokens" not in nomask
    for e in verify:
        argv = plan.jobs[e["key"]].argv
        ddim, eta = e["sampler"].startswith("ddim10"), e["sampler"].endswith("_eta1")
        stem = e["stem"].removesuffix(f"_actnoise{e['action_noise']:g}")  # a noisy eval's name ends with its noise
        assert ("--method" in argv) == ddim and stem.endswith("_" + e["sampler"]) == ddim, argv
        if ddim:
            assert argv[argv.index("--method") + 1:argv.index("--method") + 4] == ["ddim", "--denoise-steps", "10"]
        parsed = cli.parse_config(infer.Config, argv[1:])
        assert (parsed.method, parsed.eta) == ("ddim" if ddim else "ddpm", 1.0 if eta else 0.0)
    assert {e["sampler"] for e in plan.evals if e["exp"] not in ("verify", "performance")} == {"ddpm"}
    # performance: each recipe lever at each encoder seed, B = 5 as the quickstart; today's too in a folder of its own
    perf = [e for e in plan.evals if e["exp"] == "performance"]
    assert len(perf) == len(exp_performance.LEVERS) * min(plan.cfg.seeds, jobs.RECIPE_SEEDS) > 0
    assert {e["samples"] for e in perf} == {5}
    assert perf[0]["runs"] == os.path.join(plan.cfg.runs, jobs.recipe_runs("today", 0)) and perf[3]["runs"] == os.path.join(plan.cfg.runs, jobs.recipe_runs("enc_half", 0))
    combined = perf[4]  # all three levers: the half-steps encoder's folder, a half-steps head, DDIM-10
    assert (combined["runs"], combined["sampler"]) == (perf[3]["runs"], "ddim10") and "2000steps" in combined["key"]
    b64 = plan.jobs[f"{plan.cfg.runs}/{jobs.recipe_runs('enc_b64', 0)}/lh_aloha encoder"].argv
    assert b64[b64.index("--batch-size") + 1] == "64" and b64[b64.index("--steps") + 1] == "2500" and "--seed" not in b64
    # budget: the three diffusion rows again at each of BUDGETS, beside the main heads' own (shared) evals
    budget = [e for e in plan.evals if e["exp"] == "budget"]
    assert {e["task"] for e in budget} == set(jobs.BUDGET_TASKS)
    main_keys = {e["key"] for e in plan.evals if e["exp"] == "main"}
    for task in jobs.BUDGET_TASKS:
        names = [e["name"] for e in budget if e["task"] == task]
        assert names == [f"{row}{suffix}" for row in ("h16_ptp_s0", "h16_noptp_s0", "h2_ptp_s0")
                         for suffix in ("", "_lr1e-3_6000steps", "_lr1e-3_12000steps")]
    want = {"": (None, None), "_lr1e-3_6000steps": ("6000", "0.001"), "_lr1e-3_12000steps": ("12000", "0.001")}
    for e in budget:
        argv = plan.jobs[e["head_key"]].argv
        flag = lambda f: argv[argv.index(f) + 1] if f in argv else None
        suffix = next((x for x in want if x and e["name"].endswith(x)), "")
        assert (flag("--steps"), flag("--lr")) == want[suffix], (e["name"], argv)
        assert (e["key"] in main_keys) == (suffix == "")                  # the main recipe's evals are main's own
    # scale: the pair with the larger decoder on the paper's demo count, the default decoder on it where it is
    # not ours, with nuisance features and with the paper's dropout; each command parses back to the head it names
    # and on an encoder of its own trained with that dropout, in its own folder
    scale = {(e["task"], e["name"]) for e in plan.evals if e["exp"] == "scale" and e["runs"] == "runs"}
    assert scale == {("lh_aloha", f"h16_{k}_{v}_s0") for k in ("ptp", "noptp") for v in ("w128_l4_e50", "e50", "nz64", "do0.3")} \
        | {("lh_square", f"h16_{k}_{v}_s0") for k in ("ptp", "noptp") for v in ("w128_l4", "nz64", "do0.3")}
    own = os.path.join("runs", jobs.ENCODER_DROPOUT_RUNS)
    assert {(e["task"], e["name"]) for e in plan.evals if e["exp"] == "scale" and e["runs"] == own} == \
        {(t, f"h16_{k}_s0") for t in jobs.BUDGET_TASKS for k in ("ptp", "noptp")}
    assert plan.jobs[f"{own}/lh_square encoder"].argv == ["encoder.py", "--task", "lh_square", "--dropout", "0.3",
                                                          "--runs", own]
    assert plan.jobs[f"runs/{jobs.ABLATION_RUNS}/lh_square encoder"].argv[3] == "--no-ptp"
    rows = jobs.build_plan(jobs.Config(rows=f"{jobs.ENCODER_DROPOUT_RUNS}/h16_noptp"), ["scale"], ["lh_aloha"])
    assert [(e["name"], e["runs"]) for e in rows.evals] == [("h16_noptp_s0", own)]
    for e in (e for e in plan.evals if e["exp"] == "scale"):
        argv = plan.jobs[e["head_key"]].argv
        got = cli.parse_config(head.Config, argv[1:])
        assert head.variant_name(replace(got, past_tokens=15 if got.past_tokens < 0 else 0, future=16)) == e["name"], argv
    plan2 = jobs.build_plan(jobs.Config(seeds=2), ["budget"], ["lh_aloha"])  # a row's seeds in turn
    assert [e["name"] for e in plan2.evals][:6] == ["h16_ptp_s0", "h16_ptp_s0_lr1e-3_6000steps",
                                                    "h16_ptp_s0_lr1e-3_12000steps", "h16_ptp_s1",
                                                    "h16_ptp_s1_lr1e-3_6000steps", "h16_ptp_s1_lr1e-3_12000steps"]
    assert exp_budget.budget_recipes(4000) == [(head.Config.lr, 4000), (1e-3, 6000), (1e-3, 12000)]
    monkeypatch.setattr(head.Config, "lr", 1e-3)   # when the main recipe is one of BUDGETS, it runs once
    assert exp_budget.budget_recipes(6000) == [(1e-3, 6000), (1e-3, 12000)]


# Recorded from the plan before the experiments were split into modules (commit d026c16, report.full_plan over
# jobs.Config()): a few jobs of each experiment, in plan order, with the experiment that owns each.
PLAN_COMMANDS = [
    ('runs/lh_aloha encoder', 'main',
     'python encoder.py --task lh_aloha --runs runs'),
    ('runs/lh_aloha cache', 'main',
     'python cache.py --task lh_aloha --runs runs'),
    ('runs/lh_aloha head h16_ptp_s0', 'main',
     'python head.py --task lh_aloha --history 16 --runs runs'),
    ('runs/lh_aloha eval eval_h16_ptp_s0_1', 'main',
     'python infer.py --task lh_aloha --head runs/lh_aloha/head_h16_ptp_s0.pt --samples 1 --episodes 50'
     ' --gifs 8 --runs runs'),
    ('runs/lh_aloha head h16_noptp_zeroin_s0', 'main',
     'python head.py --task lh_aloha --history 16 --past-tokens 0 --zero-unsupervised --runs runs'),
    ('runs/square head h2_reg_ptp_s2', 'main',
     'python head.py --task square --history 2 --regression --seed 2 --runs runs'),
    ('runs/lh_aloha_region head h16_noptp_s1', 'main',
     'python head.py --task lh_aloha_region --history 16 --past-tokens 0 --seed 1 --runs runs'),
    ('runs/lh_square head h4_ptp_s0', 'history',
     'python head.py --task lh_square --history 4 --runs runs'),
    ('runs/lh_square eval eval_h4_ptp_s0_1', 'history',
     'python infer.py --task lh_square --head runs/lh_square/head_h4_ptp_s0.pt --samples 1 --episodes 50'
     ' --gifs 8 --runs runs'),
    ('runs/lh_aloha eval eval_h16_noptp_s0_1_shuffle', 'diagnostic',
     'python infer.py --task lh_aloha --head runs/lh_aloha/head_h16_noptp_s0.pt --samples 1'
     ' --corrupt-history shuffle --episodes 50 --gifs 8 --runs runs'),
    ('runs/square head h16_noptp_hideprop_s1', 'diagnostic',
     'python head.py --task square --history 16 --past-tokens 0 --seed 1 --hide-past-proprio --runs runs'),
    ('runs/verify/lh_aloha eval eval_h16_ptp_s0_10_random_chunk1_ddim10', 'verify',   # verify's own folder
     'python infer.py --task lh_aloha --head runs/verify/lh_aloha/head_h16_ptp_s0.pt --samples 10 --select random'
     ' --chunk 1 --method ddim --denoise-steps 10 --episodes 50 --gifs 8 --runs runs/verify'),
    ('runs/verify/lh_aloha head h16_ptp_nomask_s2', 'verify',
     'python head.py --task lh_aloha --history 16 --seed 2 --no-obs-mask --runs runs/verify'),
    ('runs/verify/lh_aloha eval eval_h16_ptp_s0_5_random_chunk1_ddim10_actnoise0.005', 'verify',
     'python infer.py --task lh_aloha --head runs/verify/lh_aloha/head_h16_ptp_s0.pt --samples 5 --select random'
     ' --chunk 1 --method ddim --denoise-steps 10 --action-noise 0.005 --episodes 50 --gifs 8 --runs runs/verify'),
    ('runs/verify/lh_square head h16_ptp_s0_1000steps', 'verify',
     'python head.py --task lh_square --history 16 --steps 1000 --name h16_ptp_s0_1000steps --runs runs/verify'),
    ('runs/verify/square eval eval_h16_ptp_s0_1000steps_5', 'verify',
     'python infer.py --task square --head runs/verify/square/head_h16_ptp_s0_1000steps.pt --samples 5 --episodes'
     ' 50 --gifs 8 --runs runs/verify'),
    ('runs/lh_aloha head h16_ptp_c7_s0', 'predictability',
     'python head.py --task lh_aloha --history 16 --past-tokens 7 --runs runs'),
    ('runs/lh_aloha predictability', 'predictability',
     'python predictability.py --task lh_aloha --rollouts runs/lh_aloha/eval_h16_ptp_s0_1.npz'
     ',runs/lh_aloha/eval_h16_noptp_s0_1.npz,runs/lh_aloha/eval_h2_ptp_s0_1.npz'
     ',runs/lh_aloha/eval_h16_noptp_zeroin_s0_1.npz,runs/lh_aloha/eval_h16_reg_ptp_s0_1.npz'
     ',runs/lh_aloha/eval_h16_reg_noptp_s0_1.npz,runs/lh_aloha/eval_h2_reg_ptp_s0_1.npz'
     ',runs/lh_aloha/eval_h16_ptp_c7_s0_1.npz --out runs/lh_aloha/predictability.json --runs runs'),
    ('runs/lh_square head h16_ptp_s0_nocache_150steps', 'caching',
     'python head.py --task lh_square --history 16 --steps 150 --no-cache --name'
     ' h16_ptp_s0_nocache_150steps --runs runs'),
    ('runs/square head h16_ptp_s0_300steps', 'caching',
     'python head.py --task square --history 16 --steps 300 --name h16_ptp_s0_300steps --runs runs'),
    ('runs/ablation_encoder_noptp/lh_aloha encoder', 'ablations',
     'python encoder.py --task lh_aloha --no-ptp --runs runs/ablation_encoder_noptp'),
    ('runs/ablation_encoder_noptp/lh_aloha head h16_ptp_s0', 'ablations',
     'python head.py --task lh_aloha --history 16 --runs runs/ablation_encoder_noptp'),
    ('runs/lh_square head h16_noptp_pa_s1', 'ablations',
     'python head.py --task lh_square --history 16 --past-tokens 0 --seed 1 --past-actions --runs runs'),
    ('runs/square eval eval_h2_ptp_s0_1_chunk1', 'ablations',
     'python infer.py --task square --head runs/square/head_h2_ptp_s0.pt --samples 1 --chunk 1 --episodes'
     ' 50 --gifs 8 --runs runs'),
    ('runs/lh_aloha eval eval_h2_ptp_s1_lr1e-3_6000steps_1', 'budget',
     'python infer.py --task lh_aloha --head runs/lh_aloha/head_h2_ptp_s1_lr1e-3_6000steps.pt --samples 1'
     ' --episodes 50 --gifs 8 --runs runs'),
    ('runs/lh_square head h16_ptp_s0_lr1e-3_12000steps', 'budget',
     'python head.py --task lh_square --history 16 --steps 12000 --lr 0.001 --name'
     ' h16_ptp_s0_lr1e-3_12000steps --runs runs'),
    ('runs/lh_aloha head h16_ptp_w128_l4_e50_s0', 'scale',
     'python head.py --task lh_aloha --history 16 --width 128 --layers 4 --episodes 50 --runs runs'),
    ('runs/scale_encoder_dropout/lh_aloha head h16_noptp_s0', 'scale',
     'python head.py --task lh_aloha --history 16 --past-tokens 0 --runs runs/scale_encoder_dropout'),
    ('runs/lh_aloha eval eval_h16_noptp_nz64_s1_1', 'scale',
     'python infer.py --task lh_aloha --head runs/lh_aloha/head_h16_noptp_nz64_s1.pt --samples 1'
     ' --episodes 50 --gifs 8 --runs runs'),
    ('runs/scale_encoder_dropout/lh_square encoder', 'scale',
     'python encoder.py --task lh_square --dropout 0.3 --runs runs/scale_encoder_dropout'),
    ('runs/lh_square head h16_noptp_do0.3_s2', 'scale',
     'python head.py --task lh_square --history 16 --past-tokens 0 --seed 2 --dropout 0.3 --runs runs'),
    ('runs/recipe_today_e1/lh_aloha eval eval_h16_ptp_s0_5_ddim10', 'performance',
     'python infer.py --task lh_aloha --head runs/recipe_today_e1/lh_aloha/head_h16_ptp_s0.pt --samples 5 --method'
     ' ddim --denoise-steps 10 --episodes 50 --gifs 8 --runs runs/recipe_today_e1'),
    ('runs/recipe_enc_b64_e2/lh_aloha encoder', 'performance',
     'python encoder.py --task lh_aloha --batch-size 64 --seed 2 --steps 2500 --runs runs/recipe_enc_b64_e2'),
]


def test_full_plan_commands_are_the_recorded_ones():
    """Splitting the experiments into modules and generating the commands from the stages' Configs changed no
    job: each recorded job is in the full plan with its experiment and its command. The plan adds them
    experiment by experiment in the document's order (the folder of exp_<name>.py files is the registry), each
    experiment's in its recorded order."""
    plan = report.full_plan(jobs.Config())
    keys = list(plan.jobs)
    for key, exp, command in PLAN_COMMANDS:
        assert key in plan.jobs, key
        assert (plan.jobs[key].experiment, plan.jobs[key].command) == (exp, command), key
    rank = {name: i for i, name in enumerate(jobs.EXPERIMENTS)}
    recorded = sorted(PLAN_COMMANDS, key=lambda row: rank[row[1]])  # stable: each experiment's own order kept
    assert [k for k in keys if k in {k for k, _, _ in PLAN_COMMANDS}] == [k for k, _, _ in recorded]
    assert {m.NAME for m in jobs.modules()} == {e for _, e, _ in PLAN_COMMANDS} == set(jobs.EXPERIMENTS)
    assert [m.NAME for m in jobs.modules()] == list(jobs.EXPERIMENTS) == sorted(
        jobs.EXPERIMENT_FILES, key=lambda n: min(place for place, *_ in importlib.import_module(f"repro.exp_{n}").SECTIONS))
    assert [(exp, heading) for exp, _, heading in render.sections()] == [  # the document's order, as before the split
        ("main", "## 1. "), ("main", "## 1b. "), ("main", "## The mechanism"), ("predictability", "## 2. "),
        ("history", "## 3. "), ("verify", "## 4. "), ("caching", "## 5. "), ("ablations", "## 6. "),
        ("diagnostic", "## 7. "), ("budget", "## 8. "), ("scale", "## 9. "), ("performance", "## 10. ")]


def test_stage_commands_round_trip_through_their_configs():
    """Every head, evaluation and encoder command of the full plan is generated from the stage's Config, and
    parses back to that Config (cli.parse_config, as the stage reads its flags); generating it again from the
    parsed Config gives the same command."""
    plan = report.full_plan(jobs.Config(seeds=2, head_steps=3000, head_batch=64, encoder_steps=7, episodes=9))
    made = {"head.py": jobs.head_args, "infer.py": jobs.eval_args}
    seen = collections.Counter()
    for job in plan.jobs.values():
        stage = {"head.py": head.Config, "infer.py": infer.Config, "encoder.py": encoder.Config}.get(job.argv[0])
        if stage is None:
            continue
        got = cli.parse_config(stage, job.argv[1:])
        assert got == job.config, job.command
        if job.argv[0] in made:
            assert made[job.argv[0]](got) == job.argv
        seen[job.argv[0]] += 1
    assert min(seen.values()) > 0 and len(seen) == 3, seen


def test_head_args_spells_every_field_that_differs_from_its_default():
    """A head.Config with every field changed round-trips (a bool as a switch, a float by :g), and a field
    head.py gains reaches the command with no change in repro/: its flag comes after the known ones, before
    --name and --runs."""
    def other(f):
        v = f.default
        return True if isinstance(v, bool) else v + 1 if isinstance(v, int) else v * 2 if isinstance(v, float) \
            else v + "x"
    cfg = head.Config(**{f.name: other(f) for f in fields(head.Config)})
    argv = jobs.head_args(cfg)
    assert cli.parse_config(head.Config, argv[1:]) == cfg
    assert argv[:5] == ["head.py", "--task", cfg.task, "--history", str(cfg.history)]
    assert argv[-4:] == ["--name", cfg.name, "--runs", cfg.runs] and "--resume" in argv
    assert jobs.head_args(head.Config()) == ["head.py", "--task", "lh_aloha", "--history", "16", "--runs", "runs"]
    newer = make_dataclass("Config", [("new_lever", float, field(default=0.0))], bases=(head.Config,))
    argv = jobs.head_args(newer(task="square", new_lever=0.25, name="h16_lever", seed=1))
    assert argv == ["head.py", "--task", "square", "--history", "16", "--seed", "1", "--new-lever", "0.25",
                    "--name", "h16_lever", "--runs", "runs"]
    assert cli.parse_config(newer, argv[1:]).new_lever == 0.25


def test_experiments_skip_only_what_was_trained_with_the_same_settings():
    """A job counts as done only when its checkpoint was trained with every setting the plan wants: a head
    of another --lr (say the default changed) is retrained; one that only logged differently is not."""
    want = jobs.head_resolved(head.Config(task="lh_aloha", history=16, steps=6000))
    got = {**asdict(want), "device": "cuda", "log_every": 10, "name": "h16_ptp_s0"}
    assert jobs.same_config(got, want)
    assert not jobs.same_config({**got, "lr": want.lr * 1.5}, want)
    assert not jobs.same_config({**got, "steps": 4000}, want)
    older = {k: v for k, v in got.items() if k != "past_actions"}      # a checkpoint from before that flag
    assert jobs.same_config(older, want)
    assert not jobs.same_config(older, replace(want, past_actions=True))
    enc = encoder.Config()
    assert not jobs.same_config({**asdict(enc), "batch_size": 64}, enc)


def test_experiments_evaluate_each_head_before_training_the_next():
    """The start order of run_jobs, replayed with one job at a time and every job finishing at once: the
    encoder and cache first, then each head followed at once by its evaluation (not all heads first)."""
    plan = jobs.build_plan(jobs.Config(seeds=2), ["main"], ["lh_aloha"])
    waiting = {k: len(experiments.dependents(plan, k)) for k in plan.jobs}
    done, order = set(), []
    while len(done) < len(plan.jobs):
        ready = [k for k in plan.jobs if k not in done and all(d in done for d in plan.jobs[k].deps)]
        k = experiments.start_order(plan, ready, waiting)[0]
        done.add(k)
        order.append(k)
    assert order[:2] == ["runs/lh_aloha encoder", "runs/lh_aloha cache"]
    heads = [i for i, k in enumerate(order) if " head " in k]
    assert len(heads) == 2 * len(jobs.MAIN)
    for i in heads:                                                      # head, its eval, head, its eval ...
        assert " eval " in order[i + 1] and order[i + 1] in experiments.dependents(plan, order[i])
    assert order[2] == "runs/lh_aloha head h16_ptp_s0"                  # plan order among equal heads
    names = [order[i].split(" head ")[1] for i in heads]                 # the h16 heads, then the h2 ones
    h16 = 2 * sum(kw["history"] == 16 for _, kw in jobs.MAIN)
    assert all(n.startswith("h16_") for n in names[:h16]) and all(n.startswith("h2_") for n in names[h16:])


def test_experiments_start_the_uncached_heads_by_their_real_cost():
    """An uncached step runs the encoder on every frame of the window: the 300-step uncached head is the
    caching experiment's longest job and starts before the cached ones, not last beside an idle core."""
    plan = jobs.build_plan(jobs.Config(), ["caching"], ["lh_aloha"])
    heads = {k.split(" head ")[1]: k for k in plan.jobs if " head " in k}
    order = experiments.start_order(plan, list(heads.values()), {k: 1 for k in heads.values()})
    assert order[0] == heads[f"h16_ptp_s0_nocache_{max(exp_caching.UNCACHED_STEPS)}steps"], order


def test_experiments_redo_a_done_job_whose_input_was_just_redone():
    """An evaluation whose file matches the head on disk counts as done when the run starts, while that head
    is about to be retrained (say at another --head-steps). Once the new head exists, the evaluation must
    run again; a job whose check still passes on the new input (heads on a rebuilt, identical cache) not."""
    plan = jobs.Plan(jobs.Config())
    head_version = {"on disk": 0}
    job = lambda key, deps, check: plan.add(jobs.Job(key, [key], "main", deps, check))
    h = job("head", [], lambda: head_version["on disk"] == 1)
    job("eval", [h], lambda: head_version["on disk"] == 0)              # made from the old head
    job("gif", [h], lambda: True)                                       # still matches the new head
    job("eval of eval", ["eval"], lambda: True)
    done = {"eval", "gif", "eval of eval"}
    head_version["on disk"] = 1                                         # the head was retrained
    assert experiments.redo_after(plan, h, done, _Records({})) == ["eval"]
    assert done == {"gif", "eval of eval"}                              # rechecked when "eval" is redone
    done = {"eval", "gif"}
    assert experiments.redo_after(plan, h, done, _Records({"eval": True})) == []  # its record still counts


class _Records:
    """A stand-in records.Store: the jobs with a record (a cache has none) and whether it counts."""
    def __init__(self, counts):
        self.counts = counts

    def relpath(self, key):
        return None if "cache" in key else key

    def get(self, key):
        return self.counts.get(key)


def test_a_fresh_clone_runs_only_what_its_records_lack():
    """No artefact is under runs/, the old head and its eval are on record: only the new head runs, with the
    encoder and the cache it needs; nothing runs when every leaf is on record."""
    plan = jobs.Plan(jobs.Config())
    job = lambda key, deps: plan.add(jobs.Job(key, [key], "main", deps, lambda: False))  # noqa: E731
    job("encoder", [])
    job("cache", ["encoder"])
    job("old head", ["cache"])
    job("old eval", ["old head"])
    job("new head", ["cache"])
    job("new eval", ["new head"])
    on_record = {"encoder": True, "old head": True, "old eval": True}
    assert experiments.to_run(plan, _Records(on_record)) == (["encoder", "cache", "new head", "new eval"], 2)
    everything = {**on_record, "new head": True, "new eval": True}
    assert experiments.to_run(plan, _Records(everything)) == ([], 6)


def test_experiments_skip_a_job_made_since_the_run_started(tmp_path):
    """The jobs still to run are found once, at the start. A job whose artefact appears meanwhile (an eval run
    by hand while its head trained) is checked again when its turn comes, and skipped: its command here would
    fail if it ran."""
    head_pt, eval_json, train_and_eval = tmp_path / "head.pt", tmp_path / "eval.json", tmp_path / "train.py"
    train_and_eval.write_text(f"open({str(head_pt)!r}, 'w').close()\n"           # the head's own artefact ...
                              f"open({str(eval_json)!r}, 'w').close()\n")        # ... and the eval made by hand
    plan = jobs.Plan(jobs.Config(runs=str(tmp_path)))
    plan.add(jobs.Job("head", [str(train_and_eval)], "main", [], head_pt.exists))
    plan.add(jobs.Job("eval", [str(tmp_path / "missing.py")], "main", ["head"], eval_json.exists))
    ledger = str(tmp_path / "experiments.json")
    assert experiments.run_jobs(jobs.Config(runs=str(tmp_path), jobs=1, threads=1), plan, ledger) == []
    assert list(jobs.read_json(ledger)["jobs"]) == ["head"]                   # "eval" never ran


def test_paired_sign_test_counts_only_the_discordant_episodes():
    ep = lambda won: {"episodes": [{"seed": 1_000_000 + i, "success": won(i)} for i in range(20)],
                      "success_rate": sum(map(won, range(20))) / 20}
    a, b = ep(lambda i: i < 12), ep(lambda i: 2 <= i < 4 or i >= 18)   # both solve 2, 3; only a 10, only b 2
    assert render.discordant(a, b) == (10, 2) and render.discordant(b, a) == (2, 10)
    assert math.isclose(render.sign_test(10, 2), 2 * (1 + 12 + 66) / 2 ** 12)   # P(<= 2 of 12 fair coin flips), x2
    assert render.sign_test(10, 2) == render.sign_test(2, 10) and render.sign_test(5, 5) == 1.0
    assert render.sign_test(0, 0) == 1.0 and render.sign_test(10, 0) == 2 / 2 ** 10
    assert render.paired_line([(b, b)]).endswith("0:0, sign test p = 1.000")
    many = {"episodes": [{"seed": i, "success": True} for i in range(20)], "success_rate": 1.0}
    assert render.paired_line([(many, {**many, "episodes": [{**e, "success": False} for e in many["episodes"]],
                                       "success_rate": 0.0})]).endswith("20:0, sign test p < 0.001")
    line = render.paired_line([(a, b), (a, None)])                                # a missing eval is skipped
    assert line.startswith("1 paired eval, mean gain +40.0 pts, discordant episodes 10:2, sign test p = 0.039")
    with pytest.raises(ValueError, match="different initial states"):
        render.discordant(a, {"episodes": a["episodes"][:-1]})


def test_report_pairs_command_compares_evals_by_seed(tmp_path, capsys):
    """python -m repro.report --pairs A:B,C:D prints each pair's counts and the pooled test; bad input is one line, exit 2."""
    ep = lambda won, n=20: {"episodes": [{"seed": 1_000_000 + i, "success": won(i)} for i in range(n)],
                            "success_rate": sum(map(won, range(n))) / n}
    files = {}
    for name, res in {"a": ep(lambda i: i < 12), "b": ep(lambda i: 2 <= i < 4 or i >= 18), "c": ep(lambda i: i < 5),
                      "d": ep(lambda i: i < 3), "short": ep(lambda i: True, 19), "junk": {"config": {}}}.items():
        files[name] = str(tmp_path / f"eval_{name}.json")
        with open(files[name], "w") as fh:
            json.dump(res, fh)
    lines = report.compare(report.Config(pairs=f"{files['a']}:{files['b']}, {files['c']}:{files['d']}"))
    assert lines[0] == f"{files['a']} 12/20 against {files['b']} 4/20: discordant episodes 10:2, sign test p = 0.039"
    assert lines[1].endswith("5/20 against " + files["d"] + " 3/20: discordant episodes 2:0, sign test p = 0.500")
    assert lines[2] == "pooled: 2 paired evals, mean gain +25.0 pts, discordant episodes 12:2, sign test p = 0.013"
    assert capsys.readouterr().out.splitlines() == lines
    for pairs, msg in [("", "comma-separated A.json:B.json"), (files["a"], "comma-separated A.json:B.json"),
                       (f"{files['a']}:{tmp_path}/none.json", "none.json not found"),
                       (f"{files['a']}:{files['junk']}", "not an evaluation JSON"),
                       (f"{files['a']}:{files['short']}", "different initial states")]:
        with pytest.raises(SystemExit) as exit_:
            cli.run_main(report.compare, report.Config(pairs=pairs))
        assert exit_.value.code == 2 and msg in capsys.readouterr().err


def test_runs_folder_has_one_spelling(tmp_path, monkeypatch):
    """Job keys (and the ledger's wall times) start with the --runs folder: every spelling of one folder must
    give the same keys."""
    monkeypatch.chdir(tmp_path)
    for spelling in ("runs", "./runs", "runs/", str(tmp_path / "runs"), "sub/../runs"):
        assert jobs.canonical_runs(spelling) == "runs", spelling
    outside = str(tmp_path.parent / "elsewhere")                          # not under the working directory
    assert jobs.canonical_runs(outside) == outside and jobs.canonical_runs("..") == str(tmp_path.parent)


def test_predictability_job_stays_done_from_another_working_directory(tmp_path, monkeypatch):
    """predictability.json stores its rollouts' paths as spelled on the command line that ran: from another working
    directory (--runs spelled as an absolute path) the job must still count as done, not be fitted again."""
    def job(runs):
        plan = jobs.build_plan(jobs.Config(runs=runs), ("predictability",), ("lh_aloha",))
        return plan.jobs[f"{jobs.canonical_runs(runs)}/lh_aloha predictability"]
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sub").mkdir()
    argv = job("runs").argv
    files = argv[argv.index("--rollouts") + 1].split(",")
    assert files[0].startswith("runs/lh_aloha/eval_")
    for f in files + [data.demos_path("runs", "lh_aloha")]:
        os.makedirs(os.path.dirname(f), exist_ok=True)
        open(f, "wb").write(f.encode())                                  # stand-ins: only their hashes matter
    res = {"folds": predictability.Config.folds, "expert": {"hash": cli.file_hash(data.demos_path("runs", "lh_aloha"))},
           "rollouts": {f: {"hash": cli.file_hash(f)} for f in files}}
    with open("runs/lh_aloha/predictability.json", "w") as fh:
        json.dump(res, fh)
    assert job("runs").check()
    monkeypatch.chdir(tmp_path / "sub")
    assert job(str(tmp_path / "runs")).check()                           # paths now /tmp/.../runs/lh_aloha/...
    open(str(tmp_path / files[-1]), "ab").write(b"changed")
    assert not job(str(tmp_path / "runs")).check()                       # a rollout that changed still counts


def test_predictability_by_hand_groups_head_seeds_and_goes_stale(tmp_path):
    """The record of a predictability_<x>.json written by hand shows each head's seeds side by side, their mean
    ratio and the command that rebuilds it; once an eval it read is redone (its record names other rollouts), it
    shows as stale instead of its old numbers."""
    root, runs = str(tmp_path / "records"), "runs"
    plan = SimpleNamespace(cfg=jobs.Config(runs=runs), jobs={})
    rollouts = {}
    for seed, ratio in ((0, 0.9), (1, 0.7)):
        f = f"runs/lh_square/eval_h16_noptp_s{seed}_1.npz"              # as spelled on the command line
        records.write(root, f"lh_square/eval_h16_noptp_s{seed}_1.json", {"kind": "eval", "outcome": {
            "success_rate": 0.5 + seed / 10, "rollouts_hash": f"R{seed}"}})
        rollouts[f] = {"hash": f"R{seed}", "ratio": {"15": ratio}}
    pj = {"windows": [15], "steps": 1500, "folds": 5, "seed": 0, "episodes": "success", "rollouts": rollouts}
    cmd = "python predictability.py --task lh_square --rollouts ... --out runs/lh_square/predictability_seeds.json"
    records.write(root, "lh_square/predictability_seeds.json", {"kind": "predictability", "outcome": pj,
                                                                 "meta": {"command": cmd}})
    R = lambda: render.Results(plan, records.Store(plan, root))
    md = "".join(exp_predictability.predictability_by_hand(R(), runs, "lh_square"))
    assert "| h16_noptp | 0.50, 0.60 | 0.90, 0.70 (mean 0.80) |" in md
    assert (f"--rollouts {','.join(rollouts)} --windows 15 --episodes success --out "
            f"runs/lh_square/predictability_seeds.json`") in md
    records.write(root, "lh_square/eval_h16_noptp_s1_1.json", {"kind": "eval", "outcome": {
        "success_rate": 0.6, "rollouts_hash": "another eval"}})
    md = "".join(exp_predictability.predictability_by_hand(R(), runs, "lh_square"))
    assert "stale" in md and "0.80" not in md and cmd in md


def records_of_files(monkeypatch):
    """Every job whose output file exists counts, with that file's JSON as its record's outcome, and every JSON
    under the job's runs/ is a record outside the plan: the sections' logic without the hash chain, which
    repro/test_records.py tests. A head's record names its file's hash."""
    def load(self, plan, root=None):
        self.plan, self.root, self.all, self._memo, self.stale = plan, root, {}, {}, {}
        runs = plan.cfg.runs
        for path in glob.glob(os.path.join(runs, "**", "*.json"), recursive=True):
            out = json.load(open(path))
            self.all[records.record_relpath(runs, path)] = {"outcome": out, "inputs": {"head_hash": out.get("head_hash")},
                                                            "meta": {"command": f"(by hand: {os.path.basename(path)})"}}

    def get(self, key):
        out = self.plan.jobs[key].output
        if not out or not os.path.exists(out):
            return None
        if out.endswith(".pt"):
            return {"outcome": {"file_hash": cli.file_hash(out), "params": 0}, "meta": {"seconds": None}}
        return {"outcome": json.load(open(out)), "meta": {"command": self.plan.jobs[key].command, "seconds": None}}
    monkeypatch.setattr(records.Store, "__init__", load)
    monkeypatch.setattr(records.Store, "get", get)


def test_verify_pairs_compare_each_pick_with_the_right_baseline():
    """The verification report's three comparisons pair the right evaluations: the PTP pick against the random
    pick at the same B, pooled over B; each pick against B = 1 (plain sampling) one B at a time, since the one
    B = 1 eval pooled over three B would count each of its episodes three times."""
    ev = lambda tag: {"tag": tag}                                        # stand-ins: only identity matters here
    samples = exp_verify.SAMPLES                                        # (1, 3, 5, 10)
    got = {"ptp": [ev(f"ptp{b}") for b in samples], "random": [ev(f"rnd{b}") for b in samples]}
    got["random"][0] = None                                              # B = 1 has no random pick to make
    tags = lambda groups: {g: [(a["tag"], b["tag"]) for a, b in pairs] for g, pairs in groups.items()}
    ptp_rnd, ptp_b1, control = (tags(p) for p in exp_verify.verify_pairs(got, samples).values())
    assert ptp_rnd == {"B = 3, 5, 10": [("ptp3", "rnd3"), ("ptp5", "rnd5"), ("ptp10", "rnd10")]}
    assert ptp_b1 == {"B = 3": [("ptp3", "ptp1")], "B = 5": [("ptp5", "ptp1")], "B = 10": [("ptp10", "ptp1")]}
    assert control == {"B = 3": [("rnd3", "ptp1")], "B = 5": [("rnd5", "ptp1")], "B = 10": [("rnd10", "ptp1")]}
    assert list(exp_verify.verify_pairs(got, samples)) == list(exp_verify.VERIFY_COMPARISONS)


def test_groups_line_keeps_a_shared_baseline_out_of_one_pooled_test():
    """A B = 1 eval that fails 3 episodes which every B > 1 solves is 3:0 at each B, never a pooled 9:0
    (p = 0.004, significant for a control that can only show noise)."""
    base = {"success_rate": 0.94, "episodes": [{"seed": s, "success": s >= 3} for s in range(50)]}
    fixed = {"success_rate": 1.0, "episodes": [{"seed": s, "success": True} for s in range(50)]}
    groups = exp_verify.verify_pairs({"ptp": [base, fixed, fixed, fixed], "random": [None, fixed, fixed, fixed]},
                                     exp_verify.SAMPLES)[exp_verify.VERIFY_COMPARISONS[2]]
    line = exp_verify.groups_line(groups)
    assert line.count("discordant episodes 3:0, sign test p = 0.250") == 3 and "9:0" not in line
    assert line.startswith("B = 3: 1 paired eval, mean gain +6.0 pts")


def test_report_verification_pools_the_closed_loop_head_seeds(tmp_path, monkeypatch):
    """Section 4 with --seeds: a closed-loop row shows the mean ± std over the head seeds that exist and says
    how many; each seed's pick meets its own random pick and its own B = 1, and the mask's comparison pairs
    each masked seed with the unmasked head of the SAME seed (here seed 2 has no unmasked head)."""
    runs = str(tmp_path)
    plan = report.full_plan(jobs.Config(runs=runs))
    records_of_files(monkeypatch)                                         # every file there counts
    wins = {("h16_ptp", 1): [1, 1, 1, 0], ("h16_ptp", "ptp"): [1, 1, 1, 1], ("h16_ptp", "random"): [1, 1, 0, 0],
            ("h16_ptp_nomask", 1): [1, 0, 0, 0], ("h16_ptp_nomask", "ptp"): [1, 0, 0, 0],
            ("h16_ptp_nomask", "random"): [0, 0, 0, 0]}                      # 4 episodes, the same at every seed
    os.makedirs(os.path.join(runs, jobs.VERIFY_RUNS, "lh_aloha"))
    verify = [e for e in plan.evals if e["exp"] == "verify" and e["task"] == "lh_aloha"]
    assert sorted({e["name"] for e in verify}) == ["h16_ptp_hideprop_s0", "h16_ptp_modes_s0", "h16_ptp_nomask_s0", "h16_ptp_nomask_s1",
                                                   "h16_ptp_nomask_s2", "h16_ptp_s0", "h16_ptp_s0_1000steps",
                                                   "h16_ptp_s0_200steps", "h16_ptp_s0_400steps", "h16_ptp_s1",
                                                   "h16_ptp_s2", "h16_ptp_st1_s0"]
    for e in verify:
        kind, seed = e["name"].rsplit("_s", 1)
        if seed.endswith("steps") or e["action_noise"] or e["name"] in ("h16_ptp_nomask_s2", exp_verify.HIDDEN,
                                                                         exp_verify.STRIDE1, exp_verify.MODES):
            continue                                                          # not run
        w = wins[kind, 1 if e["samples"] == 1 else e["select"]]
        eps = [{"seed": i, "success": x, "outcome": "success" if x else "never at the centre"} for i, x in enumerate(w)]
        json.dump({"success_rate": float(np.mean(w)), "ci95": infer.wilson(sum(w), len(w)), "episodes": eps,
                   "plan_change": 0.1 if e["select"] == "random" else 0.05}, open(e["stem"] + ".json", "w"))
    md = "".join(exp_verify.verification_task(render.Doc(render.Results(plan), plan, runs), "lh_aloha")[0])
    assert "| closed loop, DDIM10 (3 seeds) | ptp | 0.75 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 | 1.00 ± 0.00 |" in md
    assert "| closed loop, DDIM10 (3 seeds) | random | 0.75 ± 0.00 | 0.50 ± 0.00 |" in md  # B = 1: plain sampling
    assert "| closed loop, no obs mask, DDIM10 (2 seeds) | ptp | 0.25 ± 0.00 |" in md
    assert "| under-trained" not in md and "Not run yet on this task: under-trained, 5% of the steps; " in md
    # the pick against random: 2:0 at each B of each seed; the B = 1 control: each seed's own B = 1
    assert "closed loop, DDIM10: PTP pick against random pick: 9 paired evals, mean gain +50.0 pts, " \
           "discordant episodes 18:0" in md
    assert "closed loop, no obs mask, DDIM10: PTP pick against random pick: 6 paired evals" in md
    assert "B = 3: 3 paired evals, mean gain +25.0 pts, discordant episodes 3:0" in md
    # masked against unmasked, seeds 0 and 1 only, every B: 2:0 at B = 1, 3:0 at each B > 1
    assert "the observation mask against none, PTP pick, every B, seed by seed: 8 paired evals, mean gain " \
           "+68.8 pts, discordant episodes 22:0" in md
    assert "| closed loop, DDIM10, B=1 | 12 | 9 | 3 |" in md                   # every seed's episodes
    assert "| closed loop, DDIM10 (3 seeds) | random | 0.050 | 0.100 | 0.100 | 0.100 |" in md  # the plan change


def test_report_confirmation_pools_its_head_seeds_apart_from_the_50_episode_table(tmp_path, monkeypatch):
    """A confirmed setting's evals at CONFIRM_EPISODES: a row per head seed, the pairs pooled over the seeds that
    exist, the seeds still missing named; the setting's 50-episode row never reads them."""
    runs = str(tmp_path)
    plan = report.full_plan(jobs.Config(runs=runs))
    records_of_files(monkeypatch)
    task, (label, name, *_) = exp_verify.CONFIRMED[0]
    os.makedirs(os.path.join(runs, jobs.VERIFY_RUNS, task))
    wins = {1: [1, 1, 0, 0], "ptp": [1, 1, 1, 0], "random": [1, 0, 0, 0]}  # 4 episodes stand for 200
    for e in plan.evals:
        if e["episodes"] == exp_verify.CONFIRM_EPISODES and not e["name"].endswith("_s2"):
            w = wins[1 if e["samples"] == 1 else e["select"]]
            eps = [{"seed": i, "success": x, "outcome": "success" if x else "at the WRONG peg"} for i, x in enumerate(w)]
            json.dump({"success_rate": float(np.mean(w)), "episodes": eps,
                       "plan_change": 0.1 if e["select"] == "random" else 0.05}, open(e["stem"] + ".json", "w"))
    doc = render.Doc(render.Results(plan), plan, runs)
    md = "".join(exp_verify.confirmation_lines(doc))
    assert f"**Confirmation, LH Square: {label}, DDIM10**, at 3 head seeds x 200" in md
    assert "| seed 0 | 0.500 | 0.750 / 0.250 | 0.750 / 0.250 | 0.750 / 0.250 |" in md
    assert "| seed 2 | — | — / — | — / — | — / — |" in md and "not run yet at every B: seed 2" in md
    assert "PTP pick against random pick, head seeds pooled: 6 paired evals, mean gain +50.0 pts, discordant " \
           "episodes 12:0" in md
    assert "B = 10: 2 paired evals, mean gain +25.0 pts, discordant episodes 2:0" in md  # against each seed's B = 1
    assert "pick / random, the seeds' mean: B = 1: 0.050; B = 3: 0.050 / 0.100;" in md
    assert "| pick | episodes | success | at the WRONG peg |" in md and "| B=3, ptp | 8 | 6 | 2 |" in md
    assert "| B=1 | 8 | 4 | 4 |" in md and "| B=10, random | 8 | 2 | 6 |" in md
    table = "".join(exp_verify.verification_task(doc, task)[0])
    assert "past proprio hidden, closed loop, DDIM10 | ptp |" not in table  # its 50-episode row: none run here


def test_report_levers_table_sets_each_lever_beside_todays_at_the_same_encoder_seed(tmp_path, monkeypatch):
    """Section 10's levers: each lever's success paired with today's quickstart at the same encoder seed, and its
    minutes (encoder + head + evaluation records' seconds) over today's at that seed; a seed without today's
    pairs nothing."""
    runs = str(tmp_path)
    plan = report.full_plan(jobs.Config(runs=runs))
    records_of_files(monkeypatch)
    wins = {"today": [1, 1, 1, 1], "enc_half": [1, 1, 1, 0]}  # 4 episodes stand for 50
    secs = {"encoder.py": 600, "cache.py": 10, "head.py": 600, "infer.py": 60}  # a lever's steps: half of these

    def get(self, key):
        job = self.plan.jobs[key]
        if job.experiment != "performance" or not any(f"_{lever}_e{s}/" in key for lever in wins for s in (0, 1)):
            return None
        if job.argv[0] != "infer.py":
            return {"outcome": {"file_hash": key, "train_seconds": 1.0}, "meta": {"seconds": secs[job.argv[0]]
                    / (2 if "--steps" in job.argv else 1), "cpu": "Test CPU", "cpu_kernels": "AVX2"}}
        w = wins["today" if "_today_" in key else "enc_half"]
        return {"outcome": {"success_rate": float(np.mean(w)), "ci95": [0.0, 1.0], "episodes": [
            {"seed": i, "success": x} for i, x in enumerate(w)]}, "meta": {"seconds": 6 if "ddim" in job.argv else 60}}
    monkeypatch.setattr(records.Store, "get", get)
    rows = {r.split(" | ")[0].lstrip("| "): r for r in exp_performance.levers_table(
        render.Doc(render.Results(plan), plan, runs)).splitlines()}
    assert rows["today's quickstart"].startswith("| today's quickstart | 1.00 (4/4, CI 0.00–1.00) | 1.00 (4/4, CI "
                                                 "0.00–1.00) | — | 21.0 / 21.0 / — |  |  |")
    combined = rows[exp_performance.LEVERS[4][0]]  # (300 + 300 + 6) / (600 + 600 + 60) s, at seeds 0 and 1
    assert "| 10.1 / 10.1 / — | 0.48x (2 seeds) | 2 paired evals, mean gain -25.0 pts, discordant episodes 0:2" in combined
    assert "| — | — | — | — / — / — | — | — |" in rows[exp_performance.LEVERS[5][0]]  # the batch-64 encoder: nothing run
    machines = [r for r in rows if r.startswith("Today's jobs ran on")][0]  # the eval's meta has no CPU: not recorded
    assert "seed 0: CPU not recorded, kernels not recorded; Test CPU, AVX2 · seed 1:" in machines


def test_ablation_pairs_compare_columns_of_the_ablation_table():
    """Each paired comparison of the ablations section names two of its columns, and each A.1-A.3 question
    is asked once: a renamed column would otherwise leave its pair printing '—' without a word."""
    labels = [c for c, _, _ in exp_ablations.ABLATION_COLUMNS]
    assert len(set(labels)) == len(labels)
    pairs = [(a, b) for a, b, _ in exp_ablations.ABLATION_PAIRS]
    assert all(a in labels and b in labels and a != b for a, b in pairs) and len(set(pairs)) == len(pairs)
    assert sum(own for _, _, own in exp_ablations.ABLATION_COLUMNS) == 1          # only decoder-PTP has its own encoder


def test_experiments_resumes_a_training_job_killed_mid_run(tmp_path):
    """Killing experiments.py mid-head leaves head_<name>.resume.pt; the rerun must continue it with --resume
    (head.py refuses to start over it), while the command the report shows stays the plain one."""
    plan = jobs.build_plan(jobs.Config(runs=str(tmp_path)), ["main"], ["lh_aloha"])
    job = plan.jobs[f"{tmp_path}/lh_aloha head h16_ptp_s0"]
    assert job.artefact.endswith("head_h16_ptp_s0.pt") and experiments.job_argv(job) == job.argv
    os.makedirs(os.path.dirname(job.artefact), exist_ok=True)
    open(train.resume_path_of(job.artefact), "wb").close()
    assert experiments.job_argv(job) == job.argv + ["--resume"] and "--resume" not in job.command
    evaluation = next(j for j in plan.jobs.values() if j.argv[0] == "infer.py")
    assert experiments.job_argv(evaluation) == evaluation.argv                # only training jobs resume


def test_experiments_lock_refuses_a_second_run_and_takes_over_a_stale_one(tmp_path):
    """Two experiments.py in one runs/ would train the same heads twice over each other's resumable state:
    the second is refused in one line while the first lives; a lock left by a dead run is taken over."""
    lock = os.path.join(tmp_path, experiments.LOCK)
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)", "repro.experiments"])  # killed below
    try:
        open(lock, "w").write(f"{other.pid}\n")
        r = run_script("-m", "repro.experiments", "--only", "main", "--task", "lh_aloha", "--runs",
                       str(tmp_path), "--encoder-steps", "1", "--head-steps", "1", "--episodes", "1")  # cheap if wrong
        assert r.returncode == 2 and f"another experiments.py (pid {other.pid}) is running" in r.stderr
        assert "Traceback" not in r.stderr and open(lock).read().strip() == str(other.pid)   # not stolen
    finally:
        other.kill()
        other.wait()
    with experiments.run_lock(str(tmp_path)):                       # the pid is dead now: a stale lock
        assert open(lock).read().strip() == str(os.getpid())
    assert not os.path.exists(lock)                                 # released on exit
    open(lock, "w").write(f"{os.getpid()}\n")                      # alive, but pytest, not experiments.py
    with experiments.run_lock(str(tmp_path)):
        pass
    open(lock, "w").close()                       # no pid yet: a run between O_EXCL and its write, not stale
    with pytest.raises(cli.UserError, match="is starting"):
        experiments.run_lock(str(tmp_path)).__enter__()
    os.utime(lock, (time.time() - 60, time.time() - 60))           # empty for a minute: its maker died there
    with experiments.run_lock(str(tmp_path)):
        assert open(lock).read().strip() == str(os.getpid())


def test_experiments_sigterm_stops_its_jobs_which_save_their_state(tmp_path, tiny_runs):
    """SIGTERM to experiments.py reaches its running training job, which saves its resumable state before
    experiments.py exits (no orphan trains on), and the lock is released."""
    runs = str(tmp_path)
    os.makedirs(os.path.join(runs, "lh_aloha"))
    shutil.copy(os.path.join(tiny_runs, "lh_aloha", "demos.npz"), os.path.join(runs, "lh_aloha"))  # conftest's 3
    log = experiments.log_path(runs, f"{runs}/lh_aloha encoder")
    proc = subprocess.Popen([sys.executable, "-m", "repro.experiments", "--only", "main", "--task",
                             "lh_aloha", "--encoder-steps", "100000", "--jobs", "1", "--runs", runs], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and not (os.path.exists(log) and "/100000 [" in open(log).read()):
        time.sleep(0.5)                                             # until the encoder is training
    assert os.path.exists(os.path.join(runs, experiments.LOCK))
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=180)
    assert proc.returncode == 130 and "stopped" in out and "Traceback" not in out, out[-2000:]
    assert os.path.exists(train.resume_path_of(os.path.join(runs, "lh_aloha", "encoder.pt")))   # saved before the exit
    assert not os.path.exists(os.path.join(runs, experiments.LOCK))


def test_experiments_tiny_main_table_and_report(tiny_table, capsys):
    """The main table at a tiny budget through experiments.py (conftest runs it in the background): trains,
    evaluates, skips what is done, and writes the report's table with our numbers beside the paper's. The
    regression rows stand for every row here; test_experiments_plan_pairs_every_policy_and_shares_jobs checks
    the plan of all of them."""
    (runs, stdout), args = tiny_table, tiny_table_args(tiny_table[0])
    docs = args[args.index("--docs") + 1]                                      # not the repository's docs/
    n = sum(label.startswith("Regression") for label, _ in jobs.MAIN)
    planned = 2 + 2 * n                                                        # encoder, cache, a head and an eval a row
    assert f"{planned} jobs planned, 0 already done, {planned} to run" in stdout
    d = os.path.join(runs, "lh_aloha")
    evals = [json.load(open(os.path.join(d, f))) for f in os.listdir(d) if f.startswith("eval_") and f.endswith(".json")]
    assert len(evals) == n and not any(f.startswith("eval_") and f.endswith(".gif") for f in os.listdir(d))
    assert len({tuple(e["seed"] for e in ev["episodes"]) for ev in evals}) == 1   # paired: the same seeds
    md = open(os.path.join(docs, "results.md")).read()
    rows = [l for l in md.splitlines() if l.startswith("| Diffusion ") or l.startswith("| Regression ")]
    assert [l.split(" | ")[0] for l in rows[:len(jobs.MAIN)]] == ["| " + m for m, _ in jobs.MAIN]
    ptp = next(l for l in rows if l.startswith("| Regression PTP |"))
    rate = json.load(open(os.path.join(d, "eval_h16_reg_ptp_s0_1_n2.json")))["success_rate"]  # B=1, 2 episodes
    assert "| 0.99 ± 0.02 |" in ptp and ptp.count("—") == 2                   # beside the paper; 2 tasks not run
    assert f"| {rate:.2f} (" in ptp and ptp.count("/2, CI") == 1 and "seeds" not in ptp, ptp  # one seed: no ±
    assert rows[0].startswith("| Diffusion PTP |") and rows[0].count("—") == 3  # not trained: --family regression
    ends = md[md.index("How the episodes ended"):]                               # lh_aloha's outcome table
    header = next(l for l in ends.splitlines() if l.startswith("| policy | episodes | "))
    kinds = header.strip("| ").split(" | ")[2:]
    assert kinds and set(kinds) <= set(envs.LhAloha.OUTCOMES), header
    ptp_ends = next(l for l in ends.splitlines() if l.startswith("| Regression PTP | "))
    assert ptp_ends.split(" | ")[1] == "2"                                       # its 2 episodes, each counted once
    assert sum(int(x) for x in ptp_ends.strip("| ").split(" | ")[2:] if x) == 2
    assert os.path.exists(os.path.join(docs, "fig_main.png"))
    timed = next(l for l in md.splitlines() if l.startswith("| main | "))      # wall time: only what ran counts
    assert timed.endswith(" min | — | — | — |") and "not timed" not in timed, timed  # lh_aloha's column first
    assert next(l for l in md.splitlines() if l.startswith("| history | ")) == "| history | — | — | — | — |"
    ledger = json.load(open(os.path.join(runs, "experiments.json")))
    assert len(ledger["jobs"]) == planned and all(j["returncode"] == 0 for j in ledger["jobs"].values())
    def dry_run(*argv):  # in this process: the plan is what is tested, not another interpreter's start
        experiments.main(cli.parse_config(jobs.Config, [*argv[2:], "--dry-run"]))
        return capsys.readouterr().out
    out = dry_run(*args)                                                        # everything current: nothing reruns
    assert f"{planned} already done, 0 to run" in out
    # other --head-steps: every head is due, and its evaluation (current against the OLD head) is checked again
    four = [("4" if a == "3" and args[i - 1] == "--head-steps" else a) for i, a in enumerate(args)]
    out = dry_run(*four)
    assert f"{n} to run" in out and f"{n} of the done jobs take an input" in out, out
    # ... and the report at --head-steps 4 counts no evaluation of a head trained at another budget, though the
    # evaluations still match the head files they were run on
    report.main(report.Config(runs=runs, docs=docs, episodes=2, head_steps=4, encoder_steps=3))
    md = open(os.path.join(docs, "results.md")).read()
    assert not any(l.startswith("| Regression PTP |") and "/2, CI" in l for l in md.splitlines())
    section = md[md.index("## 1. "):md.index("\n## ", md.index("## 1. ") + 1)]
    assert "Not re-run yet at the current recipe: `python -m repro.experiments --only main`" in section
    assert "`lh_aloha/head_h16_reg_ptp_s0.json` (its configuration is not today's recipe" in section
    # --head-batch reaches every head's command and check: every head is due again
    out = dry_run(*args, "--head-batch", "5")
    assert f"{n} to run" in out and out.count("--batch-size 5") == n, out[-2000:]


def test_report_is_a_pure_function_of_the_records(tiny_table, tmp_path):
    """The tiny table's experiments.py wrote a small record per job; the report rendered from those records
    alone, with every artefact gone, is byte for byte the report rendered beside them. A record of another
    recipe empties its cells and is named as stale, with its command."""
    (runs, _), docs = tiny_table, str(tmp_path / "docs")
    root = jobs.records_dir(jobs.Config(runs=runs))
    evals = glob.glob(os.path.join(root, "lh_aloha", "eval_*.json"))
    assert evals and all(os.path.getsize(f) < 20_000 for f in evals)           # kilobytes, no frames
    rec = json.load(open(evals[0]))
    assert rec["meta"]["command"].startswith("python infer.py ") and rec["meta"]["cpu"] and rec["meta"]["commit"]
    assert rec["meta"]["seconds"] > 0 and len(rec["outcome"]["episodes"]) == 2
    cfg = report.Config(runs=runs, docs=docs, episodes=2, head_steps=3, encoder_steps=3)
    beside = open(report.main(cfg)).read()
    away = runs + ".away"
    os.rename(runs, away)
    try:
        shutil.copytree(os.path.join(away, "records"), os.path.join(runs, "records"))  # only the records
        alone = open(report.main(cfg)).read()
        assert alone == beside and "/2, CI" in alone
        head_rec = os.path.join(runs, "records", "lh_aloha", "head_h16_reg_ptp_s0.json")
        old = json.load(open(head_rec))
        records.write(os.path.join(runs, "records"), "lh_aloha/head_h16_reg_ptp_s0.json",
                      {**old, "config": {**old["config"], "lr": 0.5}})            # trained at another --lr
        stale = open(report.main(cfg)).read()
        row = next(line for line in stale.splitlines() if line.startswith("| Regression PTP |"))
        assert "/2, CI" not in row and "`lh_aloha/head_h16_reg_ptp_s0.json` (its configuration is not " \
                                        "today's recipe: `python head.py" in stale
    finally:
        shutil.rmtree(runs, ignore_errors=True)
        os.rename(away, runs)


def test_report_mechanism_section_shows_measured_heads_only(tmp_path):
    """The mechanism section: a row per main-table head whose mechanism record names its current head record; a
    head measured on another file, or not at all, has no row, and a task without any says which command runs
    it. Real records and the real hash chain: encoder -> head -> mechanism."""
    runs = str(tmp_path)
    plan = report.full_plan(jobs.Config(runs=runs))
    root = jobs.records_dir(plan.cfg)
    enc = plan.jobs[f"{runs}/lh_aloha encoder"]
    records.write(root, "lh_aloha/encoder.json", {"kind": "encoder", "config": asdict(enc.want), "inputs": {},
                                                  "outcome": {"file_hash": "E"}, "meta": {}})
    for name in ("h16_ptp_s0", "h16_noptp_zeroin_s0", "h16_noptp_s0"):
        job = plan.jobs[f"{runs}/lh_aloha head {name}"]
        records.write(root, f"lh_aloha/head_{name}.json", {"kind": "head", "config": asdict(job.want), "meta": {},
                                                           "inputs": {"encoder_hash": "E"}, "outcome": {"file_hash": name}})
    entry = lambda h, past: {"kind": "mechanism", "inputs": {"head_hash": h}, "meta": {}, "outcome": {
        "past_mse": past, "random_past_mse": 0.5, "chunk_mse": 0.03}}
    records.write(root, "lh_aloha/mechanism_h16_ptp_s0.json", entry("h16_ptp_s0", 0.01))
    records.write(root, "lh_aloha/mechanism_h16_noptp_zeroin_s0.json", entry("h16_noptp_zeroin_s0", None))
    records.write(root, "lh_aloha/mechanism_h16_noptp_s0.json", entry("an older head", 0.2))
    doc = render.Doc(render.Results(plan), plan, runs)
    md = "\n".join(exp_main.mechanism_section(doc))
    rows = [line for line in md.splitlines() if line.startswith("| Diffusion") or line.startswith("| Regression")]
    assert rows == ["| Diffusion PTP | 0.0100 | 0.5000 | 0.0300 | — | — |",
                    "| Diffusion no-PTP, zeroed inputs | — | 0.5000 | 0.0300 | — | — |"], rows  # no past: still a row
    assert "**LH Square**: — (`python -m repro.mechanism --task lh_square`)" in md
    assert "lh_aloha/mechanism_h16_noptp_s0.json" in doc.R.store.stale                  # named as stale
    assert "lh_aloha/mechanism_h16_ptp_s0.json" in doc.R.used


def test_report_hidden_proprio_part_pools_every_head_seed(tmp_path, monkeypatch):
    """Section 7's hidden-proprio part: a cell per head over its seeds, pairs seed by seed (PTP s against
    no-PTP s), outcomes pooled, and a hidden no-PTP head's --past-given eval beside its plain one."""
    runs = str(tmp_path)
    plan = report.full_plan(jobs.Config(runs=runs))
    records_of_files(monkeypatch)                                         # every file there counts
    wins = {"h16_ptp_hideprop": [1, 1, 1, 0], "h16_noptp_hideprop": [0, 0, 1, 1], "h16_ptp": [1, 1, 1, 1],
            "h16_noptp": [1, 1, 0, 1]}                                          # 4 episodes each, every seed
    def write_eval(stem, w, **extra):
        eps = [{"seed": i, "success": x, "outcome": "success" if x else "never lifted"} for i, x in enumerate(w)]
        json.dump({"success_rate": float(np.mean(w)), "ci95": infer.wilson(sum(w), len(w)), "episodes": eps,
                   **extra}, open(stem + ".json", "w"))
    os.makedirs(os.path.join(runs, "lh_square"))
    for e in plan.evals:
        kind = e["name"].rsplit("_s", 1)[0]
        if e["task"] == "lh_square" and kind in wins and e["corrupt"] == "none" and e["samples"] == 1 \
                and e["chunk"] == 8 and e["exp"] in ("main", "diagnostic") and e["sampler"] == "ddpm":
            write_eval(e["stem"], wins[kind])
    for seed in (1, 2):                                                         # seed 0 has no --past-given eval
        head_path = os.path.join(runs, "lh_square", f"head_h16_noptp_hideprop_s{seed}.pt")
        open(head_path, "wb").write(b"a head")
        write_eval(os.path.join(runs, "lh_square", f"eval_h16_noptp_hideprop_s{seed}_1_pastgiven"), [1, 1, 1, 1],
                   head_hash=cli.file_hash(head_path))
    md = "\n".join(exp_diagnostic.hidden_proprio_lines(render.Doc(render.Results(plan), plan, str(tmp_path))))
    row = next(l for l in md.splitlines() if l.startswith("| LH Square |"))
    assert row.count("(3 seeds: ") == 4 and "| 0.75 ± 0.00 (3 seeds" in row and "| 0.50 ± 0.00" in row, row
    assert not any(l.startswith(("| LH ALOHA |", "| Square |")) for l in md.splitlines())  # not run: no row
    # per seed, PTP hidden wins episodes 0, 1 and loses 3: 3 seeds pooled -> 6:3
    assert "PTP against no-PTP, past proprio hidden, seed by seed: 3 paired evals, mean gain +25.0 pts, " \
           "discordant episodes 6:3" in md
    assert "| no-PTP, past proprio hidden | 12 | 6 | 6 |" in md                 # 3 seeds x 4 episodes pooled
    assert "`h16_noptp_hideprop_s1` with its past slots given the executed actions" in md
    assert "discordant episodes 2:0" in md and md.count("with its past slots given") == 2  # seeds 1 and 2
    assert "LH Square, these 2 heads pooled, given against plain: 2 paired evals, mean gain +50.0 pts, " \
           "discordant episodes 4:0" in md


def test_report_scale_section_sets_each_setting_beside_the_main_pair(tmp_path, monkeypatch):
    """Section 9: per task, the main table's pair and each scale setting's pair, PTP against no-PTP and each
    against the default's; a task with no scale head run says which command runs it."""
    runs = str(tmp_path)
    plan = report.full_plan(jobs.Config(runs=runs))
    records_of_files(monkeypatch)                                         # every file there counts
    wins = {"h16_ptp_s0": [1, 1, 1, 0], "h16_noptp_s0": [1, 0, 1, 1], "h16_ptp_w128_l4_e50_s0": [1, 1, 1, 1],
            "h16_noptp_w128_l4_e50_s0": [0, 0, 1, 0]}
    os.makedirs(os.path.join(runs, "lh_aloha"))
    for e in plan.evals:
        if e["task"] == "lh_aloha" and e["name"] in wins and e["runs"] == runs and e["corrupt"] == "none" \
                and e["samples"] == 1 and e["chunk"] == 8 and e["sampler"] == "ddpm":
            w = wins[e["name"]]
            json.dump({"success_rate": float(np.mean(w)), "ci95": infer.wilson(sum(w), len(w)),
                       "episodes": [{"seed": i, "success": x} for i, x in enumerate(w)]}, open(e["stem"] + ".json", "w"))
    md = "\n".join(exp_scale.scale_section(render.Doc(render.Results(plan), plan, runs)))
    big = "width 128, 4 layers, 50 demos"
    assert f"| {big} | no-PTP | — | — | 0.25 (1/4" in md and f"| {big} | PTP | — | — | 1.00 (4/4" in md
    assert f"- {big}, PTP against no-PTP, seed by seed: 1 paired eval, mean gain +75.0 pts, discordant episodes 3:0" in md
    assert f"- no-PTP, {big} against the default's, seed by seed: 1 paired eval, mean gain -50.0 pts" in md
    assert "| width 64, 3 layers, 50 demos | PTP | — | — | — |" in md               # not run: dashes
    assert "| width 64, 3 layers, all demos, dropout 0.3 | no-PTP | — | — | — |" in md
    assert "| width 64, 3 layers, all demos, encoder dropout 0.3 | PTP | — | — | — |" in md  # its own folder's
    assert "**LH Square**: — (`python -m repro.experiments --only scale --task lh_square`)" in md


def test_report_caching_lines_set_the_recipes_side_by_side_at_the_same_minutes(tmp_path):
    """Section 5's summary: the speed-up of the fastest runs, then the longest uncached run against the longest
    cached one that fits in its minutes, paired by seed; and the bench's rows with its command, or a dash."""
    ev = lambda w: {"success_rate": float(np.mean(w)), "episodes": [{"seed": i, "success": x} for i, x in enumerate(w)]}
    cached = [(300, 2.0, ev([0, 1, 0, 0])), (1000, 3.0, ev([1, 0, 0, 0])), (3000, 2.5, ev([1, 1, 1, 0])),
              (4000, 3.2, ev([1, 1, 1, 1]))]
    uncached = [(150, 0.25, ev([0, 0, 0, 0])), (300, 0.3, ev([1, 0, 0, 0]))]  # 300 steps: 1000 s at 0.3 steps/s
    md = exp_caching.caching_lines(cached, uncached)
    assert md[0] == "- Speed: cached 3.20 steps/s, uncached 0.30, fastest runs: the cache trains 10.7x as many " \
                    "steps a minute (the paper: over 5x).\n"
    assert md[1] == "- The same steps: 300 cached steps score 0.25, 300 uncached 0.25 (cached against uncached: " \
                    "1 paired eval, mean gain +0.0 pts, discordant episodes 1:1, sign test p = 1.000).\n"
    assert md[2] == "- The same minutes: in the 16.7 min that 300 uncached steps take, the cached recipe trains " \
                    "3000 steps and scores 0.75 against 0.25 (cached against uncached: 1 paired eval, mean gain " \
                    "+50.0 pts, discordant episodes 2:0, sign test p = 0.500).\n"  # 4000 steps need 20.8 min
    assert exp_caching.caching_lines(cached, []) == []
    R = SimpleNamespace(store=SimpleNamespace(all={}), used=[])
    assert render.bench_lines(R, "caching") == ["\nSide by side: — (`python -m repro.bench`, then "
                                                "`python -m repro.records`)\n"]
    R.store.all["bench.json"] = {"meta": {"cpu": "AMD EPYC"}, "outcome": {
        "config": {"quick": True}, "machine": {"threads": 2, "cores": 2, "load_at_start": 0.1},
        "finished": "2026-12-21 08:00", "table": [["caching", "To=16 cached / uncached", "12.0x", "MISS"],
                                                  ["verify", "ddim10 B=5 / B=1", "1.10x", ""]]}}
    md = "".join(render.bench_lines(R, "caching"))  # a record from before the bench wrote its command
    assert "(`python -m repro.bench --quick`, finished 2026-12-21 08:00 on AMD EPYC, 2 torch threads on 2 cores, " \
           "load 0.10 at its start; --quick: rough numbers)" in md and R.used == ["bench.json"]
    assert "| To=16 cached / uncached | 12.0x | MISS |" in md and "ddim10" not in md
    R.store.all["bench.json"]["outcome"]["command"] = "python -m repro.bench --quick --peer-reps 36"
    assert "(`python -m repro.bench --quick --peer-reps 36`, finished" in "".join(render.bench_lines(R, "caching"))


def test_report_shows_the_mean_and_spread_of_several_seeds():
    ev = lambda wins: {"success_rate": np.mean(wins), "ci95": infer.wilson(sum(wins), len(wins)),
                       "episodes": [{"seed": i, "success": w} for i, w in enumerate(wins)]}
    assert render.seeds_cell([None, None]) == "—"
    assert render.seeds_cell([ev([1, 0]), None]) == render.cell(ev([1, 0])) == "0.50 (1/2, CI 0.09–0.91)"
    lo, hi = infer.wilson(3, 4)
    assert render.seeds_cell([ev([1, 0]), ev([1, 1])]) == \
        f"0.75 ± 0.25 (2 seeds: 0.50, 1.00; pooled CI {lo:.2f}–{hi:.2f})"


def test_plot_legend_names_are_never_cut_off(tmp_path):
    """A legend name longer than the right margin widens the canvas instead of running off its edge
    (a name such as "closed loop, DDPM, random" must keep its last letters)."""
    for names in (["ptp", "random"], ["closed loop, DDPM, random", "an even longer legend name than that one, x"]):
        path = str(tmp_path / "fig.png")
        plots.lines(path, "t", {n: [(1, 0.5), (5, 0.9)] for n in names}, "samples B")
        img = np.asarray(Image.open(path).convert("L"))
        inked = np.nonzero((img < 200).any(axis=0))[0]                # columns with anything drawn in them
        assert img.shape[1] >= plots.W and inked.max() < img.shape[1] - 4, (names, img.shape, inked.max())
        plots.bars(path, "t", {"task": {n: 0.5 for n in names}})
        img = np.asarray(Image.open(path).convert("L"))
        assert np.nonzero((img < 200).any(axis=0))[0].max() < img.shape[1] - 4
    assert img.shape[1] > plots.W                                      # the long names did widen it


# ----------------------------------------------------------------------------------------------- mechanism
@pytest.mark.parametrize("zero_unsupervised", [False, True])
def test_reliance_is_one_exactly_when_the_past_gets_no_input(zero_unsupervised):
    """The paper's no-PTP reads its noised true past (reliance != 1); with zeroed inputs nothing reaches it."""
    torch.manual_seed(0)
    cfg = variants.VariantConfig(6, 2, 4, 8, 32, 2, 2, 0, zero_unsupervised=zero_unsupervised)
    model = variants.build_denoiser(cfg)
    g = torch.Generator().manual_seed(3)
    obs, true = torch.randn(16, 4, 6, generator=g), torch.rand(16, 8, 2, generator=g) * 2 - 1
    valid = torch.ones(16, 8, dtype=torch.bool)
    r = mechanism.reliance(model, diffusion.DiffusionSchedule(), obs, true, valid, torch.Generator().manual_seed(0))
    assert (r == 1.0) == zero_unsupervised, r


def test_mechanism_end_to_end(readme_run):
    """The README's `python -m repro.mechanism` (run at a tiny size by conftest's readme_run, which checks that it
    exits 0): the PTP head's entry."""
    runs = readme_run[0]
    got = json.load(open(os.path.join(runs, "lh_aloha", "mechanism.json")))["results"]["h16_ptp_s0"]
    for k in ("past_mse", "random_past_mse", "chunk_mse", "chunk_mse_past_given", "reliance"):
        assert math.isfinite(got[k]) and got[k] > 0, (k, got)
    v = got["verify"]  # the best of B can only beat the mean candidate, which the verified pick may or may not
    assert v["samples"] == 10 and 0 < v["chunk_mse_best"] <= v["chunk_mse_random"] and v["chunk_mse_picked"] > 0
    assert v["chunk_mse_best"] <= v["chunk_mse_picked"] and -1 <= v["score_chunk_r"] <= 1
    share, lo, hi = v["captured"]  # (random - picked) / (random - best), inside its bootstrap interval
    room = v["chunk_mse_random"] - v["chunk_mse_best"]
    assert abs(share - (v["chunk_mse_random"] - v["chunk_mse_picked"]) / room) < 1e-4 and lo <= share <= hi <= 1
    assert -1 <= v["score_chunk_rank_r"] <= 1 and v["past_err_spread"] >= 0
    assert "chunk_mse_past_actions_swapped" not in got  # no past actions in its tokens: nothing to swap
    with pytest.raises(cli.UserError, match="python head.py"):
        mechanism.main(mechanism.Config(task="lh_aloha", runs=runs, heads="nope"))


def test_mechanism_swaps_the_past_actions_of_a_past_action_head(readme_run):
    """A.3's heads (after the README's commands, conftest's readme_run trains one with --past-actions and runs
    repro.mechanism on it alone): the chunk is measured again with another window's past actions in the tokens,
    at the same draws."""
    runs, out = readme_run[0], json.loads(readme_run[1])["past_action"]
    assert [r["returncode"] for r in out] == [0, 0], out
    got = json.load(open(os.path.join(runs, "lh_aloha", "mechanism.json")))["results"]
    swapped = got[test_readme.PAST_ACTION_HEAD]["chunk_mse_past_actions_swapped"]  # an untrained head reads its
    assert math.isfinite(swapped) and swapped > 0 and swapped != got[test_readme.PAST_ACTION_HEAD]["chunk_mse"], got
    assert "another window's" in out[1]["stdout"] and "h16_ptp_s0" in got   # inputs: other inputs, other chunk


def test_route_rows_count_each_way_and_its_successes():
    """The several-mode setting's table: per pick and B, the episodes that took each way and how many succeeded;
    B = 1 once (it is the PTP row's), evals without routes add nothing."""
    ep = lambda route, ok: {"route": route, "success": ok}
    got = {0: {"ptp": [{"episodes": [ep("side", True), ep("above", False)]}, {"episodes": [ep("side", True)]}],
               "random": [{"episodes": [ep("side", True), ep("above", False)]}, {"episodes": [ep("above", True)]}]},
           1: {"ptp": [None, {"episodes": [ep("above", True)]}], "random": [None, {"episodes": [{"success": True}]}]}}
    rows = exp_verify.route_rows("modes", got, (1, 3))
    assert rows == [["modes", "ptp", 1, "1 (0 succeed)", "1 (1 succeed)"], ["modes", "ptp", 3, "1 (1 succeed)", "1 (1 succeed)"],
                    ["modes", "random", 3, "1 (1 succeed)", "0 (0 succeed)"]]
