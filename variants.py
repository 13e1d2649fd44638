"""Our diagnostics and variants: everything here is ours, not the paper's method, and nothing else is.

The core (policy.py, head.py, infer.py) runs the paper's method; each of ours changes it through one of two
seams, and the core names none of them but where it calls this module:
- the observation features (obs_features): the nuisance features between a frame's embedding and its
  proprio (head.py --nuisance), and the corrupted history (infer.py --corrupt-history, corrupt);
- the denoiser's input (VariantDenoiser, Probe): the hidden past proprio (head.py --hide-past-proprio),
  the zeroed inputs of the tokens without a loss (--zero-unsupervised), every observation read by every
  action token (--no-obs-mask), the given past (infer.py --past-given) and the untrained slots kept
  (repro/mechanism.py).
Beside them, at test time: noisy execution (infer.py --action-noise, executed), the branch that runs one chosen
candidate for a few steps (--branch-at, branch: repro/branch_headroom.py's closed-loop headroom), and one
measurement of a rollout, how far the chosen plan moves between queries (note_plan).
The flags live in HeadVariants and EvalVariants, which head.Config and infer.Config inherit. A head's
checkpoint stores its denoiser as VariantConfig (the keys it always had); build_denoiser rebuilds it.

Letters as in policy.py: N queries, B candidates, To observation steps, H action tokens, A action dim,
E embedding, n nuisance features, P proprio.
"""
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

import cli
import data
import diffusion
import policy
import sim

NUISANCE_STREAM = 7  # episode_nuisance's generator: (this, the episode's seed), apart from the env's and the demos'
EXEC_NOISE_STREAM = 11  # --action-noise's generator: (this, the episode's seed), apart from the policy's
EXEC_NOISE_RHO = 0.9    # --action-noise's AR(1) correlation a control step: it drifts over about a second at 10 Hz
BRANCH_STEPS = 8  # --branch-at commits to its candidate for the card's chunk: long enough to count in closed loop


@dataclass
class HeadVariants:
    """head.py's flags for our variants (head.Config inherits them)."""
    no_obs_mask: bool = field(default=False, metadata={"help": "our variant: every action token reads every "
                                                                "observation (the paper's code masks the later ones)"})
    zero_unsupervised: bool = field(default=False, metadata={
        "help": "our variant: tokens without a loss (no-PTP past tokens) get no input (the paper's code feeds them "
                "the noised true actions)"})
    hide_past_proprio: bool = field(default=False, metadata={"help": "diagnostic: zero the proprio of every past "
                                                                      "observation token, so that the memory must "
                                                                      "come from the frames"})
    nuisance: int = field(default=0, metadata={"help": "a richer observation: N task-free features per frame "
                                                        "(variants.episode_nuisance), in training and at test time"})


@dataclass
class EvalVariants:
    """infer.py's flags for our diagnostics (infer.Config inherits them)."""
    corrupt_history: str = field(default="none", metadata={
        "help": "diagnostic: shuffle the past frames, or truncate them to the last two (the older slots as at an "
                "episode start)", "choices": ["none", "shuffle", "truncate"]})
    past_given: bool = field(default=False, metadata={
        "help": "diagnostic: at every denoising step the past slots hold the executed actions noised to that "
                "step (a no-PTP head's training input), closing its train/test gap"})
    action_noise: float = field(default=0.0, metadata={
        "help": "noisy execution: temporally correlated noise (AR(1), correlation 0.9 a step) of this std in "
                "metres on every executed tool-centre target, so what is done differs from what was planned; "
                "the verifier compares with what was done (0: off)"})
    branch_at: int = field(default=-1, metadata={
        "help": "closed-loop headroom: at this control step (a query's) run candidate --branch-candidate of the "
                f"query's B for {BRANCH_STEPS} steps instead of the pick, then go on as before; one such run per candidate "
                "gives each candidate's value (repro/branch_headroom.py; -1: off)"})
    branch_candidate: int = field(default=0, metadata={"help": "--branch-at's candidate, 0 .. B-1"})


def check_head(cfg):
    cli.check_range("--nuisance", cfg.nuisance, 0)


def check_eval(cfg):
    cli.check_range("--action-noise", cfg.action_noise, 0.0, 0.05)
    cli.check_range("--branch-at", cfg.branch_at, -1)
    if cfg.branch_at >= 0:
        cli.check_range("--branch-candidate", cfg.branch_candidate, 0, cfg.samples - 1)
        if cfg.branch_at % cfg.chunk or BRANCH_STEPS % cfg.chunk:
            raise cli.UserError(f"--branch-at {cfg.branch_at} must fall on a query (a multiple of --chunk "
                                f"{cfg.chunk}) and --chunk must divide its {BRANCH_STEPS} steps: e.g. --chunk 1")
        if cfg.select != "ptp":  # the analysis needs the PTP pick the branch replaced; random is the mean over all
            raise cli.UserError("--branch-at logs the PTP pick it replaces: pass --select ptp")
    if cfg.past_given and cfg.samples > 1:  # every candidate's past slots would be the given actions
        raise cli.UserError(f"--past-given gives every candidate the executed past, so verification has nothing "
                            f"to pick by; pass --samples 1, not --samples {cfg.samples}")


