"""The three hand-written MuJoCo tasks, each with a noisy scripted expert (the machinery: sim.py).

Idea: history-critical tasks made of primitive shapes (fast on a software renderer), where the
current frame alone does not tell the robot what to do next - only memory does.

    lh_aloha   two grippers, one cube. Gripper A picks the cube from the left or the right start
               region, carries it to the meeting point at the centre, gripper B comes to meet it and
               leaves, then A must put the cube back where it started. At the meeting point the scene
               looks the same whichever side the cube came from.
    lh_square  one gripper, a square nut (robosuite's: a ring with a handle), two identical square
               pegs at y = +-0.15. The paper's appendix variant: the nut must go onto the peg FARTHEST
               from where it started (it starts on one side of the mid-line, x in [-0.18, -0.04],
               |y| in [0.04, 0.14]). The expert grasps the handle, lifts the nut to a central staging
               pose (fixed point + noise independent of the goal), holds it there 3-13 steps, then
               slides it down the far peg and lets go. At the staging pose the scene looks the same
               whichever peg is the goal: a frame-only policy is at chance there.
    square     one gripper, one peg at a fixed spot, the nut anywhere in a start region (x in
               [-0.18, -0.04], |y| < 0.14, yaw +-15 degrees): pick it, put it on the peg. The
               Markovian control task (no memory needed).
    Both square tasks use robosuite's success rule: nut centre within 3 cm of the (right) peg's axis
    in x and y, low on the peg, the fingers open and the hand at least 3 cm above the nut.

    env = envs.make("lh_aloha");  ok, arrays = envs.run_expert(env, seed=0)   # what data.py does per demo
"""
from __future__ import annotations

import numpy as np

from sim import Env, Plan, hand_extras, hand_xml, register_tasks, scene_xml


SIDE_STEPS = 2  # route(): control steps the hand must be held low away from the goal to count as the side way


def side_or_above(low_steps) -> str:
    """A two-style task's route() from its count of steps with the hand held low away from the goal."""
    return "side" if low_steps >= SIDE_STEPS else "above"


# ----------------------------------------------------------------------------------------------
# lh_aloha
CUBE_HALF = 0.02


