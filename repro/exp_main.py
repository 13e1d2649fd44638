"""Main (paper Table 1): diffusion and regression heads x {PTP, no-PTP, no-history}, B = 1, chunk 8.

Its section 1, section 1b (the same rows on lh_aloha_region, the paper code's LH ALOHA: the one experiment
that runs on VARIANT_TASKS) and the mechanism section (what the past slots of main's heads hold).
Its rows (jobs.MAIN) are shared: predictability and budget train them too.
"""
from __future__ import annotations

import numpy as np

import head
import infer
from repro import plots
from repro.jobs import DEFAULT_SAMPLER, MAIN, TASKS, VARIANT_TASKS, main_row_name, plan_name
from repro.render import (TASK_TITLE, MECHANISM_COLUMNS, gif_links, mechanism_cells, outcome_table, paired_line,
                          past_given_lines, seeds_cell, table, verify_gain_lines)

NAME = "main"
PLAN_TASKS = TASKS + VARIANT_TASKS  # the tasks it runs on: the variant tasks run this experiment only

PAPER = {  # the paper's Table 1: success rate, mean ± std over 3 seeds (arXiv 2505.09561)
    "Diffusion PTP": {"square": "0.89 ± 0.01", "lh_square": "0.93 ± 0.02", "lh_aloha": "0.98 ± 0.01"},
    "Diffusion no-PTP": {"square": "0.17 ± 0.01", "lh_square": "0.03 ± 0.02", "lh_aloha": "0.20 ± 0.19"},
    "Diffusion no-history": {"square": "0.79 ± 0.06", "lh_square": "0.12 ± 0.05", "lh_aloha": "0.28 ± 0.04"},
    "Regression PTP": {"square": "0.74 ± 0.02", "lh_square": "0.90 ± 0.05", "lh_aloha": "0.99 ± 0.02"},
    "Regression no-PTP": {"square": "0.78 ± 0.03", "lh_square": "0.89 ± 0.01", "lh_aloha": "1.00 ± 0.00"},
    "Regression no-history": {"square": "0.19 ± 0.01", "lh_square": "0.00 ± 0.00", "lh_aloha": "0.43 ± 0.03"},
}


def row_names() -> list:
    """The row names --rows accepts for the main table (h16_ptp, h16_noptp, ...)."""
    return [main_row_name(TASKS[0], kw) for _, kw in MAIN]


def plan(p, task):
    """Each row of MAIN at each of --seeds, with its B = 1 evaluation; --family and --rows pick rows."""
    cfg = p.cfg
    for seed in range(cfg.seeds):
        for label, kw in MAIN:
            if cfg.family and not label.lower().startswith(cfg.family):
                continue
            if cfg.rows and main_row_name(task, kw) not in cfg.rows.split(","):
                continue
            p.eval(task, NAME, p.head(task, NAME, seed=seed, **kw))


def main_results(doc, tasks=TASKS) -> dict:
    """{(row label, task): [eval JSON or None for each head seed]} of the main table."""
    R, cfg = doc.R, doc.cfg
    return {(label, task): [R.get(task=task, exp="main", name=plan_name(doc.plan, task, kw, s), samples=1,
                                  chunk=8) for s in range(cfg.seeds)]
            for label, kw in MAIN for task in tasks}


def main_table(doc) -> list:
    """Section 1: the paper's Table 1, ours beside the paper's, with the PTP / no-PTP pairs and a figure."""
    cfg, main_res = doc.cfg, main_results(doc)
    sampler = infer.sampler_name(*DEFAULT_SAMPLER).upper()
    md = [f"## 1. Main table (paper Table 1): history 16, chunk 8, one sample per query ({sampler} sampling "
          f"for the diffusion heads), heads trained {cfg.head_steps} steps at lr {head.Config.lr:g}, batch "
          f"{cfg.head_batch}\n"]
    rows, groups = [], {TASK_TITLE[t]: {} for t in TASKS}
    for label, _ in MAIN:
        row = [label]
        for task in TASKS:
            res = main_res[label, task]
            row += [seeds_cell(res), PAPER.get(label, {}).get(task, "—")]
            rates = [r["success_rate"] for r in res if r]
            groups[TASK_TITLE[task]][label] = float(np.mean(rates)) if rates else None
        rows.append(row)
    md.append(table(["method"] + [f"{TASK_TITLE[t]} {w}" for t in TASKS for w in ("(ours)", "(paper)")], rows))
    refs = {TASK_TITLE[t]: {m: float(PAPER[m][t].split(" ± ")[0]) for m in PAPER} for t in TASKS}
    plots.bars(doc.fig("main"), "Main table: success rate (bars: ours; black ticks: the paper)", groups, refs=refs)
    md.append("\nPTP against no-PTP, each training seed's two heads paired by held-out seed (the episodes only "
              "one of them solves decide a sign test):\n")
    for family in ("Diffusion", "Regression"):
        for task in TASKS:  # seed s of the PTP head against seed s of the no-PTP head
            pairs = zip(main_res[f"{family} PTP", task], main_res[f"{family} no-PTP", task])
            md.append(f"- {family}, {TASK_TITLE[task]}: {paired_line(pairs)}")
    md.append(f"\n![main table](fig_main.png)\n\nTraining seeds: a cell with ± is the mean ± std (numpy's, over "
              f"seeds) of the head seeds that exist, 0 to {cfg.seeds - 1}; a cell without is one seed (the paper: "
              f"3 seeds). One encoder per task (seed 0) is shared by all heads. How each policy succeeds and fails "
              f"(first episodes of its eval; each evaluation writes these GIFs under runs/, which git ignores: "
              f"the links open in the checkout that ran it, and assets/ keeps the README's few):\n")
    rows = [[label] + [gif_links(main_res[label, t][0]) for t in TASKS] for label, _ in MAIN]  # seed 0's
    md.append(table(["method"] + [TASK_TITLE[t] for t in TASKS], rows))
    md.append("\nHow the episodes ended, every head seed pooled (`outcome` in envs.py, read at the end of each "
              "episode). The memory failures are the cube put down on the WRONG side and the nut at the WRONG peg; "
              "the others are manipulation failures.\n")
    for task in TASKS:
        md.append(f"**{TASK_TITLE[task]}**:\n\n" + outcome_table({label: main_res[label, task] for label, _ in MAIN})
                  + "\n")
    return md