def head_name_parts(cfg):
    """-> (after the past actions' _pa, at the end before the seed): the parts of head.variant_name that are ours,
    in the places their names have always had them (h16_noptp_zeroin_s0, h16_ptp_nz64_s0)."""
    c, To = cfg.past_tokens, cfg.history
    mid = "_nomask" if getattr(cfg, "no_obs_mask", False) else ""
    mid += "_zeroin" if getattr(cfg, "zero_unsupervised", False) and 0 <= c < To - 1 else ""
    mid += "_hideprop" if getattr(cfg, "hide_past_proprio", False) else ""
    return mid, f"_nz{cfg.nuisance}" if getattr(cfg, "nuisance", 0) else ""


def eval_name_part(cfg):  # infer.output_stem's part for our diagnostics: _shuffle, _pastgiven, _actnoise0.005
    extra = "" if cfg.corrupt_history == EvalVariants.corrupt_history else f"_{cfg.corrupt_history}"
    extra += ("_pastgiven" if cfg.past_given else "") + (f"_actnoise{cfg.action_noise:g}" if cfg.action_noise else "")
    return extra + (f"_branch{cfg.branch_at}c{cfg.branch_candidate}" if cfg.branch_at >= 0 else "")


# ------------------------------------------------------------------- SEAM 1: THE OBSERVATION FEATURES
def obs_features(emb, proprio, extra):
    """The ONE place an observation token's features are put together: (..., E), (..., P) and our nuisance
    features (..., n) (n = 0 without them) -> (..., E+n+P). The proprio stays last, so its columns are known."""
    return torch.cat([emb, extra, proprio], dim=-1)


def episode_nuisance(seed: int, T: int, dims: int, rho: float = 0.9) -> np.ndarray:
    """A richer observation's extra features (head.py --nuisance): (T, dims) float32 that say nothing about the
    task, a smooth random signal of the episode's own seed (AR(1), stationary N(0, 1), correlation rho per step).
    Drawn a row at a time, so the first L rows are the same whatever T: training and rollouts agree."""
    x = np.empty((T, dims), np.float32)
    if dims == 0 or T == 0:  # no nuisance (the default): skip the T-step loop every training and rollout would pay
        return x
    g = np.random.default_rng([NUISANCE_STREAM, seed])
    x[0] = g.standard_normal(dims)
    for t in range(1, T):
        x[t] = rho * x[t - 1] + np.sqrt(1 - rho ** 2) * g.standard_normal(dims)
    return x


def nuisance_frames(seeds, episode_ends, dims: int) -> np.ndarray:
    """The nuisance features of every frame of a flat demos array: (N, dims), episode i from seeds[i]."""
    lengths = np.diff(np.r_[0, episode_ends])
    return np.concatenate([episode_nuisance(int(sd), int(L), dims) for sd, L in zip(seeds, lengths)])


def rollout_nuisance(seeds, T: int, dims: int, device="cpu"):
    """(N, T, dims) for N episodes of T steps: what nuisance_frames gives the same episodes' demos."""
    return torch.from_numpy(np.stack([episode_nuisance(sd, T, dims) for sd in seeds])).to(device)


def corrupt(ct, valid, mode, s, gens):
    """The history diagnostic: which frame the head is shown in each of its To slots.
    ct (To,) true frame times, valid (n, To-1) -> seen (n, To) frame times, valid (n, To-1).
    "shuffle": the existing past frames in a random order (per episode, from its generator in gens; the
    current frame stays last).
    "truncate": only the current frame and the one s steps back; the older slots look as they do at an
    episode start (the oldest kept frame, marked invalid), i.e. what a no-history policy sees.
    The verifier still compares with the actions executed at the TRUE times: only the inputs change."""
    n, To = valid.shape[0], ct.shape[0]
    seen = ct.expand(n, To).clone()
    if mode == "shuffle":
        for j in range(n):
            past = valid[j].nonzero()[:, 0]                       # slots holding a real past frame
            perm = past[torch.randperm(len(past), generator=gens[j], device=gens[j].device)]
            seen[j, past] = ct[perm]
    elif mode == "truncate":  # slots older than t-s: the oldest kept frame, and marked as before the start
        old = ct[:-1] < ct[-1] - s                                      # (To-1,)
        seen[:, :-1] = torch.where(old, (ct[-1] - s).clamp(min=0), seen[:, :-1])
        valid = valid & ~old
    return seen, valid