class LhAloha(Env):
    """Pick the cube, carry it to the centre, let the other gripper meet it, put it back."""

    name = "lh_aloha"
    hands = ("a", "b")
    max_steps = 160
    START_X = -0.08
    START_Y = 0.16                      # the two start regions: y = +-START_Y (+- START_JITTER)
    START_JITTER = 0.02
    MEET = np.array([0.0, 0.0, 0.12])   # the meeting point (cube centre while held there)
    TOL = 0.03                          # success: cube within 3 cm of its start, on the table, released
    CENTRE_R = 0.05                     # the cube "visited the centre" within 5 cm of MEET (in x, y)
    STYLES = 2                          # the expert's ways to put the cube back (data.py --styles): above, side
    SIDE_IN, SIDE_Z = 0.06, 0.02        # the side way: 6 cm short of the spot, the cube 2 cm above the table
    OUTCOMES = ("success", "never at the centre", "cube still up", "put down on the WRONG side",
                "put back, not let go", "put down off its start", "put down mid-way")  # see outcome

    def xml(self):
        body = (hand_xml("a", (-0.22, 0, 0.15), "0.25 0.45 0.85 1")
                + hand_xml("b", (0.22, 0, 0.15), "0.25 0.7 0.35 1")
                + f"""
    <body name="cube" pos="{self.START_X} {self.START_Y} {CUBE_HALF}">
      <freejoint name="cube_free"/>
      <geom type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="0.05" condim="4"
            friction="1.5 0.02 0.001" rgba="0.85 0.2 0.2 1"/>
    </body>""")
        return scene_xml(body, hand_extras("a") + hand_extras("b"))

    def _home_poses(self):
        return [np.array([-0.22, 0.0, 0.15]), np.array([0.22, 0.0, 0.15])]

    def _reset_objects(self, rng):
        side = rng.choice([-1.0, 1.0])
        j = rng.uniform(-self.START_JITTER, self.START_JITTER, 2)
        self.cube_start = np.array([self.START_X + j[0], side * self.START_Y + j[1], CUBE_HALF])
        self.side = side
        self.set_object_pose("cube", self.cube_start)
        self.visited_centre, self.low_steps = False, 0

    def _track(self):
        c = self.body_pos("cube")
        if np.linalg.norm(c[:2] - self.MEET[:2]) < self.CENTRE_R:
            self.visited_centre = True
        hand = self.tcp(0)  # the hand, not the cube: a dropped cube falls through any height
        far = np.linalg.norm(hand[:2] - self.goal_xy()) > 0.04
        self.low_steps += self.visited_centre and far and hand[2] < CUBE_HALF + self.SIDE_Z + 0.015  # lower than above

    def route(self):
        return side_or_above(self.low_steps) if self.STYLES > 1 else None  # lh_aloha_region tracks no route

    def outcome(self) -> str:
        """How the episode ended, read once at its end (infer.py records it; the report counts them).
        The memory failure is the cube put down on the other side (beyond the centre's 5 cm)."""
        c = self.body_pos("cube")
        if self.success:
            return "success"
        if not self.visited_centre:
            return "never at the centre"
        if not self._on_table():
            return "cube still up"                    # held, or resting on a finger
        y = c[1] * self.side                          # > 0: on the cube's own side
        if y < -self.CENTRE_R:
            return "put down on the WRONG side"
        if self._placed():
            return "put back, not let go"
        return "put down off its start" if y > self.CENTRE_R else "put down mid-way"

    def _on_table(self) -> bool:
        return bool(self.body_pos("cube")[2] < CUBE_HALF + 0.005)

    def _placed(self) -> bool:
        """The cube back within TOL of its start in x and y, resting on the table."""
        return bool(np.linalg.norm(self.body_pos("cube")[:2] - self.cube_start[:2]) < self.TOL and self._on_table())

    def _check_success(self):
        released = self.opening(0) > CUBE_HALF + 0.006 and self.tcp(0)[2] > self.body_pos("cube")[2] + 0.03
        return bool(self.visited_centre and self._placed() and released)

    def goal_xy(self) -> np.ndarray:
        """Where the cube must go back to: its own start."""
        return self.cube_start[:2]

    def expert(self, rng, style=0):
        """style (data.py --styles 2): how the cube goes back down, 0 from above, 1 from the side."""
        home_a, home_b = self._home_poses()
        home_a = home_a + rng.uniform(-0.01, 0.01, 3)
        cx, cy = self.cube_start[:2] + rng.uniform(-0.004, 0.004, 2)    # grasp point, few mm off
        meet = self.MEET + rng.uniform(-0.012, 0.012, 3)                # independent of the side
        back = self.goal_xy() + rng.uniform(-0.006, 0.006, 2)
        hover = 0.09 + rng.uniform(-0.015, 0.015)
        p = Plan([home_a, home_b], [1.0, 1.0], rng)
        p.wait(2)
        p.move(0, [cx, cy, hover], 9).move(0, [cx, cy, CUBE_HALF], 5).sync()
        p.move(0, [cx, cy, CUBE_HALF], 3, grip=0.0)                      # close on the cube
        p.move(0, [cx, cy, meet[2]], 5)
        p.move(0, meet, 9 + int(rng.integers(0, 3)))                     # carry to the meeting point
        p.sync().wait(int(rng.integers(0, 3)))
        b_meet = meet + np.array([0.075, 0.0, 0.0]) + rng.uniform(-0.008, 0.008, 3)
        p.move(1, b_meet, 6).sync().wait(2 + int(rng.integers(0, 3)))    # B meets the cube ...
        p.move(1, home_b + rng.uniform(-0.01, 0.01, 3), 6).sync()        # ... and leaves
        if style == 0:                                                   # from above: over the spot, down
            p.move(0, [back[0], back[1], meet[2]], 9 + int(rng.integers(0, 3)))
        else:                                                            # from the side: low, then outwards
            inside = back[1] - np.sign(back[1]) * self.SIDE_IN                # nearer the centre in y
            p.move(0, [back[0], inside, CUBE_HALF + self.SIDE_Z], 9 + int(rng.integers(0, 3)))
            p.move(0, [back[0], back[1], CUBE_HALF + self.SIDE_Z], 5)
        p.move(0, [back[0], back[1], CUBE_HALF + 0.003], 5).sync()
        p.move(0, [back[0], back[1], CUBE_HALF + 0.003], 3, grip=1.0)    # release
        p.move(0, [back[0], back[1], 0.11], 5)
        return p.actions()


