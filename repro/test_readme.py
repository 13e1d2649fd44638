"""README.md's commands run as shown, in the order shown, at a tiny size; the README stays short and its links resolve.

    python -m pytest -q repro/test_readme.py --durations=5

The `python ...` lines of the README's ```bash blocks are parsed (split at `&&`, comments dropped) and run in one
fresh interpreter, each with the size flags of TINY added after the README's own (argparse keeps the last value
given): a renamed or removed flag in the README fails here, and so does a command that no longer runs. They run in
conftest's background build, beside the other tests, and the test reads what they printed.
test_all.py checks that the README's files exist and its stage commands parse; this file checks the rest.
"""
import json
import os
import re
import shlex

from conftest import ROOT, TINY_HEAD, bench_quick_args, demos_step, run_here, run_script

README = open(os.path.join(ROOT, "README.md")).read()
MAX_LINES = 300


# ----------------------------------------------------------------------------------------------
# the commands, as the README shows them, plus their tiny sizes

# command -> the flags added after the README's own, given the runs folder. Every command gets --runs; the rest
# only shrinks a budget (steps, episodes, batch, sizes) or keeps repro.experiments to planning.
TINY = {
    "data.py": lambda r: ["--episodes", "3", "--gif-size", "32", "--runs", r],
    "encoder.py": lambda r: ["--steps", "2", "--batch-size", "4", "--runs", r],
    "cache.py": lambda r: ["--runs", r],
    "head.py": lambda r: ["--steps", "2", "--batch-size", "4", *TINY_HEAD, "--runs", r],  # + --name: see DRIVER
    "infer.py": lambda r: ["--episodes", "2", "--gifs", "0", "--runs", r],  # + shorter episodes: see DRIVER
    "predictability.py": lambda r: ["--folds", "2", "--windows", "1", "--steps", "10", "--runs", r],
    # the whole plan would train for hours at any size: it is planned only, at test_repro.py's tiny budget
    "repro.experiments": lambda r: ["--dry-run", "--episodes", "2", "--gifs", "0", "--head-steps", "3",
                                    "--encoder-steps", "3", "--jobs", "1", "--threads", "1", "--runs", r,
                                    "--docs", os.path.join(r, "docs")],
    "repro.records": lambda r: ["--runs", r, "--records", os.path.join(r, "records")],
    "repro.report": lambda r: ["--episodes", "2", "--head-steps", "3", "--encoder-steps", "3", "--runs", r,
                               "--docs", os.path.join(r, "docs")],
    "repro.mechanism": lambda r: ["--episodes", "1", "--every", "20", "--runs", r],
    "repro.bench": None,  # ~35 s at any size, 4x this file: see test_readme_bench_command_is_conftests_quick_bench
}
EVAL_STEPS = 24  # infer.py's episodes stop after 3 queries, not 160 steps: DDPM's 100 denoising steps a query stay


def readme_commands():
    """Every command line of the README's ```bash blocks, in order, as words (comments dropped, `&&` split)."""
    found = []
    for block in re.findall(r"```bash\n(.*?)```", README, re.S):
        for line in block.splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words:
                    found.append(words)
    return found


def ci_test_command():
    """The pytest line of .ci/run, as words, without its environment assignments."""
    line = next(l for l in open(os.path.join(ROOT, ".ci", "run")) if " -m pytest " in l)
    return [w for w in shlex.split(line) if "=" not in w]


def tiny(words, runs):
    """A README command -> the argv run here (after `python`), or None for one that is not run here."""
    if words[:2] == ["pip", "install"]:
        return None
    assert words[0] == "python", f"a README command this test does not know: {' '.join(words)}"
    if words[1:3] == ["-m", "pytest"]:
        assert words == ci_test_command(), f"the README's test command {words} is not CI's {ci_test_command()}"
        return None
    name = words[2] if words[1] == "-m" else words[1]
    assert name in TINY, f"README command {' '.join(words)}: add its tiny flags to TINY"
    if TINY[name] is None:
        return None
    # a path under the README's runs/ is under the test's runs folder, and an evaluation of --episodes 2 is
    # filed with _n2 (infer.output_stem), so that it never overwrites a full one
    shown = [re.sub(r"^(.*/eval_[^/]*)\.(npz|json)$", r"\1_n2.\2", os.path.join(runs, w[5:]))
             if w.startswith("runs/") else w for w in words[1:]]
    return shown + TINY[name](runs)


