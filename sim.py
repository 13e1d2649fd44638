"""The MuJoCo machinery every task shares: grippers in raw MJCF, the Env base class, expert Plans.

Idea: a gripper is a free body welded to a mocap target, so it grasps by friction; a task (envs.py)
only adds its objects, its reset distribution, its success rule and its scripted expert.

Interface (gymnasium's, without the dependency):
    env = envs.make("lh_aloha");  obs, info = env.reset(seed=0)     # reset(): the env's own stream goes on
    obs, reward, terminated, truncated, info = env.step(action);  info["success"]
    obs = {"image": (S, S, 3) uint8, "proprio": (P,) float32};  env.render(size) -> (size, size, 3)
    env.observation_space, env.action_space: gymnasium's spaces where it is installed, else stand-ins (Box, Dict)
    env.expert(rng) -> (T, A) planned expert actions for the episode just reset.
Where gymnasium is installed, importing envs registers every task: gymnasium.make("ptp/LhAloha-v0") (see
register_tasks) builds it as a gymnasium.Env, the same env step for step.

Action: per arm [x, y, z, grip] - the absolute target of the tool-centre point (between the finger
pads) in metres in the world frame (table top at z = 0) and the gripper command (1 open, 0 closed).
Targets are clipped to the workspace; the hand moves toward its target at most MAX_SPEED.
Proprio: per arm [x, y, z, opening] - the measured tool-centre point and finger opening (metres).
Control runs at 10 Hz (25 physics steps of 4 ms per control step).
"""
from __future__ import annotations

import os
from functools import cached_property

os.environ.setdefault("MUJOCO_GL", "egl")   # headless rendering; must be set before importing mujoco

import mujoco
import numpy as np

CONTROL_DT = 0.1                  # seconds per control step (10 Hz)
PHYSICS_DT = 0.004
SUBSTEPS = round(CONTROL_DT / PHYSICS_DT)
HAND_DIMS, GRIP = 4, 3  # a hand's action is [x, y, z, grip]: 4 numbers, the gripper command at index 3
HAND_PROPRIO = 4        # a hand's proprio is [x, y, z, opening]: its tool centre and its finger gap (observe)
MAX_SPEED = 0.4                   # m/s: a target farther than MAX_SPEED * CONTROL_DT is approached over several steps
FINGER_OPEN = 0.035               # half-gap between the finger pads when open (m)
FINGER_MAX = 0.04                 # each finger's joint range: [0, FINGER_MAX] (m)
WORKSPACE_LO = np.array([-0.35, -0.30, 0.018])
WORKSPACE_HI = np.array([0.35, 0.30, 0.30])
PROPRIO_SLACK = 0.05              # m: a measured hand (weld, contacts) stays this close to the workspace and
                                  # its finger range - the bounds of observation_space's proprio


# ----------------------------------------------------------------------------------------------
# MJCF building blocks

def hand_xml(name: str, pos, rgba: str, finger_damping: float = 2.0) -> str:
    """A floating parallel gripper: a free body (gravity-compensated) welded to a mocap target.

    PITFALL: fingers attached to a mocap body slip - mocap bodies are kinematic, so their contacts
    carry no relative velocity. The hand is a real free body pulled along by a weld instead.
    The body origin is the tool-centre point (TCP): the middle of the finger pads.
    `finger_damping` sets how fast the fingers close: fast fingers can ride over a thin object.
    """
    x, y, z = pos
    finger = ('<geom type="box" size="0.012 0.005 0.035" pos="0 {s}0.005 0.025" mass="0.02" '
              'condim="4" friction="1.5 0.02 0.001" rgba="{rgba}"/>')
    return f"""
    <body name="{name}_target" mocap="true" pos="{x} {y} {z}"/>
    <body name="{name}" pos="{x} {y} {z}" gravcomp="1">
      <freejoint name="{name}_free"/>
      <geom type="box" size="0.02 0.05 0.012" pos="0 0 0.072" mass="0.3" rgba="{rgba}"/>
      <geom type="cylinder" size="0.008 0.05" pos="0 0 0.13" mass="0.05" rgba="{rgba}"/>
      <body name="{name}_fl" gravcomp="1">
        <joint name="{name}_fl" type="slide" axis="0 1 0" range="0 {FINGER_MAX}" damping="{finger_damping}"/>
        {finger.format(s="", rgba=rgba)}
      </body>
      <body name="{name}_fr" gravcomp="1">
        <joint name="{name}_fr" type="slide" axis="0 -1 0" range="0 {FINGER_MAX}" damping="{finger_damping}"/>
        {finger.format(s="-", rgba=rgba)}
      </body>
    </body>"""