class LhAlohaRegion(LhAloha):
    """lh_aloha as the paper's public code defines it: the cube starts anywhere in one 20 x 20 cm region and
    must go back to whichever of two targets, at the region's two ends, is nearer its start.

    The two modes meet at the region's mid-line (y = 0), right under the meeting point: a start 5 mm to
    either side of it sends the cube to targets 20 cm apart, so the past must be remembered precisely,
    not only which side. Success is the code's rule too: the cube on the table within 5 cm of its
    target, after it was held up more than 15 cm from it (no release asked for).
        region x in [-0.20, 0.00], y in [-0.10, 0.10]       targets (-0.10, -0.10) and (-0.10, +0.10)
    """

    name = "lh_aloha_region"
    STYLES = 1                          # the main table's task only: no several-mode demos
    REGION_LO, REGION_HI = np.array([-0.20, -0.10]), np.array([0.0, 0.10])
    TARGETS = np.array([[-0.10, -0.10], [-0.10, 0.10]])
    TOL = 0.05                          # success: within 5 cm of the target
    CARRIED = 0.15                      # ... after the cube was held up more than 15 cm from it
    OUTCOMES = ("success", "never carried away", "cube still up", "put down at the WRONG target",
                "put down off its target")

    def _reset_objects(self, rng):
        xy = rng.uniform(self.REGION_LO, self.REGION_HI)
        self.cube_start = np.array([xy[0], xy[1], CUBE_HALF])
        d = np.linalg.norm(self.TARGETS - xy, axis=1)
        self.target = np.r_[self.TARGETS[int(np.argmin(d))], CUBE_HALF]   # the nearer one (ties: the first)
        self.side = 1.0 if self.target[1] > 0 else -1.0
        self.set_object_pose("cube", self.cube_start)
        self.carried = False

    def _track(self):
        c = self.body_pos("cube")
        if c[2] > CUBE_HALF + 0.01 and np.linalg.norm(c - self.target) > self.CARRIED:
            self.carried = True

    def _check_success(self):
        c = self.body_pos("cube")
        return bool(self.carried and self._on_table() and np.linalg.norm(c - self.target) < self.TOL)

    def outcome(self) -> str:
        """The memory failure: the cube put down nearer the other target than its own."""
        if self.success:
            return "success"
        if not self.carried:
            return "never carried away"
        if not self._on_table():
            return "cube still up"
        c = self.body_pos("cube")[:2]
        other = self.TARGETS[int(self.target[1] < 0)]
        if np.linalg.norm(c - other) < np.linalg.norm(c - self.target[:2]):
            return "put down at the WRONG target"
        return "put down off its target"

    def goal_xy(self) -> np.ndarray:
        return self.target[:2]


# ----------------------------------------------------------------------------------------------
# square and lh_square: a square nut (robosuite's geometry) onto a square peg
NUT_HOLE = 0.0455 / 2             # half-sizes (m): the ring's hole, outside, thickness
NUT_OUT = 0.0875 / 2
NUT_THICK = 0.02 / 2
NUT_WALL = (NUT_OUT - NUT_HOLE) / 2
HANDLE_LEN = 0.05 / 2             # the handle sticks out of the ring along the nut's +x axis
GRASP_D = 0.07                    # grasp point on the handle: this far from the nut's centre
PEG_HALF = 0.032 / 2
PEG_H = 0.10
GRASP_Z = 0.019                   # TCP height when grasping the handle (pads stay 9 mm above the table)
CARRY_Z = 0.17                    # TCP height while carrying: the nut clears the peg tops


