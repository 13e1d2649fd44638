"""Performance (ours): the bench's peers and shares of the machine, and the quickstart's recipe levers (section 10).

A recipe lever changes what is learned or how it is sampled, so it is measured here and never taken by
default: each against today's quickstart (encoder.py, cache.py, head.py --history 16, infer.py --samples 5)
at the same encoder seed, on the same 50 held-out episodes.
"""
from __future__ import annotations

import os

import encoder
from repro.jobs import CLOSED_LOOP_SAMPLER, RECIPE_SEEDS, recipe_runs
from repro.render import bench_lines, cell, paired_line, table

NAME = "performance"
PLAN_TASKS = ("lh_aloha",)  # the quickstart's task
SAMPLES = 5                 # the quickstart's infer.py --samples 5
HEAD_FRACTION = 0.5         # the head lever: half of --head-steps
LEVERS = (  # (label, encoder folder key of RECIPE_ENCODERS, head steps fraction, sampler or None: the default),
    ("today's quickstart", "today", 1.0, None),  # cheapest first: a stopped run keeps the most levers
    ("evaluation: DDIM in 10 steps instead of DDPM in 100", "today", 1.0, CLOSED_LOOP_SAMPLER),
    ("head: half the steps", "today", HEAD_FRACTION, None),
    ("encoder: half the steps", "enc_half", 1.0, None),
    ("all three: the encoder's and the head's steps halved, DDIM-10", "enc_half", HEAD_FRACTION, CLOSED_LOOP_SAMPLER),
    (f"encoder: half the steps at twice the batch ({encoder.Config.batch_size * 2})", "enc_b64", 1.0, None))


def runs_of(p_runs, lever, seed):
    return os.path.join(p_runs, recipe_runs(lever, seed))


def head_kw(p, fraction):
    steps = max(1, round(p.cfg.head_steps * fraction))
    return {} if fraction == 1.0 else {"steps": steps, "name": f"h16_ptp_s0_{steps}steps"}  # caching's name


def plan(p, task):
    """Each lever at encoder seeds 0 .. --seeds - 1 (at most RECIPE_SEEDS; the issue's 3: `--seeds 3`)."""
    for seed in range(min(p.cfg.seeds, RECIPE_SEEDS)):  # seed by seed: a stopped run keeps whole pairs
        for _, lever, fraction, sampler in LEVERS:
            runs = runs_of(p.cfg.runs, lever, seed)
            kw = {"sampler": sampler} if sampler else {}
            p.eval(task, NAME, p.head(task, NAME, 16, runs=runs, **head_kw(p, fraction)), samples=SAMPLES,
                   runs=runs, **kw)


def performance_section(doc) -> list:
    """Section 10: the bench's peers and machine shares, then the recipe levers against today's quickstart."""
    R = doc.R
    md = ["\n## 10. Performance (ours): the peers, the machine, and the quickstart's recipe levers\n\n"
          "Our denoiser and sampler against what a user would pick instead: a Diffusion Policy "
          "TransformerForDiffusion-style network built from torch's `nn.TransformerDecoder` (the same width, layers, "
          "heads, tokens and masks), and diffusers' DDPM / DDIM schedulers driving our network. Ratios are ours "
          "over the peer's.\n"]
    md += bench_lines(R, "peers")
    md.append("\nEach stage's FLOPs (torch's FlopCounterMode, with the CPU attention kernels counted) over its time, "
              "as a share of the CPU's large fp32 matmul rate measured in the same run. Its kernels alone are the "
              "same matmuls, convolutions and attention calls replayed one by one at their own shapes: what those "
              "shapes allow. The rest of a stage's time is the code around its kernels: elementwise ops, copies, "
              "Python.\n")
    md += bench_lines(R, "machine")
    md.append("\nNo lever that keeps the math is taken, so the grid's jobs keep their times (the wall-time table "
              "below).\n")
    md.append("\n**Recipe levers, measured and not taken.** Each changes what is learned or how it samples, so "
              "taking one would make every result above stale. Each lever against today's quickstart with the same "
              f"encoder seed, on the same 50 held-out episodes, B = {SAMPLES}; minutes are the jobs' own recorded "
              "wall time (encoder + head + evaluation), which also depends on what else shared the cores and on the "
              "machine, which can differ from one seed to the next (the line under the table): a lever's minutes over "
              "today's are the ratio at the same encoder seed.\n\n")
    return md + [levers_table(doc) + "\n"]


def levers_table(doc) -> str:
    """Each lever's success at each encoder seed, its minutes, and both against today's at the same seed."""
    R, task, rows, base = doc.R, PLAN_TASKS[0], [], {}
    for label, lever, fraction, sampler in LEVERS:
        cells, minutes, pairs, ratios = [], [], [], []
        for seed in range(RECIPE_SEEDS):
            runs = runs_of(doc.cfg.runs, lever, seed)
            name = head_kw(doc.plan, fraction).get("name", "h16_ptp_s0")
            want = dict(task=task, exp=NAME, name=name, runs=runs, samples=SAMPLES)
            if sampler:
                want["sampler"] = "ddim10"
            e = R.find(**want)
            res, mins = R.get(**want), job_minutes(R, e)
            cells.append(cell(res))
            minutes.append(mins)
            if label == LEVERS[0][0]:
                base[seed] = res, mins, e
                continue
            base_res, base_mins, _ = base[seed]  # today's row comes first
            if res and base_res:
                pairs.append((res, base_res))
            if mins is not None and base_mins:
                ratios.append(mins / base_mins)
        time_cell = "" if label == LEVERS[0][0] else "—" if not ratios else \
            f"{sum(ratios) / len(ratios):.2f}x ({len(ratios)} seed{'s' * (len(ratios) > 1)})"
        rows.append([label] + cells + [" / ".join("—" if m is None else f"{m:.1f}" for m in minutes), time_cell,
                                       "" if label == LEVERS[0][0] else paired_line(pairs)])
    return table(["recipe", *(f"encoder seed {s}" for s in range(RECIPE_SEEDS)), "minutes, seed by seed",
                  "minutes over today's, same seed", "success against today's, paired by encoder seed"], rows) \
        + "\n\n" + seeds_machines(R, base)


def seeds_machines(R, base) -> str:
    """Where each seed's jobs ran (its today's eval and head records' CPU and kernels): minutes compare within a
    seed only. base: {seed: (today's result, minutes, its eval)}."""
    out = []
    for seed, (_, _, e) in base.items():
        metas = [(R.record(k) or {}).get("meta", {}) for k in ([e["key"], e["head_key"]] if e else [])]
        got = sorted({f"{m.get('cpu') or 'CPU not recorded'}, {m.get('cpu_kernels') or 'kernels not recorded'}" for m in metas})
        out.append(f"seed {seed}: {'; '.join(got) or '—'}")
    return "Today's jobs ran on " + " · ".join(out) + ".\n"


def job_minutes(R, e):
    """An eval's minutes with its head's and encoder's (their records' seconds), or None when one is missing."""
    if e is None:
        return None
    keys = [e["key"], e["head_key"]]
    keys.append(R.plan.jobs[e["head_key"]].deps[0].replace(" cache", " encoder"))  # head <- cache <- encoder
    secs = [(R.record(k) or {}).get("meta", {}).get("seconds") for k in keys]
    return None if None in secs else sum(secs) / 60


SECTIONS = ((10, "## 10. ", performance_section),)  # (place in the document, how its heading starts, its writer)