def note_plan(run, ti, plan, chunk):
    """Ours, for verification: how far each query's chosen plan moves from the one before it, on the steps
    both cover. A random pick among B candidates can switch plans from one query to the next; a pick that
    must agree with the executed past should keep to one (B = 1 gives sampling's own jitter, the control).
    plan (n, F+1, A) normalised actions from the query's step on; adds each episode's RMS difference over the
    F+1-chunk shared steps to run.plan_change = [sum, count]."""
    shared = plan.shape[1] - chunk
    if shared <= 0:
        return
    if not hasattr(run, "plans"):  # (N, F+1, A): each episode's last chosen plan, NaN before its first query
        run.plans = torch.full((run.done_act.shape[0], *plan.shape[1:]), float("nan"), device="cpu")  # CPU on purpose
        run.plan_change = [0.0, 0]
    prev = run.plans[ti.cpu(), chunk:].to(plan.device)                         # (n, shared, A), the same steps
    d = (plan[:, :shared] - prev).pow(2).mean((1, 2)).sqrt()                   # (n,) NaN: no previous plan
    seen = ~torch.isnan(d)
    run.plan_change[0] += float(d[seen].sum())
    run.plan_change[1] += int(seen.sum())
    run.plans[ti.cpu()] = plan.detach().cpu()


def plan_change(run):
    """The mean of note_plan's differences over a rollout's queries, or None (chunk too long, no queries)."""
    total, n = getattr(run, "plan_change", (0.0, 0))
    return total / n if n else None


def executed(cfg, st, seeds, idx, act, a_norm, stats):
    """--action-noise: what the live episodes idx really execute. act (n, A) planned targets in metres, a_norm
    the same normalised -> (act, a_norm) with each episode's AR(1) noise on its tool-centre targets (the gripper
    commands as planned), or both unchanged when the flag is off. The noise of episode i comes from its own
    generator, seeded by (EXEC_NOISE_STREAM, its seed), so it does not depend on the batch."""
    if not cfg.action_noise:
        return act, a_norm
    if not hasattr(st, "exec_noise"):
        st.exec_noise = np.zeros((len(seeds), act.shape[1]))                     # (N, A), 0 before the first step
        st.exec_gens = [np.random.default_rng([EXEC_NOISE_STREAM, int(sd)]) for sd in seeds]
    positions = np.arange(act.shape[1]) % sim.HAND_DIMS != sim.GRIP             # (A,) x, y, z of every hand
    rho = EXEC_NOISE_RHO
    for i in idx:  # stationary AR(1): std cfg.action_noise at every step
        e = st.exec_gens[i].standard_normal(act.shape[1]) * positions
        st.exec_noise[i] = rho * st.exec_noise[i] + np.sqrt(1 - rho ** 2) * cfg.action_noise * e
    done = act + st.exec_noise[idx]
    return done, data.normalize(torch.as_tensor(done, dtype=a_norm.dtype, device=a_norm.device), stats)

# ------------------------------------------------------------------- SEAM 2: THE DENOISER'S INPUT
@dataclass
class VariantConfig(policy.DenoiserConfig):
    """A head's denoiser as its checkpoint stores it (model_config): the core's fields and ours."""
    obs_mask: bool = field(default=True, metadata={"help": "action token i reads observation tokens 0..i only "
                                                           "(False: --no-obs-mask)"})
    zero_unsupervised: bool = field(default=False, metadata={"help": "tokens without a loss get no input"})
    hidden_past: tuple = field(default=(), metadata={"help": "diagnostic: (lo, hi) features zeroed in every past "
                                                            "observation token, e.g. the proprio's"})


def denoiser_config(core: policy.DenoiserConfig, cfg, proprio_dim: int) -> VariantConfig:
    """head.py's model: the core's config with head.Config's variant flags; the proprio is the last proprio_dim
    features of a token (obs_features), before the actions that --past-actions appends."""
    hi = core.obs_dim - (core.action_dim if cfg.past_actions else 0)
    return VariantConfig(**asdict(core), obs_mask=not cfg.no_obs_mask, zero_unsupervised=cfg.zero_unsupervised,
                         hidden_past=(hi - proprio_dim, hi) if cfg.hide_past_proprio else ())