def nut_xml(pos, rgba: str) -> str:
    """robosuite's square nut from primitives: a ring of 4 boxes plus a handle box along +x.
    Light (36 g) with a third of the mass in the handle, where it is grasped. The handle has a high
    torsional friction (only the finger pads' contacts, condim 4, use it): the nut hangs 7 cm beside
    the fingers, and with the default friction it slowly pitches down in the grasp.
    """
    w, h, t, o = NUT_WALL, NUT_HOLE, NUT_THICK, NUT_OUT
    ring = f'type="box" mass="0.006" friction="0.6 0.005 0.0001" rgba="{rgba}"'
    handle = f'type="box" mass="0.012" friction="0.6 0.05 0.0001" rgba="{rgba}"'
    x, y, z = pos
    return f"""
    <body name="nut" pos="{x} {y} {z}">
      <freejoint name="nut_free"/>
      <geom {ring} size="{o} {w} {t}" pos="0 {h + w} 0"/>
      <geom {ring} size="{o} {w} {t}" pos="0 {-(h + w)} 0"/>
      <geom {ring} size="{w} {h} {t}" pos="{h + w} 0 0"/>
      <geom {ring} size="{w} {h} {t}" pos="{-(h + w)} 0 0"/>
      <geom name="handle" {handle} size="{HANDLE_LEN} {w} {t}" pos="{o + HANDLE_LEN} 0 0"/>
    </body>"""


def peg_xml(name: str, x: float, y: float, rgba: str) -> str:
    return (f'<geom name="{name}" type="box" size="{PEG_HALF} {PEG_HALF} {PEG_H / 2}" '
            f'pos="{x} {y} {PEG_H / 2}" friction="0.3 0.005 0.0001" rgba="{rgba}"/>')


NUT_RGBA = "0.95 0.6 0.1 1"        # orange: stands out from the grey table and the blue gripper
PEG_RGBA = "0.35 0.2 0.5 1"        # purple; both lh_square pegs alike, so the goal is not visible