def variant_section(doc) -> list:
    """Section 1b: the main table's rows on lh_aloha_region (the paper code's LH ALOHA), where they were run."""
    res = main_results(doc, VARIANT_TASKS)
    md = []
    for task in VARIANT_TASKS:
        labels = [label for label, _ in MAIN if any(res[label, task])]
        heading = f"\n## 1b. {TASK_TITLE[task]}: the paper code's LH ALOHA\n"
        if not labels:
            md.append(heading + f"\nNot re-run yet at the current recipe: `python -m repro.experiments --only main "
                                f"--task {task}`.\n")
            continue
        lh = main_results(doc, ("lh_aloha",))
        md.append(heading + f"\nThe cube starts anywhere in one "
                  f"20 x 20 cm region and goes back to the nearer of two targets at its ends (within 5 cm, after "
                  f"being carried 15 cm away); the two modes meet under the meeting point. `python -m "
                  f"repro.experiments --only main --task {task} --rows ...` trains the rows shown, on an encoder "
                  f"of its own, and `lh_aloha`'s cells stand beside them.\n")
        md.append(table(["method", f"{TASK_TITLE[task]} (ours)", "LH ALOHA (ours)", "LH ALOHA (paper)"],
                        [[label, seeds_cell(res[label, task]), seeds_cell(lh[label, "lh_aloha"]),
                          PAPER.get(label, {}).get("lh_aloha", "—")] for label in labels]))
        md.append("\nPaired by held-out seed, PTP against the paper's no-PTP: "
                  + paired_line(zip(res["Diffusion PTP", task], res["Diffusion no-PTP", task])) + "\n")
        md.append("How the episodes ended (the memory failure: the cube put down at the WRONG target):\n\n"
                  + outcome_table({label: res[label, task] for label in labels}) + "\n")
    return md


def mechanism_section(doc) -> list:
    """The past slots and the executed chunk of each main-table head (seed 0), from runs/<task>/mechanism.json."""
    md = ["\n## The mechanism: what the past slots hold, and the executed chunk\n\nOn held-out expert "
          "demonstrations (`python -m repro.mechanism --task T`: seeds 2,000,000 + i, every 6th frame's window, "
          "DDPM, one sample), the mean squared error in normalised action units of the past tokens against the "
          "true past actions (`random`: another window's true past, what knowing nothing scores), of the "
          "executed chunk against the expert's next 8 actions, and of that chunk when the past slots are "
          "given the true past actions noised to each denoising step (the no-PTP training input). `reliance`: "
          "the current and future tokens' training loss with pure noise in the past slots, over the loss with "
          "the noised true past (1: the past inputs are ignored).\n"]
    for task in TASKS + VARIANT_TASKS:
        rows = [[label] + mechanism_cells(doc, task, plan_name(doc.plan, task, kw, 0)) for label, kw in MAIN]
        rows = [row for row in rows if set(row[1:]) != {"—"}]  # a head not measured (or not trained) has no row
        if rows:
            md.append(f"**{TASK_TITLE[task]}**:\n\n" + table(["head"] + MECHANISM_COLUMNS, rows) + "\n")
        else:
            md.append(f"**{TASK_TITLE[task]}**: — (`python -m repro.mechanism --task {task}`)\n")
        md += past_given_lines(doc, task, [plan_name(doc.plan, task, dict(MAIN)["Diffusion no-PTP"], s)
                                           for s in range(doc.cfg.seeds)])
    return md + verify_gain_lines(doc, TASKS + VARIANT_TASKS)


SECTIONS = ((1, "## 1. ", main_table), (1.1, "## 1b. ", variant_section),  # (place in the document, how its
            (1.2, "## The mechanism", mechanism_section))                # heading starts, its writer)