def build_denoiser(model_config) -> policy.Denoiser:
    """A VariantConfig, or a checkpoint's model_config dict (old ones included) -> the plain policy.Denoiser
    when every variant is off, else a VariantDenoiser. Both have the same weights' names and shapes."""
    d = asdict(model_config) if not isinstance(model_config, dict) else dict(model_config)
    vc = VariantConfig(**{**d, "hidden_past": tuple(d.get("hidden_past", ()))})
    core = {f.name for f in fields(policy.DenoiserConfig)}
    if (vc.obs_mask, vc.zero_unsupervised, vc.hidden_past) == (True, False, ()):
        return policy.Denoiser(policy.DenoiserConfig(**{k: v for k, v in asdict(vc).items() if k in core}))
    return VariantDenoiser(vc)


class VariantDenoiser(policy.Denoiser):
    """policy.Denoiser with our variants of its inputs; the paper's behaviour where each is off."""

    def __init__(self, cfg: VariantConfig):
        super().__init__(cfg)
        if not cfg.obs_mask:  # --no-obs-mask: a past token reads the later frames too
            self.memory_mask = None

    def encode_obs(self, obs):
        """With hidden_past, features lo:hi of the past tokens are zeroed, so training and every query alike see
        the past without them (the current token keeps them)."""
        if self.cfg.hidden_past:
            lo, hi = self.cfg.hidden_past
            keep = torch.ones_like(obs[:1])
            keep[:, :-1, lo:hi] = 0
            obs = obs * keep
        return super().encode_obs(obs)

    def fed_tokens(self, valid):
        """zero_unsupervised: only the supervised tokens get an input (the paper's code feeds every one)."""
        return (self.supervised * valid) if self.cfg.zero_unsupervised else super().fed_tokens(valid)


class Probe:
    """A head seen through our sampling diagnostics, for one policy.sample_actions call in the head's place.
    past_given (N, To-1, A): before every network call the past slots are overwritten by these actions noised to
    that step, the input a no-PTP head trained on, so the train/test gap of its past slots is closed.
    keep_untrained: the tokens without a loss come back as the reverse process left them, not as NaN."""

    def __init__(self, model, sched, past_given=None, keep_untrained=False):
        self.model, self.sched, self.given, self.keep_untrained = model, sched, past_given, keep_untrained

    def __getattr__(self, name):  # cfg, supervised, encode_obs, fed_tokens: the head's own
        return getattr(self.model, name)

    def __call__(self, noisy, t, obs_memory):
        return self.model(noisy, t, obs_memory)

    def step_input(self, x, t, generator):  # x (N*B, H, A) at step t
        if self.given is None:
            return x
        given = self.given.repeat_interleave(x.shape[0] // len(self.given), dim=0)  # (N*B, To-1, A)
        noised = self.sched.add_noise(given, diffusion.randn(given.shape, generator), t)
        return torch.cat([noised, x[:, given.shape[1]:]], 1)

    def shown_tokens(self, fed, valid):
        return fed if self.keep_untrained else self.model.shown_tokens(fed, valid)


def eval_model(cfg, model, sched, executed_past):
    """infer.py's head for one query: through a Probe with --past-given, else as it is."""
    return Probe(model, sched, past_given=executed_past) if cfg.past_given else model


def branch(cfg, st, ti, t, cand, pick, To):
    """Ours, the closed-loop headroom (--branch-at): from the query at step branch_at on, the live episodes ti run
    candidate branch_candidate's plan for BRANCH_STEPS steps, whatever the queries in between pick; then the
    policy goes on as before. cand (n, B, H, A), pick (n,) the PTP pick at that query, which is logged.
    Before branch_at every run of the same episode is the same run (its own generators), so B runs, one per
    candidate, give each candidate's value: did the episode succeed after it?"""
    at = cfg.branch_at
    if at < 0 or not at <= t < at + BRANCH_STEPS:
        return
    if t == at:
        st.branch_plan = torch.zeros(st.chosen.shape[0], BRANCH_STEPS, cand.shape[-1], device=cand.device)
        st.branch_plan[ti] = cand[:, cfg.branch_candidate, To - 1:To - 1 + BRANCH_STEPS]  # (n, K, A) from step t
        st.run.branch_ptp = {int(i): int(p) for i, p in zip(ti.tolist(), pick.tolist())}
    st.chosen[ti] = st.branch_plan[ti, t - at:t - at + cfg.chunk]


def branch_record(cfg, run):
    """--branch-at's part of an evaluation's summary: the step, the candidate run, and for each episode the PTP
    pick it replaced (None: the episode ended before the branch) -> dict, or None when off."""
    if cfg.branch_at < 0:
        return None
    picks = getattr(run, "branch_ptp", {})
    return {"at": cfg.branch_at, "candidate": cfg.branch_candidate, "steps": BRANCH_STEPS,
            "ptp_pick": [picks.get(i) for i in range(len(run.result))]}