class Square(Env):
    """One peg at a fixed spot; pick the nut by its handle and drop it over the peg (Markovian)."""

    name = "square"
    hands = ("a",)
    max_steps = 120                               # the expert needs 50-65 steps
    PEGS = np.array([[0.12, 0.0]])                # peg axes (x, y)
    START_LO = np.array([-0.18, -0.14])           # nut start region (centre x, y), uniform
    START_HI = np.array([-0.04, 0.14])
    YAW = np.deg2rad(15)                          # nut yaw at the start: uniform in +-YAW
    HOME = np.array([0.05, 0.0, 0.18])
    TOL = 0.03                                    # robosuite: within 3 cm of the peg axis in x, y ...
    LOW = NUT_THICK + 0.03                        # ... and low: centre below 4 cm (resting: 1 cm)
    OUTCOMES = ("success", "at the WRONG peg", "on the goal peg, not let go", "jammed high on the goal peg",
                "nut still up", "dropped on the table", "never lifted")  # see outcome
    JITTER = np.array([0.0006, 0.0006, 0.0004])   # smooth route noise, small: 6.75 mm hole slack, 2 cm handle
    SIDE_IN = 0.06                                # _place's style 1: 6 cm short of the peg in x, just above its top

    def xml(self):
        # slow fingers (damping 8: ~50 ms to close): with fast ones a pad can ride over the 2 cm handle
        body = (hand_xml("a", self.HOME, "0.25 0.45 0.85 1", finger_damping=8.0)
                + nut_xml((-0.1, 0, NUT_THICK), NUT_RGBA)
                + "".join(peg_xml(f"peg{i}", x, y, PEG_RGBA) for i, (x, y) in enumerate(self.PEGS)))
        return scene_xml(body, hand_extras("a"))

    def _home_poses(self):
        return [self.HOME.copy()]

    def _sample_start(self, rng):
        return rng.uniform(self.START_LO, self.START_HI)

    def _reset_objects(self, rng):
        self.nut_start = np.r_[self._sample_start(rng), NUT_THICK]
        self.nut_yaw = rng.uniform(-self.YAW, self.YAW)
        self.set_object_pose("nut", self.nut_start, yaw=self.nut_yaw)
        self.goal = 0                                 # index of the peg the nut must go onto
        self.lifted = False                           # has the nut left the table yet (outcome)

    def over_peg(self, i) -> bool:
        """The nut centre within TOL of peg i's axis in x and y, at any height."""
        return bool(np.all(np.abs(self.body_pos("nut")[:2] - self.PEGS[i]) < self.TOL))

    def on_peg(self, i) -> bool:
        """robosuite's rule: over peg i, and low on it."""
        return self.over_peg(i) and bool(self.body_pos("nut")[2] < self.LOW)

    def _check_success(self):
        c = self.body_pos("nut")
        released = self.opening(0) > NUT_WALL + 0.006 and self.tcp(0)[2] > c[2] + 0.03
        return self.on_peg(self.goal) and released

    def _track(self):
        self.lifted = self.lifted or self.body_pos("nut")[2] > NUT_THICK + 0.02

    def outcome(self) -> str:
        """How the episode ended, read once at its end (infer.py records it; the report counts them).
        lh_square's memory failure is the nut at the WRONG peg; "jammed" is a nut caught high on the
        goal peg (the hole leaves 6.75 mm per side), a manipulation failure."""
        if self.success:
            return "success"
        for i in range(len(self.PEGS)):
            if self.over_peg(i):
                if i != self.goal:
                    return "at the WRONG peg"
                return "on the goal peg, not let go" if self.on_peg(i) else "jammed high on the goal peg"
        if self.body_pos("nut")[2] > NUT_THICK + 0.01:
            return "nut still up"                     # held, or caught on a peg's edge
        return "dropped on the table" if self.lifted else "never lifted"

    # -- the expert
    def _pick(self, p, rng) -> float:
        """Hover over the handle, go down, close, lift to the carrying height. Returns the planned
        grasp point's distance from the nut's centre along the handle (the expert knows its plan)."""
        along = GRASP_D + rng.uniform(-0.003, 0.003)
        across = rng.uniform(-0.003, 0.003)               # the closing fingers centre the handle anyway
        c, s = np.cos(self.nut_yaw), np.sin(self.nut_yaw)
        g = self.nut_start[:2] + along * np.array([c, s]) + across * np.array([-s, c])
        hover = 0.08 + rng.uniform(-0.015, 0.015)
        p.move(0, [g[0], g[1], hover], 10).move(0, [g[0], g[1], GRASP_Z], 6)
        p.move(0, [g[0], g[1], GRASP_Z], 3, grip=0.0)                      # close on the handle
        p.move(0, [g[0], g[1], CARRY_Z], 6)
        return along

    def _place(self, p, rng, peg, along, style=0):
        """Carry the nut over `peg`, slide it down, release, go up. Closing turns the handle parallel
        to the fingers (nut yaw ~ 0), so the nut's centre hangs `along` metres from the TCP in -x. The
        hole leaves 6.75 mm per side around the peg. style 1 comes in from the side, just above the peg top."""
        x, y = self.PEGS[peg] + np.array([along, 0.0]) + rng.uniform(-0.0015, 0.0015, 2)
        if style == 0:                                                     # from above: over the peg, down
            p.move(0, [x, y, CARRY_Z], 13 + int(rng.integers(0, 3)))
            p.move(0, [x, y, GRASP_Z + PEG_H + 0.01], 4)                   # nut just above the peg top
        else:                                                              # from the side: low, then over
            p.move(0, [x - self.SIDE_IN, y, GRASP_Z + PEG_H + 0.01], 13 + int(rng.integers(0, 3)))
            p.move(0, [x, y, GRASP_Z + PEG_H + 0.01], 5)
        p.move(0, [x, y, GRASP_Z + 0.01], 8)                               # slide down the peg
        p.move(0, [x, y, GRASP_Z + 0.01], 3, grip=1.0)                     # release
        p.move(0, [x, y, 0.10], 5)

    def expert(self, rng, style=0):
        p = Plan([self.HOME + rng.uniform(-0.01, 0.01, 3)], [1.0], rng)
        p.wait(2)
        along = self._pick(p, rng)
        self._place(p, rng, self.goal, along, style)
        return p.actions(jitter=self.JITTER)