def hand_extras(name: str) -> str:
    """Weld to the mocap target, coupled fingers, one position actuator (inside <mujoco>)."""
    return f"""
  <equality>
    <weld body1="{name}_target" body2="{name}" solref="0.01 1" relpose="0 0 0 1 0 0 0"/>
    <joint joint1="{name}_fr" joint2="{name}_fl" polycoef="0 1 0 0 0"/>
  </equality>
  <contact><exclude body1="{name}_fl" body2="{name}_fr"/></contact>
  <actuator><position name="{name}_grip" joint="{name}_fl" kp="200" ctrlrange="0 {FINGER_MAX}"/></actuator>"""


def scene_xml(body: str, extras: str, size: int = 256) -> str:
    # Shadows and multisampling dominate software-rendering cost: both off.
    return f"""
<mujoco>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{size}" offheight="{size}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5"/>
  </visual>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="table" type="box" size="0.42 0.36 0.02" pos="0 0 -0.02" rgba="0.55 0.52 0.48 1"/>
    <camera name="main" pos="0 -0.4 0.9" xyaxes="1 0 0 0 0.906 0.423" fovy="42"/>
    {body}
  </worldbody>
  {extras}
</mujoco>"""


# ----------------------------------------------------------------------------------------------
# The shared environment machinery

