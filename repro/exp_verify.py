"""Verify (paper Fig. 7): B candidates, the PTP pick against a random pick (section 4)."""
from __future__ import annotations

import os

import numpy as np

import envs
import infer
from repro import branch_headroom, plots
from repro.jobs import CLOSED_LOOP_SAMPLER, DEFAULT_SAMPLER, REPORT_SEEDS, TASKS, VERIFY_MODES_RUNS, VERIFY_RUNS
from repro.render import TASK_TITLE, bench_lines, outcome_table, paired_line, seeded, table, verify_gain_lines

NAME = "verify"
PLAN_TASKS = TASKS  # the tasks it runs on

SAMPLES = (1, 3, 5, 10)              # verification budgets
UNDER_TRAINED_STEPS = 1000           # the "under-trained checkpoint" of the verification experiment: 25%
UNDER_TRAINED = f"h16_ptp_s0_{UNDER_TRAINED_STEPS}steps"
CONSTRAINED_STEPS = (200, 400)       # constrained compute: 5% and 10% of the head's steps besides the 25% above
HIDDEN = "h16_ptp_hideprop_s0"       # head.py --hide-past-proprio: a past the observations cannot show
STRIDE1 = "h16_ptp_st1_s0"           # head.py --subsample 1: past tokens at consecutive steps, as the paper's code
MODES = "h16_ptp_modes_s0"           # the PTP head on demos whose expert has two styles (data.py --styles 2)
STOCHASTIC = (*CLOSED_LOOP_SAMPLER, 1.0)  # DDIM-10 with eta = 1: DDPM-like stochastic candidates in 10 steps
NOISE = 0.005  # infer.py --action-noise (m): what is done drifts from the plan; a few times the expert's own
               # route noise, under the nut's 6.75 mm hole slack
HIDDEN_CLOSED = ("past proprio hidden, closed loop", HIDDEN, 1, CLOSED_LOOP_SAMPLER, SAMPLES, 0.0)
HIDDEN_CARD = ("past proprio hidden", HIDDEN, 8, DEFAULT_SAMPLER, SAMPLES, 0.0)  # the card's own chunk and sampler
VERIFY_SETTINGS = (  # verify's evals, in the report's order: (label, head, chunk, sampler, budgets B, action noise)
    ("closed loop", "h16_ptp_s0", 1, CLOSED_LOOP_SAMPLER, SAMPLES, 0.0),
    ("closed loop, no obs mask", "h16_ptp_nomask_s0", 1, CLOSED_LOOP_SAMPLER, SAMPLES, 0.0),  # --no-obs-mask
    *((f"under-trained, {round(100 * n / 4000)}% of the steps", f"h16_ptp_s0_{n}steps", 8, DEFAULT_SAMPLER, SAMPLES,
       0.0) for n in (*CONSTRAINED_STEPS, UNDER_TRAINED_STEPS)),
    HIDDEN_CLOSED,
    ("past proprio hidden, closed loop", HIDDEN, 1, STOCHASTIC, SAMPLES, 0.0),
    HIDDEN_CARD,
    ("several modes: two ways onto the goal", MODES, 8, DEFAULT_SAMPLER, SAMPLES, 0.0),
    ("several modes: two ways onto the goal, closed loop", MODES, 1, CLOSED_LOOP_SAMPLER, SAMPLES, 0.0),
    ("noisy execution", "h16_ptp_s0", 8, DEFAULT_SAMPLER, SAMPLES, NOISE),
    ("noisy execution, closed loop", "h16_ptp_s0", 1, CLOSED_LOOP_SAMPLER, SAMPLES, NOISE),
    ("the paper code's verifier: s = 1, closed loop", STRIDE1, 1, STOCHASTIC, SAMPLES, 0.0))
VERIFY_SEEDED = ("h16_ptp_s0", "h16_ptp_nomask_s0")  # the closed-loop pair takes --seeds (seed N: _sN); the
                                     # other heads stay seed 0's
CONFIRM_SEEDS, CONFIRM_EPISODES = 3, 200  # where a pick leads or trails random by more than a few of 50 episodes
                                          # at one head seed: 3 head seeds x 200 paired episodes, so 5 points show
CONFIRMED = (("lh_square", HIDDEN_CLOSED),  # (task, setting), each fixed by its 50 episodes: the pick 10:1 at B = 10
             ("lh_square", HIDDEN_CARD))    # and 22:9 over B = 3, 5, 10