class LhSquare(Square):
    """Two identical pegs; the nut must go onto the one FARTHEST from where it started. The expert
    lingers at a central staging pose on the way, where the scene looks the same for either goal."""

    name = "lh_square"
    max_steps = 160                               # the expert needs 70-95 steps
    PEGS = np.array([[0.12, -0.15], [0.12, 0.15]])
    START_X = (-0.18, -0.04)                      # nut start: x uniform here, y = side * |y|
    START_ABS_Y = (0.04, 0.14)                    # |y| >= 4 cm: the farthest peg is never in doubt
    STAGE = np.array([0.0, 0.0, 0.0])             # staging nut centre, relative to (0, 0, carry)
    STAGE_NOISE = 0.015                           # +- per axis, drawn independently of the goal
    LINGER = (4, 12)                              # control steps held at the staging pose (+-1)
    STAGE_DROP = 0.03                             # the last leg to the staging pose: straight down
    STYLES = 2                                    # the expert's ways onto the peg (data.py --styles): above, side

    def _sample_start(self, rng):
        side = rng.choice([-1.0, 1.0])
        return np.array([rng.uniform(*self.START_X), side * rng.uniform(*self.START_ABS_Y)])

    def _reset_objects(self, rng):
        super()._reset_objects(rng)
        self.goal = int(np.argmax(np.linalg.norm(self.PEGS - self.nut_start[:2], axis=1)))
        self.came_high, self.low_steps = False, 0

    def _track(self):
        super()._track()
        hand = self.tcp(0)  # the hand, not the nut: a dropped nut falls through any height
        self.came_high |= self.lifted and hand[2] > CARRY_Z - 0.02     # over the peg tops: the lift is done
        over = self.PEGS + np.array([GRASP_D, 0.0])                     # the hand's place with the nut on a peg
        far = np.min(np.linalg.norm(over - hand[:2], axis=1)) > 0.04
        self.low_steps += self.came_high and far and hand[2] < GRASP_Z + PEG_H + 0.02  # lower than from above

    def route(self):
        return side_or_above(self.low_steps)

    def expert(self, rng, style=0):
        """style (data.py --styles 2): how the nut comes onto the peg, 0 from above, 1 from the side."""
        p = Plan([self.HOME + rng.uniform(-0.01, 0.01, 3)], [1.0], rng)
        p.wait(2)
        along = self._pick(p, rng)
        # staging: a fixed point plus goal-independent noise, so that the frames held there do not
        # tell where the nut came from. The nut arrives from above: the sideways move from the start
        # leaves a tiny side-dependent transient (finger opening, ~10 um) that a linear probe on
        # proprio can read at the first held frame; the vertical last leg lets it die out first.
        stage = self.STAGE + rng.uniform(-self.STAGE_NOISE, self.STAGE_NOISE, 3)
        x, y, z = stage[0] + along, stage[1], CARRY_Z + stage[2]
        p.move(0, [x, y, z + self.STAGE_DROP], 10 + int(rng.integers(0, 3)))
        p.move(0, [x, y, z], 4)
        p.wait(int(rng.integers(self.LINGER[0], self.LINGER[1] + 1))).sync()     # hold there
        self._place(p, rng, self.goal, along, style)
        return p.actions(jitter=self.JITTER)


TASKS = {"lh_aloha": LhAloha, "lh_square": LhSquare, "square": Square, "lh_aloha_region": LhAlohaRegion}
register_tasks(TASKS)  # where gymnasium is installed: gymnasium.make("ptp/LhAloha-v0"), ... (sim.register_tasks)


def make(task: str, **options) -> Env:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of: {', '.join(sorted(TASKS))}")
    return TASKS[task](**options)


def run_expert(env: Env, seed: int, record: bool = True, styles: int = 1):
    """Reset with `seed`, play the expert's plan until success or the plan/time runs out -> (success, dict of
    stacked image / proprio / action arrays, one row per control step, and the plan's "style"). styles > 1:
    the expert's style is drawn from its own stream, so the rest of the plan is the one-style expert's."""
    obs, _ = env.reset(seed=seed)
    style = int(np.random.default_rng([seed, 2]).integers(styles)) if styles > 1 else 0
    plan = env.expert(np.random.default_rng([seed, 1]), style)
    images, proprio, actions = [], [], []
    for a in plan[:env.max_steps]:
        if record:
            images.append(obs["image"])
        proprio.append(obs["proprio"])
        actions.append(a)
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    arrays = {"proprio": np.stack(proprio), "action": np.stack(actions), "style": style}
    return env.success, {**arrays, "image": np.stack(images)} if record else arrays