class Env:
    """Base class: physics stepping, hands, rendering, success bookkeeping. Subclasses define the
    scene (`xml`), the reset distribution (`_reset_objects`), `_check_success` and `expert`."""

    hands: tuple = ()
    max_steps = 200
    name = "env"
    STYLES = 1                                                # ways the expert knows to do the task (expert's style)
    metadata = {"render_modes": ["rgb_array"], "render_fps": round(1 / CONTROL_DT)}   # gymnasium's
    _np_random = None                                         # the reset distribution's generator (reset)
    _np_random_seed = None

    def __init__(self, image_size: int = 64, render_mode: str | None = "rgb_array"):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' (render() returns the frame)")
        self.image_size = image_size
        self.render_mode = render_mode
        self.model = mujoco.MjModel.from_xml_string(self.xml())
        self.data = mujoco.MjData(self.model)
        self._renderers = {}
        m = self.model
        self._mocap = [m.body(f"{h}_target").mocapid[0] for h in self.hands]
        self._hand_body = [m.body(h).id for h in self.hands]
        self._finger_qadr = [m.jnt_qposadr[m.joint(f"{h}_fl").id] for h in self.hands]
        self._grip_act = [m.actuator(f"{h}_grip").id for h in self.hands]
        self.action_dim = HAND_DIMS * len(self.hands)
        self.proprio_dim = HAND_PROPRIO * len(self.hands)
        self.action_low = np.tile(np.r_[WORKSPACE_LO, 0.0], len(self.hands)).astype(np.float32)
        self.action_high = np.tile(np.r_[WORKSPACE_HI, 1.0], len(self.hands)).astype(np.float32)

    # -- subclass hooks
    def xml(self) -> str: raise NotImplementedError
    def _reset_objects(self, rng): raise NotImplementedError
    def _check_success(self) -> bool: raise NotImplementedError
    def _track(self): pass                                   # per-step bookkeeping (e.g. "visited centre")

    def route(self):
        """Which of the expert's ways onto the goal the episode took (a task whose expert has STYLES > 1), or None."""
        return None
    def outcome(self) -> str: return "success" if self.success else "failure"  # how it ended (report)
    def expert(self, rng) -> np.ndarray: raise NotImplementedError

    # -- gymnasium's API
    def reset(self, seed: int | None = None, options: dict | None = None):
        """A seed reseeds the env's generator (np.random.default_rng(seed): the same seed, the same episode);
        None continues its stream (on a first reset, a fresh one from the OS's entropy), as in gymnasium.
        The tasks define no `options`."""
        if options:
            raise ValueError(f"{self.name} takes no reset options, got {sorted(options)}")
        if seed is not None or self._np_random is None:
            self._reseed(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.home = self._home_poses()
        for i, p in enumerate(self.home):
            self._set_hand(i, p)
        self._reset_objects(self._np_random)
        self.data.ctrl[self._grip_act] = FINGER_OPEN
        mujoco.mj_forward(self.model, self.data)
        # let the objects settle on the table before the first observation
        for _ in range(SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        self.t = 0
        self.success = False
        return self._obs(), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(len(self.hands), HAND_DIMS),
                    self.action_low.reshape(-1, HAND_DIMS), self.action_high.reshape(-1, HAND_DIMS))
        d = self.data
        start = d.mocap_pos[self._mocap].copy()                        # (n_hands, 3)
        delta = a[:, :3] - start
        dist = np.linalg.norm(delta, axis=1, keepdims=True)
        step_max = MAX_SPEED * CONTROL_DT
        end = start + delta * np.minimum(1.0, step_max / np.maximum(dist, 1e-9))
        d.ctrl[self._grip_act] = a[:, GRIP] * FINGER_OPEN
        for k in range(SUBSTEPS):                                       # move the targets smoothly
            d.mocap_pos[self._mocap] = start + (end - start) * (k + 1) / SUBSTEPS
            mujoco.mj_step(self.model, d)
        self.t += 1
        self._track()
        self.success = self.success or self._check_success()
        terminated = self.success
        truncated = self.t >= self.max_steps and not terminated
        return self._obs(), float(self.success), terminated, truncated, self._info()

    def _reseed(self, seed):
        """np.random.default_rng(seed), or with seed None a fresh generator from the OS's entropy (gymnasium's)."""
        entropy = np.random.SeedSequence() if seed is None else None
        self._np_random = np.random.default_rng(seed if entropy is None else entropy)
        self._np_random_seed = seed if entropy is None else entropy.entropy

    @property
    def np_random(self) -> np.random.Generator:
        """The generator of the reset distribution (gymnasium's name): seeded by reset(seed=...)."""
        if self._np_random is None:
            self._reseed(None)
        return self._np_random

    @np_random.setter
    def np_random(self, rng: np.random.Generator):
        self._np_random, self._np_random_seed = rng, -1       # -1: gymnasium's "seed unknown"

    @property
    def np_random_seed(self):
        """np_random's seed (gymnasium's): the last seed reset was given, the entropy drawn, or -1."""
        self.np_random                                        # made at first use, as in gymnasium
        return self._np_random_seed

    @cached_property
    def action_space(self):
        """Box(action_low, action_high): per arm [x, y, z, grip], as step clips it."""
        return spaces().Box(self.action_low, self.action_high, dtype=np.float32)

    @cached_property
    def observation_space(self):
        """Dict(image: Box(0, 255, (S, S, 3), uint8), proprio: Box(P,) float32). The proprio bounds: per arm
        the workspace (x, y, z) and the finger range (opening), each widened by PROPRIO_SLACK."""
        lo = np.tile(np.r_[WORKSPACE_LO, 0.0], len(self.hands)) - PROPRIO_SLACK
        hi = np.tile(np.r_[WORKSPACE_HI, FINGER_MAX], len(self.hands)) + PROPRIO_SLACK
        s = spaces()
        return s.Dict({"image": s.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8),
                       "proprio": s.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)})

    def render(self, size: int = 192, camera: str = "main") -> np.ndarray:
        if size not in self._renderers:
            self._renderers[size] = mujoco.Renderer(self.model, size, size)
        r = self._renderers[size]
        r.update_scene(self.data, camera=camera)
        return r.render()

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers = {}

    # -- helpers
    def _home_poses(self):
        raise NotImplementedError

    def _set_hand(self, i, pos):
        m, d = self.model, self.data
        d.mocap_pos[self._mocap[i]] = pos
        qadr = m.jnt_qposadr[m.body_jntadr[self._hand_body[i]]]
        d.qpos[qadr:qadr + 3] = pos
        d.qpos[qadr + 3:qadr + 7] = [1, 0, 0, 0]
        d.qpos[self._finger_qadr[i]] = FINGER_OPEN
        d.qpos[self._finger_qadr[i] + 1] = FINGER_OPEN

    def tcp(self, i) -> np.ndarray:
        return self.data.xpos[self._hand_body[i]].copy()

    def opening(self, i) -> float:
        return float(self.data.qpos[self._finger_qadr[i]])

    def _obs(self):
        proprio = np.concatenate([np.r_[self.tcp(i), self.opening(i)] for i in range(len(self.hands))])
        return {"image": self.render(self.image_size), "proprio": proprio.astype(np.float32)}

    def _info(self):
        return {"success": self.success, "t": self.t}

    def body_pos(self, name) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def set_object_pose(self, name, pos, yaw=0.0):
        """Put free body `name` at `pos` with rotation `yaw` about z, at rest (resets, tests)."""
        m, d = self.model, self.data
        j = m.body(name).jntadr[0]
        qadr, vadr = m.jnt_qposadr[j], m.jnt_dofadr[j]
        d.qpos[qadr:qadr + 7] = np.r_[pos, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        d.qvel[vadr:vadr + 6] = 0
        mujoco.mj_forward(m, d)


# ----------------------------------------------------------------------------------------------
# gymnasium, where it is installed: its spaces, its registry. The method never needs it.

def spaces():
    """gymnasium.spaces where gymnasium is installed; else this module's stand-ins, Box and Dict."""
    try:
        from gymnasium import spaces as gym_spaces
    except ImportError:
        return StandIn
    return gym_spaces


class Box:
    """A stand-in for gymnasium.spaces.Box: low, high, shape, dtype; contains and sample."""

    def __init__(self, low, high, shape=None, dtype=np.float32, seed=None):
        self.dtype = np.dtype(dtype)
        shape = np.shape(low) if shape is None else tuple(shape)
        self.low, self.high = (np.broadcast_to(b, shape).astype(self.dtype) for b in (low, high))
        self.shape, self.np_random = shape, np.random.default_rng(seed)

    def seed(self, seed=None):
        self.np_random = np.random.default_rng(seed)

    def contains(self, x) -> bool:
        x = x if isinstance(x, np.ndarray) else np.asarray(x, dtype=self.dtype)
        return bool(x.shape == self.shape and np.can_cast(x.dtype, self.dtype)
                    and np.all(x >= self.low) and np.all(x <= self.high))

    def sample(self):
        if np.issubdtype(self.dtype, np.integer):
            return self.np_random.integers(self.low, self.high, self.shape, dtype=self.dtype, endpoint=True)
        return self.np_random.uniform(self.low, self.high, self.shape).astype(self.dtype)

    __contains__ = contains

    def __repr__(self):
        return f"Box({self.low.min()}, {self.high.max()}, {self.shape}, {self.dtype})"


class Dict:
    """A stand-in for gymnasium.spaces.Dict: `spaces` (name -> space); contains and sample."""

    def __init__(self, spaces: dict, seed=None):
        self.spaces = dict(spaces)
        self.seed(seed)

    def seed(self, seed=None):
        for i, s in enumerate(self.spaces.values()):
            s.seed(None if seed is None else [seed, i])

    def __getitem__(self, key):
        return self.spaces[key]

    def keys(self):
        return self.spaces.keys()

    def contains(self, x) -> bool:
        return isinstance(x, dict) and x.keys() == self.spaces.keys() and all(
            s.contains(x[k]) for k, s in self.spaces.items())

    def sample(self) -> dict:
        return {k: s.sample() for k, s in self.spaces.items()}

    __contains__ = contains

    def __repr__(self):
        return f"Dict({self.spaces!r})"


class StandIn:
    Box, Dict = Box, Dict


_GYM_CLASSES = {}


def gymnasium_class(cls):
    """Task class `cls` with gymnasium.Env among its bases (made once): what gymnasium.make builds and
    check_env accepts. The task's own methods come first in its MRO, so it is the same env step for step."""
    import gymnasium
    if cls not in _GYM_CLASSES:
        _GYM_CLASSES[cls] = type(cls.__name__, (cls, gymnasium.Env), {"__module__": cls.__module__})
    return _GYM_CLASSES[cls]


def gym_id(cls, namespace: str = "ptp") -> str:
    return f"{namespace}/{cls.__name__}-v0"          # lh_aloha's LhAloha: "ptp/LhAloha-v0"


def register_tasks(tasks: dict) -> list:
    """Register every task class of `tasks` with gymnasium (ids: gym_id), with TimeLimit at its max_steps;
    a no-op where gymnasium is not installed (the method does not import it). Returns the ids registered.
        gymnasium.make("ptp/LhAloha-v0", image_size=64)    # kwargs: the task's own (image_size)"""
    try:
        import gymnasium
    except ImportError:
        return []
    ids = [gym_id(cls) for cls in tasks.values()]
    for env_id, cls in zip(ids, tasks.values()):
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=gymnasium_class(cls), max_episode_steps=cls.max_steps)
    return ids