HEADS = {"h16_ptp_s0": {}, "h16_ptp_nomask_s0": dict(no_obs_mask=True),  # a setting's head -> head.Config fields
         **{f"h16_ptp_s0_{n}steps": dict(steps=n, name=f"h16_ptp_s0_{n}steps")
            for n in (*CONSTRAINED_STEPS, UNDER_TRAINED_STEPS)},
         HIDDEN: dict(hide_past_proprio=True), STRIDE1: dict(subsample=1), MODES: dict(name=MODES)}
HEAD_RUNS = {MODES: VERIFY_MODES_RUNS}  # a setting's head -> its folder under --runs, where not VERIFY_RUNS


def setting_runs(root, name) -> str:
    """The folder of a setting's head (and its encoder and demos) under the root --runs."""
    return os.path.join(root, HEAD_RUNS.get(name, VERIFY_RUNS))


def task_settings(task, settings):
    """The settings that a task has: the several-mode ones only where its expert knows two styles."""
    return [s for s in settings if s[1] != MODES or envs.TASKS[task].STYLES > 1]

def plan(p, task):
    """Each setting of VERIFY_SETTINGS at each budget B, the PTP pick and (B > 1) the random one; the closed-loop
    pair at each of --seeds; each CONFIRMED setting of the task at CONFIRM_SEEDS x CONFIRM_EPISODES."""
    runs = os.path.join(p.cfg.runs, VERIFY_RUNS)  # its own encoder: rebuilding it never touches main's files
    p.head(task, NAME, 16, runs=runs)  # its PTP h16 head first
    for _, name, chunk, sampler, budgets, noise in task_settings(task, VERIFY_SETTINGS):
        for seed in range(p.cfg.seeds if name in VERIFY_SEEDED and not noise else 1):
            setting_evals(p, task, setting_runs(p.cfg.runs, name), seed, name, chunk, sampler, budgets, noise)
    for _, name, chunk, sampler, budgets, noise in (s for t, s in CONFIRMED if t == task):
        for seed in range(CONFIRM_SEEDS):
            setting_evals(p, task, setting_runs(p.cfg.runs, name), seed, name, chunk, sampler, budgets, noise,
                          episodes=CONFIRM_EPISODES)


def setting_evals(p, task, runs, seed, name, chunk, sampler, budgets, noise, episodes=None):
    """One setting's head at one seed, and its evals: the PTP pick at every B, the random pick at B > 1."""
    h = p.head(task, NAME, 16, runs=runs, seed=seed, **HEADS[name])
    for b in budgets:
        for sel in ("ptp", "random") if b > 1 else ("ptp",):
            p.eval(task, NAME, h, samples=b, select=sel, chunk=chunk, sampler=sampler, action_noise=noise,
                   runs=runs, episodes=episodes)


VERIFY_COMPARISONS = ("PTP pick against random pick", "PTP pick against B = 1 (plain sampling; at B = 5 the paper "
                      "reports about +5%)", "Control, random pick against B = 1 (the same policy in distribution: "
                      "any gap is noise)")


def verify_pairs(got, samples):
    """One verification setting's evals {"ptp": [eval at each B of samples], "random": [same]} (B = 1 is plain
    sampling, read from "ptp") -> {comparison: {which B: [(a, b) evals on the same seeds]}}, VERIFY_COMPARISONS
    in order: the paper's control (the PTP pick against a random pick among the same B), what verifying buys
    over plain sampling, and a control that can only show noise: a random pick among B samples IS the B = 1
    policy in distribution. The PTP-random pairs pool every B > 1 (each B has evals of its own); the pairs
    against B = 1 stay one B each: pooled, the one B = 1 eval would count each of its episodes once per B."""
    b1, ptp, rnd = got["ptp"][0], got["ptp"][1:], got["random"][1:]
    per_b = lambda evals: {budgets_label([b]): [(r, b1)] for b, r in zip(samples[1:], evals)}
    return dict(zip(VERIFY_COMPARISONS, ({budgets_label(samples[1:]): list(zip(ptp, rnd))}, per_b(ptp), per_b(rnd))))


def pool(into, pairs):
    """Add {key: {which B: [eval pairs]}} into `into`, group by group (new keys and groups appended in order)."""
    for key, groups in pairs.items():
        for which, ps in groups.items():
            into.setdefault(key, {}).setdefault(which, []).extend(ps)


def budgets_label(budgets) -> str:
    """(3, 5, 10) -> 'B = 3, 5, 10': how section 4 names the budgets a line or an outcome row pools."""
    return f"B = {', '.join(map(str, budgets))}"


def groups_line(groups) -> str:
    """{which B: [(a, b) eval pairs]} -> one paired_line, or one per group with its name."""
    if len(groups) == 1:
        return paired_line(next(iter(groups.values())))
    return "; ".join(f"{g}: {paired_line(pairs)}" for g, pairs in groups.items())