# Runs each [argv, number of words the README showed] of sys.argv[1] in this one interpreter, as `python <argv>`
# would (torch is imported once, not once a command), and prints "exit <code> <seconds>" after each; the
# evaluations' episodes last sys.argv[2] steps.
DRIVER = r"""
import json, runpy, sys, time, traceback
import cli, envs, head
full_length, eval_steps = envs.LhAloha.max_steps, int(sys.argv[2])
for argv, n_shown in json.loads(sys.argv[1]):
    if argv[0] == "head.py":  # the file the README's command writes, whatever the tiny width makes of its name
        argv = argv + ["--name", head.resolve(cli.parse_config(head.Config, argv[1:n_shown])).name]
    envs.LhAloha.max_steps = eval_steps if argv[0] == "infer.py" else full_length  # the experts' demos need it all
    start, code = time.time(), 0
    sys.argv = argv[1:] if argv[0] == "-m" else argv
    try:
        if argv[0] == "-m":
            runpy.run_module(argv[1], run_name="__main__", alter_sys=True)
        else:
            runpy.run_path(argv[0], run_name="__main__")
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else int(e.code is not None)
    except Exception:
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    print(f"exit {code} {time.time() - start:.1f}", file=sys.stderr, flush=True)
    if code:
        break
"""


def readme_run_commands(runs):
    """[(argv, number of words the README showed)]: conftest's 3 demos (encoder.py, the quickstart's first
    command, would collect 100), then every README command that runs here, at its tiny size under runs."""
    return [(demos_step(runs), 0)] + [(argv, len(words) - 1) for words in readme_commands()
                                      if (argv := tiny(words, runs)) is not None]


def test_readme_commands_run_in_order_at_a_tiny_size(readme_run):
    """conftest's background build ran `python -m repro.test_readme <runs>` (below): the driver's every command
    exits 0, in the README's order."""
    runs, out = readme_run
    r, commands = json.loads(out), readme_run_commands(runs)
    assert [a[0] for a, _ in commands][1:4] == ["encoder.py", "head.py", "infer.py"]  # the quickstart comes first
    ends = [line.split() for line in r["stderr"].splitlines() if re.fullmatch(r"exit -?\d+ [\d.]+", line)]
    for (argv, _), (_, code, seconds) in zip(commands, ends):
        assert code == "0", (f"README command `python {' '.join(argv)}` exited {code} after {seconds} s:\n"
                             f"{r['stdout'][-2000:]}\n{r['stderr'][-3000:]}")
    assert len(ends) == len(commands), f"the driver stopped after {len(ends)} commands:\n{r['stderr'][-3000:]}"


def test_readme_bench_command_is_conftests_quick_bench():
    """The README's `python -m repro.bench ...` is the start of conftest's bench_quick command: the quick bench takes
    ~35 s at any size, so it runs once, in conftest's background build, and test_repro.py's bench tests check
    that it exits 0 and writes every section."""
    shown = [words[1:] for words in readme_commands() if words[1:3] == ["-m", "repro.bench"]]
    assert shown, "the README shows no python -m repro.bench command"
    for words in shown:
        assert bench_quick_args("runs")[:len(words)] == words, f"{words}: not the start of conftest's bench_quick"


def test_readme_is_short_and_its_links_resolve():
    """At most MAX_LINES lines; every relative link opens a file, and every #anchor of a markdown file one of its
    headings (GitHub's anchors: lower case, punctuation dropped, each space a hyphen)."""
    n = README.count("\n")
    assert n <= MAX_LINES, f"README.md has {n} lines, more than {MAX_LINES}"
    for target in re.findall(r"\]\(([^)\s]+)\)", README):
        if target.startswith(("http://", "https://")):
            continue
        path, _, anchor = target.partition("#")
        path = os.path.join(ROOT, path) if path else os.path.join(ROOT, "README.md")
        assert os.path.exists(path), f"README link ({target}): no such file"
        if anchor and path.endswith(".md"):
            headings = re.findall(r"^#+ (.+)$", open(path).read(), re.M)
            anchors = {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}
            assert anchor in anchors, f"README link ({target}): no heading of {os.path.relpath(path, ROOT)} has it"


PAST_ACTION_HEAD = "mech_pa"


def past_action_mechanism_commands(runs):
    """After the README's commands: a head with past actions in its tokens (A.3), and the README's tiny
    repro.mechanism on it alone (the same settings: its entry joins the README heads' in mechanism.json)."""
    mech = ["-m", "repro.mechanism", "--task", "lh_aloha", *TINY["repro.mechanism"](runs)]
    return [["head.py", "--task", "lh_aloha", "--history", "4", "--steps", "3", "--batch-size", "8", *TINY_HEAD,
             "--past-actions", "--name", PAST_ACTION_HEAD, "--runs", runs],
            mech + ["--heads", PAST_ACTION_HEAD, "--verify-samples", "1"]]

if __name__ == "__main__":  # conftest's background build: python -m repro.test_readme <runs> -> what each printed
    import sys
    cmds = readme_run_commands(sys.argv[1])
    done = run_script("-c", DRIVER, json.dumps(cmds), str(EVAL_STEPS))
    out = {"stdout": done.stdout[-4000:], "stderr": done.stderr, "past_action": []}
    for argv in past_action_mechanism_commands(sys.argv[1]) if done.returncode == 0 else []:
        code, stdout, stderr = run_here(argv)  # in this interpreter, as conftest's build runs its own steps
        out["past_action"].append({"argv": argv, "returncode": code, "stdout": stdout, "stderr": stderr[-3000:]})
    print(json.dumps(out))