# ----------------------------------------------------------------------------------------------
# Expert plans: waypoints joined by smooth (smoothstep) segments, with noise on every waypoint,
# every segment duration, and a little smooth jitter on top.

class Plan:
    """Accumulates per-arm keyframes; `actions()` returns the dense (T, A) action sequence."""

    def __init__(self, starts, grips, rng):
        self.rng = rng
        self.keys = [[(0, np.asarray(p, float), g)] for p, g in zip(starts, grips)]
        self.t = 0

    def move(self, arm, target, steps, grip=None, others_hold=True):
        """Arm `arm` goes to `target` over `steps` (+-1 random) control steps; others hold."""
        steps = max(1, steps + int(self.rng.integers(-1, 2)))
        self.t += steps
        last = self.keys[arm][-1]
        self.keys[arm].append((self.t, np.asarray(target, float), last[2] if grip is None else grip))
        return self

    def wait(self, steps):
        """Advance the clock by `steps` (+-1). PITFALL: an arm holds still only once `sync()` gives it
        a keyframe at the new time; otherwise its next `move` is stretched over the wait."""
        self.t += max(1, steps + int(self.rng.integers(-1, 2)))
        return self

    def sync(self):
        """Align every arm's last keyframe time with the plan's clock (they hold still meanwhile)."""
        for keys in self.keys:
            if keys[-1][0] < self.t:
                keys.append((self.t, keys[-1][1], keys[-1][2]))
        return self

    def actions(self, tail=10, jitter=0.002) -> np.ndarray:
        """`jitter`: scale of the smooth route noise, one number or one per axis (x, y, z)."""
        self.sync()
        T = self.t + tail
        out = []
        for keys in self.keys:
            arm = np.zeros((T, 4))
            for (t0, p0, g0), (t1, p1, g1) in zip(keys[:-1], keys[1:]):
                u = (np.arange(t0, t1) + 1 - t0) / max(1, t1 - t0)
                u = u * u * (3 - 2 * u)                                  # smoothstep: no jerks at waypoints
                arm[t0:t1, :3] = p0 + (p1 - p0) * u[:, None]
                arm[t0:t1, 3] = g1
            arm[keys[-1][0]:, :3] = keys[-1][1]
            arm[keys[-1][0]:, 3] = keys[-1][2]
            # smooth jitter: low-pass filtered noise so the route varies without shaking the grasp
            n = self.rng.normal(0, 1, (T, 3)) * jitter
            for k in range(1, T):
                n[k] = 0.7 * n[k - 1] + 0.3 * n[k]
            arm[:, :3] += n * 3
            out.append(arm)
        return np.concatenate(out, axis=1).astype(np.float32)