def verify_settings() -> list:
    """[(label, head name, chunk, sampler name, budgets B, noise)]: VERIFY_SETTINGS as the report names them."""
    return [(f"{label}, {infer.sampler_name(*sm).upper()}" if chunk == 1 else label, name, chunk,
             infer.sampler_name(*sm), budgets, noise) for label, name, chunk, sm, budgets, noise in VERIFY_SETTINGS]


def verification_section(doc) -> list:
    """Section 4: B candidates, PTP pick vs random pick, per task and pooled over the tasks."""
    closed_sampler, default_sampler = (infer.sampler_name(*sm) for sm in (CLOSED_LOOP_SAMPLER, DEFAULT_SAMPLER))
    md = [f"\n## 4. Verification budget (paper Fig. 7): B candidates, PTP pick vs random pick\n\nVerification "
          f"trains its own encoder and heads (`runs/{VERIFY_RUNS}/`, the main table's recipe), so its grid never "
          f"touches the main table's files. The settings, each where a pick could matter: the h16 PTP head run closed loop (chunk 1, sampled with "
          f"{closed_sampler.upper()}: the default sampler, {default_sampler.upper()}, costs 10x as many denoiser "
          f"passes a query, too many for a 2-core CPU at chunk 1 and B = 10); the same head trained with "
          f"`--no-obs-mask` (our variant: each past token also reads the frames after its time), in the same "
          f"closed loop; and under-trained heads (constrained compute, the paper's setting: "
          f"{', '.join(map(str, (*CONSTRAINED_STEPS, UNDER_TRAINED_STEPS)))} steps instead of {doc.cfg.head_steps}) "
          f"at chunk 8 with the default sampler. Then a past the observations cannot show: "
          f"the head trained with `--hide-past-proprio` (its past tokens see no proprio, so the frames alone must "
          f"give the past away), in closed loop with {closed_sampler.upper()}, with the same at eta = 1 "
          f"(`infer.py --eta 1`: stochastic candidates, as the paper's code samples them with DDPM), and at the "
          f"card's chunk 8 with {default_sampler.upper()}. Then several modes: the PTP head trained on demos "
          f"whose expert takes one of two ways onto the goal, drawn demo by demo (`data.py --styles 2`, "
          f"`runs/{VERIFY_MODES_RUNS}/`: from above, or low from the side, just over the goal's height), at "
          f"chunk 8 and in closed loop: the executed past shows which way the robot took. Then noisy execution "
          f"(`infer.py --action-noise {NOISE:g}`: "
          f"AR(1) noise of {1000 * NOISE:g} mm on every executed target, so what was done is not what was "
          f"planned, and the verifier compares with what was done), at chunk 8 and in closed loop. Last, the "
          f"verifier as the paper's code runs it: a head trained at s = 1 (`head.py --subsample 1`), whose past "
          f"tokens are the last 15 executed actions, in closed loop with stochastic candidates (eta = 1). "
          f"A cell's plan change is the RMS distance between consecutive queries' chosen plans on the steps "
          f"both cover (normalised actions): does a pick keep to one plan? The score compares normalised actions, the 0/1 gripper "
          f"at ±1 as the paper's code keeps it. B = 1 is plain sampling. The closed-loop "
          f"heads take head seeds 1, 2 with `--only verify --seeds 3`: a cell with ± is the mean ± std over the "
          f"seeds its row names, and every pair stays within a seed.\n"]
    pooled = {(s[0], c): {} for s in verify_settings() for c in VERIFY_COMPARISONS}  # -> {which B: pairs}
    for task in TASKS:
        lines, pairs = verification_task(doc, task)
        md += lines
        pool(pooled, pairs)
    md.append("Each setting, all tasks pooled (this treats the same held-out seeds at several B as independent "
              "episodes, which they are not quite: read it as a summary, not an exact test):\n\n"
              + "".join(f"- {setting}: {c}: {groups_line(groups)}\n" for (setting, c), groups in pooled.items()
                        if groups))
    return md + confirmation_lines(doc) + verify_gain_lines(doc, TASKS, (VERIFY_RUNS, VERIFY_MODES_RUNS)) + \
        branch_headroom.report_lines(doc.R) + bench_lines(doc.R, "verify")


def verification_task(doc, task):
    """One task's verification table, pairs, outcomes and figure -> (markdown lines, {(setting, comparison): pairs}).
    A closed-loop setting's head seeds (VERIFY_SEEDED) pool: a cell is the mean over the seeds that exist, pairs
    stay within a seed, and the episodes of every seed count in the outcomes."""
    rows, changes, series, outcomes, pairs, lines, missing, routes = [], [], {}, {}, {}, [], [], []
    picked = {}  # head name -> {seed: its PTP pick at each B}: the mask's own comparison, at the same seed and B
    for setting, name, chunk, sampler, budgets, noise in task_settings(task, verify_settings()):
        seeds = range(REPORT_SEEDS if name in VERIFY_SEEDED and not noise else 1)
        runs = setting_runs(doc.cfg.runs, name)
        got = {s: {sel: [doc.R.get(task=task, exp="verify", name=seeded(name, s), chunk=chunk, samples=b,
                                   sampler=sampler, select="ptp" if b == 1 else sel, action_noise=noise, runs=runs)
                         for b in budgets]
                   for sel in ("ptp", "random")} for s in seeds}
        picked.setdefault(name, {s: g["ptp"] for s, g in got.items()})  # the first setting of each head
        if not any(r for g in got.values() for rs in g.values() for r in rs):
            missing.append(setting)                                   # nothing run yet: one line, not 3 + 2 rows
            continue
        for g in got.values():  # each seed's pairs, pooled group by group
            pool(pairs, {(setting, c): groups for c, groups in verify_pairs(g, budgets).items()})
        lines += [f"- {setting}: {c}: {groups_line(pairs[setting, c])}\n" for c in VERIFY_COMPARISONS]
        outcomes[f"{setting}, B=1"] = [g["ptp"][0] for g in got.values()]  # which failures a pick removes
        outcomes.update({f"{setting}, {sel} pick, {budgets_label(budgets[1:])}": [r for g in got.values()
                                                                                  for r in g[sel][1:]]
                         for sel in ("ptp", "random")})
        routes += route_rows(setting, got, budgets)
        n = max(sum(g["ptp"][0] is not None for g in got.values()), 1)
        for sel in ("ptp", "random"):
            rates = {b: [g[sel][i]["success_rate"] for g in got.values() if g[sel][i]] for i, b in enumerate(budgets)}
            series[f"{setting}, {sel}"] = [(b, float(np.mean(r)) if r else None) for b, r in rates.items()]
            rows.append([setting if n == 1 else f"{setting} ({n} seeds)", sel] + [
                "" if b not in rates else rate_cell(rates[b]) for b in SAMPLES])
            changes.append(rows[-1][:2] + [change_cell([g[sel][i] for g in got.values()]) for i in range(len(budgets))])
    masked, unmasked = picked["h16_ptp_s0"], picked["h16_ptp_nomask_s0"]
    both = [pair for s in masked if s in unmasked for pair in zip(masked[s], unmasked[s])]
    lines.append(f"- the observation mask against none, PTP pick, every B, seed by seed: {paired_line(both)}\n")
    md = [f"**{TASK_TITLE[task]}**\n"]
    md += [table(["setting", "pick"] + [f"B={b}" for b in SAMPLES], rows) + "\n",
           "Paired by seed:\n\n" + "".join(lines)] if rows else []
    if missing:
        md.append(f"\nNot run yet on this task: {'; '.join(missing)} (`python -m repro.experiments --only verify "
                  f"--task {task}`).\n")
    if any(c != "—" for row in changes for c in row[2:]):
        md.append("\nPlan change, the RMS distance between consecutive queries' chosen plans on the steps both "
                  "cover (normalised actions; B = 1: sampling's own jitter, the control):\n\n"
                  + table(["setting", "pick"] + [f"B={b}" for b in SAMPLES], changes) + "\n")
    if any(r for rs in outcomes.values() for r in rs):
        md.append("\nHow the episodes ended, each pick's B > 1 pooled (does a pick remove the memory failures, "
                  "WRONG ..., or the manipulation ones?):\n\n" + outcome_table(outcomes, first="setting") + "\n")
    if routes:
        md.append("\nWhich of the expert's two ways each episode took (`route`: the hand held under the goal's height "
                  "away from it, after the carry, is the way from the side), and how many of those succeeded:\n\n"
                  + table(["setting", "pick", "B", "from above", "from the side"], routes) + "\n")
    if any(y is not None for pts in series.values() for _, y in pts):
        plots.lines(doc.fig(f"verify_{task}"), f"Verification budget: {TASK_TITLE[task]}", series, "samples B")
        md.append(f"![verify {task}](fig_verify_{task}.png)\n")
    return md, pairs


def confirmation_lines(doc) -> list:
    """CONFIRMED's settings at CONFIRM_SEEDS head seeds x CONFIRM_EPISODES episodes: one row per seed (B = 1, then
    the pick / random at each B), the pairs pooled over the seeds, and what is not run yet."""
    md = []
    for task, (label, name, chunk, sampler, budgets, noise) in CONFIRMED:
        runs = setting_runs(doc.cfg.runs, name)
        setting = next(v[0] for v in verify_settings() if v[0].startswith(label) and v[1:3] == (name, chunk)
                       and v[3] == infer.sampler_name(*sampler))
        get = lambda s, b, sel: doc.R.get(task=task, exp="verify", name=seeded(name, s), chunk=chunk, samples=b,
                                          sampler=infer.sampler_name(*sampler), select=sel, action_noise=noise,
                                          runs=runs, episodes=CONFIRM_EPISODES)
        got = {s: {sel: [get(s, b, "ptp" if b == 1 else sel) for b in budgets] for sel in ("ptp", "random")}
               for s in range(CONFIRM_SEEDS)}
        head = f"\n**Confirmation, {TASK_TITLE[task]}: {setting}**, at {CONFIRM_SEEDS} head seeds x " \
               f"{CONFIRM_EPISODES} held-out episodes each (`python -m repro.experiments --only verify --task {task}`"
        if not any(r for g in got.values() for rs in g.values() for r in rs):
            md.append(f"{head}): not run yet.\n")
            continue
        cell = lambda r: f"{r['success_rate']:.3f}" if r else "—"
        rows = [[f"seed {s}", cell(g["ptp"][0])] + [f"{cell(p)} / {cell(r)}" for p, r in
                                                    zip(g["ptp"][1:], g["random"][1:])] for s, g in got.items()]
        md.append(f"{head}; its first 50 episodes are the table's). A setting is confirmed here where its pick "
                  f"leads or trails random by more than a few of 50 episodes:\n\n"
                  + table(["head", "B=1"] + [f"B={b}: pick / random" for b in budgets[1:]], rows) + "\n\n")
        pooled = {}
        for g in got.values():
            pool(pooled, verify_pairs(g, budgets))
        change = lambda sel, i: change_cell([g[sel][i] for g in got.values()])
        changes = "; ".join([f"B = 1: {change('ptp', 0)}"] + [f"B = {b}: {change('ptp', i)} / {change('random', i)}"
                                                              for i, b in enumerate(budgets) if b > 1])
        left = [f"seed {s}" for s, g in got.items() if not all(r for rs in g.values() for r in rs)]
        ends = {"B=1": [g["ptp"][0] for g in got.values()]}  # which failures a pick removes, the seeds pooled
        ends.update({f"B={b}, {sel}": [g[sel][i] for g in got.values()] for i, b in enumerate(budgets) if b > 1
                     for sel in ("ptp", "random")})
        md.append("".join(f"- {c}, head seeds pooled: {groups_line(pooled[c])}\n" for c in VERIFY_COMPARISONS)
                  + f"- plan change (as in the table above), pick / random, the seeds' mean: {changes}\n"
                  + (f"- not run yet at every B: {', '.join(left)}\n" if left else "")
                  + "\nHow these episodes ended, the head seeds pooled:\n\n" + outcome_table(ends, first="pick") + "\n")
    return md


def route_rows(setting, got, budgets) -> list:
    """A setting's evals whose episodes name their route -> [setting, pick, B, 'n (k succeed)' per way] rows."""
    rows = []
    for sel in ("ptp", "random"):
        for i, b in enumerate(budgets):
            eps = [e for g in got.values() if g[sel][i] for e in g[sel][i]["episodes"] if "route" in e]
            if eps and (sel == "ptp" or b > 1):
                ways = [[e["success"] for e in eps if e["route"] == w] for w in ("above", "side")]
                rows.append([setting, sel, b] + [f"{len(w)} ({sum(w)} succeed)" for w in ways])
    return rows


def change_cell(results) -> str:
    """The evals of one cell (one per head seed, None: missing) -> the mean of their plan_change, or '—'."""
    got = [r["plan_change"] for r in results if r and r.get("plan_change") is not None]
    return f"{np.mean(got):.3f}" if got else "—"


def rate_cell(rates) -> str:
    """The success rates of one cell's head seeds -> '0.82', or their mean ± std: '0.81 ± 0.07'."""
    if not rates:
        return "—"
    return f"{rates[0]:.2f}" if len(rates) == 1 else f"{np.mean(rates):.2f} ± {np.std(rates):.2f}"


SECTIONS = ((4, "## 4. ", verification_section),)  # (place in the document, how its heading starts, its writer)
