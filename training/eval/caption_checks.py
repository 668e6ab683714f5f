"""Does a motion do what a caption says?

One shared module: the corpus tests use it to prove every generated caption true, and the
generation and captioning evaluations use it to score models. Two halves:

* a small keyword grammar (`parse_caption`) that turns an English caption into ordered clauses of
  `Claim`s (action, side, count, direction, angle, ...). It covers the corpus's own captions and
  the usual paraphrases of human annotators; a caption with a clause it cannot read is reported
  as not applicable rather than guessed at;
* one measurement per action family on global joint positions (T, J, 3), Y up, in the skeleton's
  unit (`check_caption`). The joints needed (hips, knees, feet, shoulders, elbows, wrists, neck,
  head) are found from the skeleton's structure, so t2m and kit are measured alike.

Every threshold is a fraction of a body proportion measured on the clip itself (stature, leg
length, arm length, shoulder width), so the checks hold for any body size and for metres as well
as millimetres. The constants live in `Thresholds` with the reasoning next to each one.

What each family's check measures (all on the clip or, for a sequence, on its clause's part):

    idle         no joint strays from its median position, no flight
    walk/jog/run pelvis displacement along the initial facing (forward/backward/left/right),
                 or the net turn of the travel heading for circles (sign = clockwise or not);
                 steps = swing phases of either foot (landings); gait from the cadence
                 (Froude-scaled), a run/jog being the faster one
    jump         flight phases (lowest foot joint above the local ground) with the feet together
                 in the air; their count; travel forward or in place
    turn         net change of the facing yaw (hips and shoulders): side from its sign, angle
    wave/raise   which wrist rises above which shoulder and for how long; a wave also swings
                 the wrist side to side about the elbow (reversals), a raise does not
    clap         closings of the wrists separated by re-openings
    punch        wrist reach in front of its shoulder along the facing, per side, counted
    kick         a foot rising and reaching in front of the hips, per side, the other foot down
    squat/sit    pelvis drop below its standing height (sit: near the floor), count of downs,
                 standing up again at the end
    bow          forward pitch of the pelvis-neck line beyond its upright lean, counted
    look_around  yaw of the head/upper trunk relative to the hips, both ways, which side first
    stretch      both arms up over the shoulders, or spread wide

Conventions: +Y up; a body's forward is the horizontal normal of its hip/shoulder line (as in
HumanML3D); its left is up x forward. Turning left is a positive rotation about +Y, which is
counter-clockwise seen from above.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np
from scipy.ndimage import minimum_filter1d

from backend.motion.skeleton import Skeleton, get_skeleton

# --------------------------------------------------------------------------------------------
# Thresholds
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Thresholds:
    """Decision thresholds, each a fraction of a body proportion (or an angle / a duration)."""

    # The body is airborne when its lowest foot joint is this fraction of the leg above the local
    # ground: ~5 cm on an adult leg, above the ~1-2 cm a planted foot rolls.
    lift_fraction_of_leg: float = 0.06
    # A planted foot does not slide: below this horizontal speed (legs per second, ~20 cm/s) a
    # foot joint counts as planted; a step carries the ankle at least this far (~12 cm).
    planted_speed_legs_per_second: float = 0.25
    step_min_fraction_of_leg: float = 0.15
    # Walking cadence stays below ~2.2 steps/s, running and jogging start above ~2.4 (for a
    # 0.82 m leg); cadence scales with sqrt(g / leg) (Froude), so the boundary is 2.3 steps/s there.
    run_cadence_froude: float = 0.665
    # Within this relative band around the boundary (cadence of two steps is measured to half a
    # frame only) a gait counts as either a walk or a run.
    gait_band: float = 0.05
    # A flight phase (a jump) is at least this long airborne.
    min_flight_seconds: float = 0.1
    # A jump is a flight phase with the feet together in the air: their heights differ by less
    # than this fraction of the leg, which separates jumps from the flights of a run (one foot
    # trails high behind, the other reaches for the floor).
    jump_feet_level_fraction_of_leg: float = 0.12
    # Travel of less than this fraction of the leg counts as staying in place (a step is ~0.7 leg).
    in_place_fraction_of_leg: float = 0.35
    # Travel claims need at least this much displacement in the claimed direction (two short
    # side steps cover ~0.3 leg).
    min_travel_fraction_of_leg: float = 0.25
    # The claimed direction must carry this share of the displacement (cos of ~37 degrees).
    direction_share: float = 0.8
    # A circle is a path whose heading turns by at least this much (most of a loop: the heading
    # of a path is only measured once it moves, which loses the ends of a loop).
    min_circle_degrees: float = 200.0
    # Turning: any turn is at least this; a claimed angle is met within the tolerance.
    min_turn_degrees: float = 45.0
    turn_angle_tolerance_degrees: float = 40.0
    # A wrist is raised when it is above its shoulder by this fraction of the arm length.
    raise_margin_fraction_of_arm: float = 0.05
    # ... for at least this long.
    min_raise_seconds: float = 0.3
    # A wave is a side-to-side swing of the forearm while raised: at least this many reversals
    # of the wrist about the elbow, each of this fraction of the forearm length.
    wave_min_reversals: int = 2
    wave_amplitude_fraction_of_forearm: float = 0.25
    # Clap: wrists closer than `close` shoulder widths, re-opened wider than `open` in between.
    clap_close_fraction_of_shoulders: float = 0.6
    clap_open_fraction_of_shoulders: float = 0.9
    # Punch: a wrist reaches this fraction of the arm length in front of its shoulder (a guard
    # holds it ~0.5 arm in front) and is pulled back below `retract` between punches.
    punch_reach_fraction_of_arm: float = 0.75
    punch_retract_fraction_of_arm: float = 0.6
    # Kick: a foot rises this fraction of the leg above the floor, in front of the hips.
    kick_height_fraction_of_leg: float = 0.3
    kick_forward_fraction_of_leg: float = 0.25
    # The other (support) foot stays below this fraction of the leg during a one-sided kick.
    kick_support_fraction_of_leg: float = 0.15
    # Squat: the pelvis drops by this fraction of its standing height.
    squat_drop_fraction: float = 0.2
    # Sitting on the floor: the pelvis comes below this fraction of its standing height.
    sit_height_fraction: float = 0.35
    # Standing up again: the pelvis ends within this fraction of its standing height.
    stand_up_fraction: float = 0.9
    # Bow: the trunk (pelvis to neck) pitches forward by at least this beyond its upright lean,
    # the pelvis staying high (a slight bow is ~20 degrees).
    bow_degrees: float = 15.0
    # Look around: the head/upper trunk yaws relative to the hips by this, both ways.
    look_degrees: float = 15.0
    # Stillness: no joint strays further than this fraction of the leg from its median position.
    # (idle standing shifts weight and sways: ~30 cm at the wrists at most; raising an arm or
    # bowing moves a joint by a metre or more).
    still_fraction_of_leg: float = 0.4


DEFAULT_THRESHOLDS = Thresholds()

# --------------------------------------------------------------------------------------------
# Body roles and proportions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BodyRoles:
    """Joint indices playing each role, found from a skeleton's structure."""

    pelvis: int
    l_hip: int
    r_hip: int
    l_knee: int
    r_knee: int
    l_ankle: int
    r_ankle: int
    l_toe: int
    r_toe: int
    l_shoulder: int
    r_shoulder: int
    l_elbow: int
    r_elbow: int
    l_wrist: int
    r_wrist: int
    neck: int
    head: int

    def side(self, role: str, side: str) -> int:
        return getattr(self, ("l_" if side == "left" else "r_") + role)


def body_roles(skeleton: Skeleton) -> BodyRoles:
    """Role of each joint: hips and shoulders from the facing joints, feet from the skeleton's
    feet, knees/elbows as the children of hips/shoulders, wrists as the ends of the arm chains,
    head as the end of the spine chain (the chain from the root that holds no hip)."""
    children: dict[int, list[int]] = {j: [] for j in range(skeleton.num_joints)}
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            children[p].append(j)

    def only_child(j: int) -> int:
        kids = children[j]
        if len(kids) != 1:
            raise ValueError(f"skeleton {skeleton.name}: joint {j} has {len(kids)} children, expected 1")
        return kids[0]

    def chain_end(j: int) -> int:
        while children[j]:
            j = only_child(j)
        return j

    r_hip, l_hip, r_sh, l_sh = skeleton.face_joints
    root = skeleton.parents.index(-1)
    spine = next(c for c in skeleton.kinematic_chains if c[0] == root and l_hip not in c and r_hip not in c)
    l_el, r_el = only_child(l_sh), only_child(r_sh)
    return BodyRoles(
        pelvis=root,
        l_hip=l_hip,
        r_hip=r_hip,
        l_knee=only_child(l_hip),
        r_knee=only_child(r_hip),
        l_ankle=skeleton.left_foot[0],
        r_ankle=skeleton.right_foot[0],
        l_toe=skeleton.left_foot[1],
        r_toe=skeleton.right_foot[1],
        l_shoulder=l_sh,
        r_shoulder=r_sh,
        l_elbow=l_el,
        r_elbow=r_el,
        l_wrist=chain_end(l_el),
        r_wrist=chain_end(r_el),
        neck=spine[-2],
        head=spine[-1],
    )


def _yaw(vectors: np.ndarray) -> np.ndarray:
    """(..., 3) horizontal directions -> (...) yaw in radians; +Z is 0, turning toward +X positive."""
    return np.arctan2(vectors[..., 0], vectors[..., 2])


class Measurements:
    """Per-frame quantities of one clip (T, J, 3) that the checks share; computed once, lazily."""

    def __init__(self, joints: np.ndarray, skeleton: Skeleton, fps: float, thresholds: Thresholds):
        joints = np.asarray(joints, dtype=np.float64)
        if joints.ndim != 3 or joints.shape[1] != skeleton.num_joints or joints.shape[2] != 3:
            raise ValueError(
                f"joints: expected (T, {skeleton.num_joints}, 3) for skeleton {skeleton.name}, got {joints.shape}"
            )
        if joints.shape[0] < 2:
            raise ValueError(f"joints: need at least 2 frames, got {joints.shape[0]}")
        if not np.isfinite(joints).all():
            raise ValueError("joints: contains NaN or infinity")
        self.joints = joints
        self.skeleton = skeleton
        self.fps = float(fps)
        self.th = thresholds
        self.roles = body_roles(skeleton)

    # --- proportions -------------------------------------------------------------------------
    def _bone(self, a: int, b: int) -> float:
        return float(np.median(np.linalg.norm(self.joints[:, a] - self.joints[:, b], axis=-1)))

    @cached_property
    def leg(self) -> float:
        r = self.roles
        return 0.5 * (
            self._bone(r.l_hip, r.l_knee)
            + self._bone(r.l_knee, r.l_ankle)
            + self._bone(r.r_hip, r.r_knee)
            + self._bone(r.r_knee, r.r_ankle)
        )

    @cached_property
    def forearm(self) -> float:
        r = self.roles
        return 0.5 * (self._bone(r.l_elbow, r.l_wrist) + self._bone(r.r_elbow, r.r_wrist))

    @cached_property
    def arm(self) -> float:
        r = self.roles
        return 0.5 * (self._bone(r.l_shoulder, r.l_elbow) + self._bone(r.r_shoulder, r.r_elbow)) + self.forearm

    @cached_property
    def shoulder_width(self) -> float:
        return self._bone(self.roles.l_shoulder, self.roles.r_shoulder)

    @property
    def num_frames(self) -> int:
        return self.joints.shape[0]

    def seconds_to_frames(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.fps)))

    # --- ground and feet ---------------------------------------------------------------------
    @cached_property
    def foot_joints(self) -> tuple[int, ...]:
        r = self.roles
        return (r.l_ankle, r.l_toe, r.r_ankle, r.r_toe)

    @cached_property
    def floor(self) -> float:
        return float(self.joints[:, self.foot_joints, 1].min())

    @cached_property
    def airborne(self) -> np.ndarray:
        """(T,) whether even the lowest foot joint is above the local ground by the lift margin.
        The ground is the lowest foot joint's rolling minimum over about +-0.75 s, so a floor that
        drifts over a long real clip does not read as flight."""
        lowest = self.joints[:, self.foot_joints, 1].min(axis=1)
        window = 2 * max(1, int(round(0.75 * self.fps))) + 1
        ground = minimum_filter1d(lowest, size=window, mode="nearest")
        return lowest - ground > self.th.lift_fraction_of_leg * self.leg

    @cached_property
    def flight_intervals(self) -> list[tuple[int, int]]:
        """[start, end) frame ranges airborne for at least min_flight_seconds."""
        min_len = max(1, int(np.ceil(self.th.min_flight_seconds * self.fps - 1e-9)))
        return [(a, b) for a, b in _runs(self.airborne) if b - a >= min_len]

    @cached_property
    def standing_pelvis_height(self) -> float:
        """Pelvis height over the floor while standing: the 90th percentile over frames with a foot
        down (standing upright is the highest grounded pose; a crouch or a jump is not standing)."""
        h = self.joints[:, self.roles.pelvis, 1] - self.floor
        grounded = ~self.airborne
        candidates = h[grounded] if grounded.any() else h
        return float(np.percentile(candidates, 90))

    @cached_property
    def pelvis_height(self) -> np.ndarray:
        return self.joints[:, self.roles.pelvis, 1] - self.floor

    # --- facing and travel -------------------------------------------------------------------
    @cached_property
    def forward(self) -> np.ndarray:
        """(T, 3) unit horizontal facing direction (HumanML3D's across-the-hips-and-shoulders rule)."""
        r = self.roles
        across = (self.joints[:, r.r_hip] - self.joints[:, r.l_hip]) + (
            self.joints[:, r.r_shoulder] - self.joints[:, r.l_shoulder]
        )
        fwd = np.cross(np.array([0.0, 1.0, 0.0]), across)
        fwd[:, 1] = 0.0
        return fwd / np.maximum(np.linalg.norm(fwd, axis=-1, keepdims=True), 1e-9)

    @cached_property
    def hip_forward(self) -> np.ndarray:
        r = self.roles
        across = self.joints[:, r.r_hip] - self.joints[:, r.l_hip]
        fwd = np.cross(np.array([0.0, 1.0, 0.0]), across)
        fwd[:, 1] = 0.0
        return fwd / np.maximum(np.linalg.norm(fwd, axis=-1, keepdims=True), 1e-9)

    @cached_property
    def facing_yaw(self) -> np.ndarray:
        """(T,) unwrapped facing yaw, radians; increasing = turning left."""
        return np.unwrap(_yaw(self.forward))

    def _edge_mean(self, values: np.ndarray, at_end: bool) -> np.ndarray:
        n = min(3, len(values))
        return values[-n:].mean(axis=0) if at_end else values[:n].mean(axis=0)

    @cached_property
    def net_turn_degrees(self) -> float:
        yaw = self.facing_yaw
        return float(np.degrees(self._edge_mean(yaw, True) - self._edge_mean(yaw, False)))

    @cached_property
    def initial_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """(forward, left) unit vectors of the body at the start of the clip."""
        f = self._edge_mean(self.forward, False)
        f = f / max(np.linalg.norm(f), 1e-9)
        left = np.cross(np.array([0.0, 1.0, 0.0]), f)
        return f, left

    @cached_property
    def displacement(self) -> tuple[float, float]:
        """Pelvis displacement start -> end along the initial (forward, left) directions."""
        root = self.joints[:, self.roles.pelvis].copy()
        root[:, 1] = 0.0
        d = self._edge_mean(root, True) - self._edge_mean(root, False)
        f, left = self.initial_frame
        return float(d @ f), float(d @ left)

    @cached_property
    def path_length(self) -> float:
        root = self.joints[:, self.roles.pelvis][:, [0, 2]]
        return float(np.linalg.norm(np.diff(root, axis=0), axis=-1).sum())

    @cached_property
    def path_turn_degrees(self) -> float:
        """Net rotation of the travel heading (smoothed over ~0.25 s), degrees; + = leftward (CCW)."""
        root = self.joints[:, self.roles.pelvis][:, [0, 2]]
        lag = max(1, int(round(0.25 * self.fps)))
        if len(root) <= lag + 1:
            return 0.0
        step = root[lag:] - root[:-lag]
        moving = np.linalg.norm(step, axis=-1) > 0.05 * self.leg * lag / self.fps
        if moving.sum() < 2:
            return 0.0
        heading = np.unwrap(np.arctan2(step[moving, 0], step[moving, 1]))
        return float(np.degrees(heading[-1] - heading[0]))

    # --- steps -------------------------------------------------------------------------------
    @cached_property
    def foot_speed(self) -> np.ndarray:
        """(T, 4) horizontal speed of each foot joint, in legs per second: the smaller of the
        backward and forward differences, so that a foot planted for two frames reads as still
        even at KIT's 12.5 fps, where a central difference would smear its landing into it."""
        xz = self.joints[:, self.foot_joints][:, :, [0, 2]]
        step = np.linalg.norm(np.diff(xz, axis=0), axis=-1) * self.fps
        backward = np.concatenate([step[:1], step], axis=0)
        forward = np.concatenate([step, step[-1:]], axis=0)
        return np.minimum(backward, forward) / self.leg

    @cached_property
    def steps(self) -> list[tuple[int, int]]:
        """Swing phases of either foot, sorted by landing: [start, end) frames in which the foot
        (ankle or toe) slides faster than a planted foot can, that carry the ankle at least
        `step_min_fraction_of_leg` over the ground. Each ends in one landing: one step."""
        planted = self.foot_speed < self.th.planted_speed_legs_per_second
        found = []
        for ankle_col, toe_col in ((0, 1), (2, 3)):
            xz = self.joints[:, self.foot_joints[ankle_col]][:, [0, 2]]
            for a, b in _runs(~(planted[:, ankle_col] & planted[:, toe_col])):
                lo, hi = max(a - 1, 0), min(b, self.num_frames - 1)
                if np.linalg.norm(xz[hi] - xz[lo]) >= self.th.step_min_fraction_of_leg * self.leg:
                    found.append((a, b))
        return sorted(found, key=lambda s: s[1])

    @property
    def step_count(self) -> int:
        return len(self.steps)

    @cached_property
    def cadence(self) -> float | None:
        """Steps per second between the first and the last landing (None with fewer than 2)."""
        # Swing midpoints: the average of lift-off and landing halves the frame quantisation.
        mids = [0.5 * (a + b) for a, b in self.steps]
        if len(mids) < 2 or mids[-1] == mids[0]:
            return None
        return (len(mids) - 1) * self.fps / (mids[-1] - mids[0])

    @cached_property
    def swing_ratio(self) -> float | None:
        """Median swing duration over the time between landings (None with fewer than 2 steps)."""
        if self.cadence is None:
            return None
        return float(np.median([b - a for a, b in self.steps])) / self.fps * self.cadence

    def gait_is(self, running: bool) -> bool:
        """Whether the steps can be called a run/jog (running=True) or a walk (False): cadence
        above or below the running cadence, either within the band around it."""
        if self.cadence is None:
            return not running  # fewer than two steps is no run
        score = self.cadence / self.running_cadence
        return score >= 1.0 - self.th.gait_band if running else score < 1.0 + self.th.gait_band

    @cached_property
    def running_cadence(self) -> float:
        """Cadence above which a gait is a run or jog: a fraction of sqrt(g / leg) (Froude scaling)."""
        gravity = 9.81 * self.skeleton.unit_scale
        return self.th.run_cadence_froude * float(np.sqrt(gravity / self.leg))

    # --- arms --------------------------------------------------------------------------------
    def wrist_raise(self, side: str) -> np.ndarray:
        """(T,) wrist height above its shoulder, in arm lengths."""
        r = self.roles
        return (self.joints[:, r.side("wrist", side), 1] - self.joints[:, r.side("shoulder", side), 1]) / self.arm

    def raised_seconds(self, side: str) -> float:
        raised = self.wrist_raise(side) > self.th.raise_margin_fraction_of_arm
        longest = max((b - a for a, b in _runs(raised)), default=0)
        return longest / self.fps

    def wave_reversals(self, side: str) -> int:
        """Reversals of the wrist's sideways swing about the elbow while the wrist is raised."""
        r = self.roles
        raised = self.wrist_raise(side) > self.th.raise_margin_fraction_of_arm
        if not raised.any():
            return 0
        rel = self.joints[:, r.side("wrist", side)] - self.joints[:, r.side("elbow", side)]
        f = self.forward
        left = np.cross(np.array([0.0, 1.0, 0.0]), f)
        lateral = np.einsum("td,td->t", rel, left)
        best = 0
        for a, b in _runs(raised):
            best = max(
                best, _hysteresis_reversals(lateral[a:b], self.th.wave_amplitude_fraction_of_forearm * self.forearm)
            )
        return best

    @cached_property
    def wrist_distance(self) -> np.ndarray:
        r = self.roles
        return np.linalg.norm(self.joints[:, r.l_wrist] - self.joints[:, r.r_wrist], axis=-1)

    @cached_property
    def clap_count(self) -> int:
        """Closings of the hands (wrist distance minima below `close`) separated by re-openings."""
        close = self.th.clap_close_fraction_of_shoulders * self.shoulder_width
        opened = self.th.clap_open_fraction_of_shoulders * self.shoulder_width
        count, is_open = 0, True
        for d in self.wrist_distance:
            if is_open and d < close:
                count += 1
                is_open = False
            elif not is_open and d > opened:
                is_open = True
        return count

    def punch_reach(self, side: str) -> np.ndarray:
        """(T,) wrist distance in front of its shoulder along the facing, in arm lengths."""
        r = self.roles
        rel = self.joints[:, r.side("wrist", side)] - self.joints[:, r.side("shoulder", side)]
        return np.einsum("td,td->t", rel, self.forward) / self.arm

    def punch_count(self, side: str) -> int:
        reach = self.punch_reach(side)
        hi, lo = self.th.punch_reach_fraction_of_arm, self.th.punch_retract_fraction_of_arm
        return _hysteresis_count(reach, hi, lo)

    # --- legs --------------------------------------------------------------------------------
    def foot_height(self, side: str) -> np.ndarray:
        """(T,) highest of the foot's ankle/toe above the floor, in leg lengths."""
        r = self.roles
        idx = [r.side("ankle", side), r.side("toe", side)]
        return (self.joints[:, idx, 1].max(axis=1) - self.floor) / self.leg

    def foot_forward(self, side: str) -> np.ndarray:
        """(T,) foot (toe) distance in front of the pelvis along the hip facing, in leg lengths."""
        r = self.roles
        rel = self.joints[:, r.side("toe", side)] - self.joints[:, r.pelvis]
        return np.einsum("td,td->t", rel, self.hip_forward) / self.leg

    def kick_count(self, side: str) -> int:
        up = (self.foot_height(side) > self.th.kick_height_fraction_of_leg) & (
            self.foot_forward(side) > self.th.kick_forward_fraction_of_leg
        )
        return len(_runs(up))

    # --- trunk -------------------------------------------------------------------------------
    @cached_property
    def trunk_pitch_degrees(self) -> np.ndarray:
        """(T,) forward lean of the pelvis->neck line from vertical, degrees (+ = forward)."""
        r = self.roles
        trunk = self.joints[:, r.neck] - self.joints[:, r.pelvis]
        fwd = np.einsum("td,td->t", trunk, self.hip_forward)
        return np.degrees(np.arctan2(fwd, trunk[:, 1]))

    @cached_property
    def head_yaw_degrees(self) -> np.ndarray:
        """(T,) yaw of the upper body (shoulder line, and the head's offset from the neck where it
        has one) relative to the hips, degrees; + = looking left."""
        r = self.roles
        shoulders = self.joints[:, r.r_shoulder] - self.joints[:, r.l_shoulder]
        upper = np.cross(np.array([0.0, 1.0, 0.0]), shoulders)
        upper[:, 1] = 0.0
        head = self.joints[:, r.head] - self.joints[:, r.neck]
        head[:, 1] = 0.0
        # Where the head joint sits in front of the neck its horizontal offset shows the gaze;
        # a head straight above the neck says nothing and leaves the shoulder line to speak.
        use_head = np.linalg.norm(head, axis=-1) > 0.05 * self.forearm
        direction = np.where(use_head[:, None], head, upper)
        rel = _yaw(direction) - _yaw(self.hip_forward)
        return np.degrees(np.angle(np.exp(1j * rel)))

    @cached_property
    def max_joint_excursion(self) -> float:
        """Largest distance of any joint from its median position, in leg lengths."""
        median = np.median(self.joints, axis=0)
        return float(np.linalg.norm(self.joints - median, axis=-1).max() / self.leg)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) ranges where a boolean mask is true."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _hysteresis_count(signal: np.ndarray, high: float, low: float) -> int:
    """Times the signal rises above `high` after having been below `low` (starting low)."""
    count, armed = 0, True
    for v in signal:
        if armed and v > high:
            count += 1
            armed = False
        elif not armed and v < low:
            armed = True
    return count


def _hysteresis_reversals(signal: np.ndarray, amplitude: float) -> int:
    """Direction reversals of a signal, counting only swings of at least `amplitude`."""
    if len(signal) < 3 or amplitude <= 0:
        return 0
    reversals, direction = 0, 0  # direction: +1 rising, -1 falling, 0 not yet known
    hi = lo = float(signal[0])
    for v in signal[1:]:
        hi, lo = max(hi, v), min(lo, v)
        if direction >= 0 and v < hi - amplitude:
            reversals += direction > 0
            direction, lo = -1, v
        elif direction <= 0 and v > lo + amplitude:
            reversals += direction < 0
            direction, hi = 1, v
    return reversals


# --------------------------------------------------------------------------------------------
# Parsing captions into claims
# --------------------------------------------------------------------------------------------

ACTIONS = (
    "idle",
    "walk",
    "jog",
    "run",
    "jump",
    "turn",
    "wave",
    "raise",
    "clap",
    "punch",
    "kick",
    "squat",
    "sit",
    "bow",
    "look_around",
    "stretch",
)
TRAVEL_ACTIONS = ("walk", "jog", "run")


@dataclass
class Claim:
    """What one clause of a caption says the body does."""

    action: str
    text: str
    side: str | None = None  # "left" | "right" | "both"
    count: int | None = None
    direction: str | None = None  # forward | backward | left | right | sideways | circle | in_place
    rotation: str | None = None  # "clockwise" | "counterclockwise" (circles)
    angle: float | None = None  # turn angle in degrees
    stands_up: bool = False  # squat / sit: "... and stands up (again)"

    def as_dict(self) -> dict:
        return {k: v for k, v in asdict(self).items() if v not in (None, False)}


NUMBER_WORDS = {
    "one": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
    "eleven": 11,
    "twelve": 12,
    "single": 1,
}
_NUM = r"(\d+|" + "|".join(NUMBER_WORDS) + r")"

# Action keywords, in the order tried; each match starts a claim. "stand up" is no action of its
# own: it completes a squat or a sit.
_ACTION_PATTERNS: list[tuple[str, str]] = [
    (
        "look_around",
        r"\bturn(?:s|ing|ed)? (?:his|her|their|the) head\b|\blook(?:s|ing|ed)? around\b|\bglanc(?:e|es|ing) around\b|\blook(?:s|ing)? (?:to the )?left and (?:to the )?right\b|\blook(?:s|ing)? (?:to the )?right and (?:to the )?left\b|\bscans? (?:the|his|her|their) surroundings\b",
    ),
    (
        "idle",
        r"\bstand(?:s|ing)? (?:completely |perfectly |very )?(?:still|idle|in place|quietly|motionless|around|there|and waits)\b|\b(?:remain(?:s|ing)?|stay(?:s|ing)?|keep(?:s|ing)?) (?:standing|still|motionless)\b|\bidl(?:e|es|ing)\b|\bdoes(?:n't| not) move\b|\bwait(?:s|ing)?\b",
    ),
    ("jog", r"\bjog(?:s|ging|ged)?\b"),
    ("run", r"\b(?:run|runs|running|ran|sprint|sprints|sprinting)\b"),
    (
        "walk",
        r"\b(?:walk|walks|walking|walked|stroll|strolls|strolling|strides?|pac(?:e|es|ing)|steps?|stepping|stepped|side-?step(?:s|ping|ped)?|back(?:s|ing)? up|moves? (?:forward|backward|backwards|sideways))\b",
    ),
    ("jump", r"\b(?:jump|jumps|jumping|jumped|hop|hops|hopping|hopped|leap|leaps|leaping|leapt)\b"),
    ("turn", r"\b(?:turn|turns|turning|turned|rotat(?:e|es|ing)|pivot(?:s|ing)?|spins?|spinning)\b"),
    ("wave", r"\b(?:wave|waves|waving|waved)\b"),
    (
        "raise",
        r"\b(?:rais(?:e|es|ing|ed)|lift(?:s|ing|ed)?|put(?:s|ting)? (?:\w+ ){0,2}up|hold(?:s|ing)? (?:\w+ ){0,3}up|reach(?:es|ing)? up)\b",
    ),
    ("clap", r"\bclap(?:s|ping|ped)?\b|\bapplau(?:d|ds|ding)\b"),
    ("punch", r"\b(?:punch|punches|punching|punched|jab|jabs|jabbing)\b"),
    ("kick", r"\bkick(?:s|ing|ed)?\b"),
    (
        "squat",
        r"\b(?:squat|squats|squatting|squatted|crouch|crouches|crouching|crouched|bends? (?:his|her|their|the)? ?knees)\b",
    ),
    ("sit", r"\b(?:sit|sits|sitting|sat)\b"),
    ("bow", r"\bbow(?:s|ing|ed)?\b"),
    ("stretch", r"\bstretch(?:es|ing|ed)?\b"),
]
_STAND_UP = r"\b(?:stand(?:s|ing)? (?:back )?up|gets? (?:back )?up|getting (?:back )?up|rises?(?: up| again| back up)?|comes? back up|returns? to (?:a )?standing)\b"

_LOOK_SEQUENCE = (
    r"\b(?:look(?:s|ing|ed)?|glanc(?:e|es|ing|ed)|turn(?:s|ing|ed)? (?:his|her|their|the) head)"
    r"(?: over)?(?: to(?: the| his| her| their)?)? (left|right)(?: side)?,?(?: and)?(?: then)?"
    r"(?: to(?: the| his| her| their)?)? (?:left|right)\b(?: side)?"
)
# Sequencing connectives that split a caption into clauses (in order).
_SPLIT = re.compile(
    r"\s*(?:,\s*)?(?:\band then\b|\bthen\b|\bafter that\b|\bafterwards\b|\bafterward\b|\bfollowed by\b|\bbefore\b|\bnext\b|\bfinally\b|;|,\s*and\b|,)\s*"
)


def _words(text: str) -> str:
    text = text.lower().replace("’", "'")
    text = re.sub(r"[^a-z0-9',;\- ]+", " ", text)
    return re.sub(r"\s+", " ", text).strip()


def _number(token: str) -> int:
    return int(token) if token.isdigit() else NUMBER_WORDS[token]


def _count(span: str, nouns: str) -> int | None:
    """A count stated in `span`: "three times", "3 jumps", "twice", "a single jump".
    `nouns` is "plural|singular" pairs joined by "|", e.g. "jumps|jump|hops|hop"."""
    m = re.search(rf"\b{_NUM} (?:more )?(?:times|{nouns})\b", span)
    if m:
        return _number(m.group(1))
    m = re.search(r"\b(once|twice|thrice)\b", span)
    if m:
        return {"once": 1, "twice": 2, "thrice": 3}[m.group(1)]
    if nouns and re.search(rf"\b(?:a|one) (?:single )?(?:{nouns})\b", span):
        return 1
    return None


def _side(span: str) -> str | None:
    if re.search(r"\b(?:both|two|each)\b (?:\w+ )?(?:hands|arms|legs|feet)\b|\bboth\b", span):
        return "both"
    has_left = re.search(r"\bleft\b", span) is not None
    has_right = re.search(r"\bright\b", span) is not None
    if has_left and has_right:
        return "both"
    if has_left:
        return "left"
    if has_right:
        return "right"
    if re.search(r"\b(?:hands|arms)\b", span):
        return "both"
    return None


def _travel_direction(span: str) -> tuple[str | None, str | None]:
    rotation = None
    if re.search(r"\bcounter-? ?clockwise\b|\banti-? ?clockwise\b", span):
        rotation = "counterclockwise"
    elif re.search(r"\bclockwise\b", span):
        rotation = "clockwise"
    if rotation or re.search(r"\bcircles?\b|\bcircular\b|\bloop\b|\bround and round\b", span):
        return "circle", rotation
    if re.search(r"\bbackwards?\b|\bin reverse\b|\bbacks? up\b|\breverse\b", span):
        return "backward", None
    if re.search(r"\b(?:to (?:the|his|her|their) )?left\b|\bleftwards?\b", span):
        return "left", None
    if re.search(r"\b(?:to (?:the|his|her|their) )?right\b|\brightwards?\b", span):
        return "right", None
    if re.search(r"\bsideways\b|\bsidesteps?\b|\bside-steps?\b|\bto the side\b", span):
        return "sideways", None
    if re.search(r"\bforwards?\b|\bahead\b|\bstraight\b", span):
        return "forward", None
    if re.search(r"\bin place\b|\bon the spot\b|\bin the same (?:place|spot)\b|\bwithout moving\b", span):
        return "in_place", None
    return None, None


def _claim(action: str, span: str) -> Claim:
    c = Claim(action=action, text=span)
    if action in TRAVEL_ACTIONS:
        c.direction, c.rotation = _travel_direction(span)
        c.count = _count(span, "steps|paces|strides")
    elif action == "jump":
        c.count = _count(span, "jumps|jump|hops|hop|leaps|leap")
        if re.search(r"\bforwards?\b|\bahead\b", span):
            c.direction = "forward"
        elif re.search(
            r"\bin place\b|\bon the spot\b|\bup and down\b|\bsame (?:place|spot)\b|\bstraight up\b|\bwithout moving\b",
            span,
        ):
            c.direction = "in_place"
    elif action == "turn":
        c.side = _side(span) if re.search(r"\b(?:left|right)\b", span) else None
        if re.search(r"\b(?:90|ninety)\b|\bquarter\b", span):
            c.angle = 90.0
        elif re.search(
            r"\b180\b|\bone hundred (?:and )?eighty\b|\bhalf\b|\baround\b|\babout\b|\bu-turn\b|\bthe other way\b|\bopposite direction\b",
            span,
        ):
            c.angle = 180.0
        elif re.search(r"\b360\b|\bfull (?:turn|circle)\b", span):
            c.angle = 360.0
    elif action in ("wave", "raise", "punch", "kick"):
        c.side = _side(span)
        if action in ("punch", "kick"):
            c.count = _count(span, "punches|punch|jabs|jab|kicks|kick")
    elif action == "clap":
        c.count = _count(span, "claps|clap")
    elif action == "squat":
        c.count = _count(span, "squats|squat|crouches|crouch")
    elif action == "bow":
        c.count = _count(span, "bows|bow")
    elif action == "look_around":
        m = re.search(r"\bfirst-(left|right)\b", span)
        c.side = m.group(1) if m else None
    if action in ("squat", "sit"):
        c.stands_up = re.search(_STAND_UP, span) is not None
    return c


def _clause_claims(clause: str) -> list[Claim] | None:
    """Claims of one clause in textual order; None when some part of it is not understood."""
    hits: list[tuple[int, int, str]] = []
    taken = np.zeros(len(clause) + 1, dtype=bool)
    stand_up = [m.start() for m in re.finditer(_STAND_UP, clause)]
    for m in re.finditer(_STAND_UP, clause):
        taken[m.start() : m.end()] = True
    for action, pattern in _ACTION_PATTERNS:
        for m in re.finditer(pattern, clause):
            if not taken[m.start() : m.end()].any():
                hits.append((m.start(), m.end(), action))
                taken[m.start() : m.end()] = True
    if not hits:
        return [] if stand_up else None
    hits.sort()
    # Merge repeated keywords of one travel ("walks four steps forward"): one claim.
    merged: list[tuple[int, int, str]] = []
    for h in hits:
        # "jogs forward for six steps": the step noun belongs to the jog.
        step_noun = h[2] == "walk" and re.fullmatch(r"steps?|paces?|strides?", clause[h[0] : h[1]])
        if merged and (merged[-1][2] == h[2] or (step_noun and merged[-1][2] in TRAVEL_ACTIONS)):
            merged[-1] = (merged[-1][0], h[1], merged[-1][2])
        else:
            merged.append(h)
    starts = []
    for i, (start, _end, _action) in enumerate(merged):
        if i == 0:
            starts.append(0)
        else:  # from the "and" that joins it to the previous action, else right after that action
            previous_end = merged[i - 1][1]
            joins = [m.end() for m in re.finditer(r"\band\b", clause[previous_end:start])]
            starts.append(previous_end + joins[-1] if joins else previous_end)
    ends = starts[1:] + [len(clause)]
    claims = [_claim(action, clause[a:b].strip()) for (_, _, action), a, b in zip(merged, starts, ends)]
    return claims


def parse_caption(caption: str) -> list[Claim] | None:
    """Ordered claims of a caption (the order the actions happen in); None when any clause has
    no action the grammar knows, so that the caption is reported as not applicable."""
    text = _words(caption)
    if not text:
        return None
    # "looks to the left and then to the right" is one action whose parts must not be split.
    text = re.sub(_LOOK_SEQUENCE, lambda m: f"looks around first-{m.group(1)}", text)
    # "after X, Y" and "Y after X" both mean X happens first.
    parts: list[str]
    m = re.match(r"^after (.+?),\s*(.+)$", text)
    if m:
        parts = [m.group(1), m.group(2)]
    else:
        m = re.match(r"^(.+?)\s+after\s+(?!that\b)(.+)$", text)
        parts = [m.group(2), m.group(1)] if m else [text]
    clauses: list[str] = []
    for part in parts:
        for piece in _SPLIT.split(part):
            # "X and Y" with an action on each side is a sequence too.
            for sub in re.split(
                r"\s+and\s+(?=(?:then\s+)?(?:(?!and\b)\w+\s+){0,4}?(?:"
                + "|".join(p for _, p in _ACTION_PATTERNS)
                + "))",
                piece,
            ):
                if sub.strip():
                    clauses.append(sub.strip())
    # A piece with no action of its own ("..., counterclockwise") modifies the clause before it.
    merged_clauses: list[str] = []
    for clause in clauses:
        if merged_clauses and _clause_claims(clause) is None:
            merged_clauses[-1] += " " + clause
        else:
            merged_clauses.append(clause)
    claims: list[Claim] = []
    for clause in merged_clauses:
        found = _clause_claims(clause)
        if found is None:
            return None
        if not found:  # a bare "stands up": it completes the squat or sit before it
            if claims and claims[-1].action in ("squat", "sit"):
                claims[-1].stands_up = True
                continue
            return None
        claims.extend(found)
    return claims or None


# --------------------------------------------------------------------------------------------
# Checks, one per action family
# --------------------------------------------------------------------------------------------


def _verdict(ok: bool, **details) -> tuple[bool, dict]:
    return bool(ok), {k: (round(v, 4) if isinstance(v, float) else v) for k, v in details.items()}


def _check_travel(m: Measurements, c: Claim) -> tuple[bool, dict]:
    th = m.th
    fwd, left = m.displacement
    dist = float(np.hypot(fwd, left))
    details = dict(forward=fwd, left=left, distance=dist, leg=m.leg, steps=m.step_count)
    ok = True
    if c.direction == "circle":
        turn = m.path_turn_degrees
        details["path_turn_degrees"] = turn
        ok = abs(turn) >= th.min_circle_degrees
        if c.rotation == "counterclockwise":
            ok = ok and turn > 0
        elif c.rotation == "clockwise":
            ok = ok and turn < 0
    else:
        need = th.min_travel_fraction_of_leg * m.leg
        share = th.direction_share
        if c.direction == "forward":
            ok = fwd >= need and fwd >= share * dist
        elif c.direction == "backward":
            ok = -fwd >= need and -fwd >= share * dist
        elif c.direction == "left":
            ok = left >= need and left >= share * dist
        elif c.direction == "right":
            ok = -left >= need and -left >= share * dist
        elif c.direction == "sideways":
            ok = abs(left) >= need and abs(left) >= share * dist
        elif c.direction == "in_place":
            ok = dist < th.in_place_fraction_of_leg * m.leg
        else:  # no direction named: it must at least go somewhere
            ok = m.path_length >= need
    # Gait: running (and jogging) has a faster cadence and longer swings than walking.
    details.update(cadence=m.cadence, swing_ratio=m.swing_ratio)
    ok = ok and m.gait_is(running=c.action in ("run", "jog"))
    if c.count is not None:
        ok = ok and m.step_count == c.count
    return _verdict(ok, **details)


def _check_jump(m: Measurements, c: Claim) -> tuple[bool, dict]:
    th = m.th
    lifted = m.joints[:, m.foot_joints, 1] - m.joints[:, m.foot_joints, 1].min(axis=0)
    left_h, right_h = lifted[:, :2].max(axis=1), lifted[:, 2:].max(axis=1)
    level = th.jump_feet_level_fraction_of_leg * m.leg
    jumps = [(a, b) for a, b in m.flight_intervals if np.median(np.abs(left_h[a:b] - right_h[a:b])) < level]
    fwd, left = m.displacement
    dist = float(np.hypot(fwd, left))
    ok = len(jumps) >= 1 and len(jumps) >= len(m.flight_intervals) - 1
    if c.count is not None:
        ok = ok and len(jumps) == c.count
    if c.direction == "forward":
        ok = ok and fwd >= th.min_travel_fraction_of_leg * m.leg and fwd >= th.direction_share * dist
    elif c.direction == "in_place":
        ok = ok and dist < th.in_place_fraction_of_leg * m.leg
    return _verdict(ok, jumps=len(jumps), flights=len(m.flight_intervals), forward=fwd, left=left)


def _check_turn(m: Measurements, c: Claim) -> tuple[bool, dict]:
    th = m.th
    turn = m.net_turn_degrees
    fwd, left = m.displacement
    ok = abs(turn) >= th.min_turn_degrees
    if c.side == "left":
        ok = ok and turn > 0
    elif c.side == "right":
        ok = ok and turn < 0
    if c.angle is not None:
        ok = ok and abs(abs(turn) - c.angle) <= th.turn_angle_tolerance_degrees
    return _verdict(ok, turn_degrees=turn)


def _arm_sides(side: str | None) -> tuple[str, ...]:
    return ("left", "right") if side in (None, "both") else (side,)


def _check_arm_raise(m: Measurements, c: Claim, waving: bool) -> tuple[bool, dict]:
    th = m.th
    raised = {s: m.raised_seconds(s) >= th.min_raise_seconds for s in ("left", "right")}
    reversals = {s: m.wave_reversals(s) for s in ("left", "right")}
    waves = {s: raised[s] and reversals[s] >= th.wave_min_reversals for s in ("left", "right")}
    active = waves if waving else raised
    if c.side == "both":
        ok = active["left"] and active["right"]
    elif c.side in ("left", "right"):
        other = "right" if c.side == "left" else "left"
        # The other arm must not do the same thing (a one-handed claim of a two-handed motion).
        ok = active[c.side] and not active[other]
    else:
        ok = active["left"] or active["right"]
    if not waving:
        # A raise is not a wave: the raised arm holds still rather than swinging.
        ok = ok and not any(waves[s] for s in _arm_sides(c.side))
    return _verdict(ok, raised_seconds={s: round(m.raised_seconds(s), 3) for s in raised}, wave_reversals=reversals)


def _check_clap(m: Measurements, c: Claim) -> tuple[bool, dict]:
    n = m.clap_count
    ok = n >= 1 if c.count is None else n == c.count
    return _verdict(ok, claps=n)


def _check_punch(m: Measurements, c: Claim) -> tuple[bool, dict]:
    counts = {s: m.punch_count(s) for s in ("left", "right")}
    if c.side == "both":
        ok = counts["left"] >= 1 and counts["right"] >= 1
    elif c.side in ("left", "right"):
        ok = counts[c.side] >= 1 and counts["right" if c.side == "left" else "left"] == 0
    else:
        ok = counts["left"] + counts["right"] >= 1
    if c.count is not None:
        ok = ok and sum(counts[s] for s in _arm_sides(c.side)) == c.count
    return _verdict(ok, punches=counts, reach={s: float(m.punch_reach(s).max()) for s in counts})


def _check_kick(m: Measurements, c: Claim) -> tuple[bool, dict]:
    th = m.th
    counts = {s: m.kick_count(s) for s in ("left", "right")}
    heights = {s: float(m.foot_height(s).max()) for s in ("left", "right")}
    if c.side in ("left", "right"):
        other = "right" if c.side == "left" else "left"
        ok = counts[c.side] >= 1 and counts[other] == 0
        # The support foot stays down while the kicking foot is up.
        up = m.foot_height(c.side) > th.kick_height_fraction_of_leg
        ok = ok and bool((m.foot_height(other)[up] < th.kick_support_fraction_of_leg).all())
    elif c.side == "both":
        ok = counts["left"] >= 1 and counts["right"] >= 1
    else:
        ok = counts["left"] + counts["right"] >= 1
    if c.count is not None:
        ok = ok and sum(counts[s] for s in _arm_sides(c.side)) == c.count
    return _verdict(ok, kicks=counts, foot_height_legs=heights)


def _check_lower(m: Measurements, c: Claim, sitting: bool) -> tuple[bool, dict]:
    th = m.th
    standing = m.standing_pelvis_height
    lowest = float(m.pelvis_height.min())
    end = float(m.pelvis_height[-min(3, m.num_frames) :].mean())
    sat = lowest < th.sit_height_fraction * standing
    squatted = lowest < (1.0 - th.squat_drop_fraction) * standing
    ok = sat if sitting else (squatted and not sat)
    if c.stands_up:
        ok = ok and end >= th.stand_up_fraction * standing
    # Each time down: the pelvis passes below the squat line after having stood (near) upright.
    downs = _hysteresis_count(
        -m.pelvis_height / standing, -(1.0 - th.squat_drop_fraction), -(1.0 - 0.5 * th.squat_drop_fraction)
    )
    if c.count is not None:
        ok = ok and downs == c.count
    return _verdict(ok, standing_pelvis=standing, lowest_pelvis=lowest, end_pelvis=end, downs=downs)


def _check_bow(m: Measurements, c: Claim) -> tuple[bool, dict]:
    th = m.th
    # Relative to the clip's own upright posture: the pelvis-neck line of a standing body already
    # leans forward some degrees (the spine's curve).
    lean = m.trunk_pitch_degrees - np.percentile(m.trunk_pitch_degrees, 10)
    pitch = float(lean.max())
    lowest = float(m.pelvis_height.min())
    ok = pitch >= th.bow_degrees and lowest >= (1.0 - th.squat_drop_fraction) * m.standing_pelvis_height
    bows = _hysteresis_count(lean, th.bow_degrees, 0.5 * th.bow_degrees)
    if c.count is not None:
        ok = ok and bows == c.count
    return _verdict(ok, trunk_pitch_degrees=pitch, bows=bows)


def _check_look_around(m: Measurements, c: Claim) -> tuple[bool, dict]:
    yaw = m.head_yaw_degrees
    lo, hi = float(yaw.min()), float(yaw.max())
    ok = hi >= m.th.look_degrees and lo <= -m.th.look_degrees
    beyond = np.flatnonzero(np.abs(yaw) >= m.th.look_degrees)
    first = None if not len(beyond) else ("left" if yaw[beyond[0]] > 0 else "right")
    if c.side in ("left", "right"):
        ok = ok and first == c.side
    return _verdict(ok, head_yaw_min=lo, head_yaw_max=hi, first=first)


def _check_stretch(m: Measurements, c: Claim) -> tuple[bool, dict]:
    # Stretching reaches the arms out: up overhead, or wide to the sides.
    th = m.th
    up = min(m.raised_seconds("left"), m.raised_seconds("right"))
    span = float(m.wrist_distance.max()) / (m.shoulder_width + 2 * m.arm)
    ok = up >= th.min_raise_seconds or span >= 0.85
    return _verdict(ok, both_raised_seconds=up, arm_span_share=span)


def _check_idle(m: Measurements, c: Claim) -> tuple[bool, dict]:
    th = m.th
    excursion = m.max_joint_excursion
    ok = excursion <= th.still_fraction_of_leg and not m.flight_intervals
    return _verdict(ok, max_joint_excursion_legs=excursion)


_CHECKS = {
    "walk": _check_travel,
    "jog": _check_travel,
    "run": _check_travel,
    "jump": _check_jump,
    "turn": _check_turn,
    "wave": lambda m, c: _check_arm_raise(m, c, waving=True),
    "raise": lambda m, c: _check_arm_raise(m, c, waving=False),
    "clap": _check_clap,
    "punch": _check_punch,
    "kick": _check_kick,
    "squat": lambda m, c: _check_lower(m, c, sitting=False),
    "sit": lambda m, c: _check_lower(m, c, sitting=True),
    "bow": _check_bow,
    "look_around": _check_look_around,
    "stretch": _check_stretch,
    "idle": _check_idle,
}


@dataclass
class CaptionCheck:
    """Outcome of checking one caption against one motion."""

    applies: bool  # the grammar understood every clause
    passed: bool  # every claim measured true (False when not applicable)
    claims: list[Claim] = field(default_factory=list)
    details: dict = field(default_factory=dict)


def check_claim(
    joints: np.ndarray,
    claim: Claim,
    skeleton: str | Skeleton = "t2m",
    fps: float | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> tuple[bool, dict]:
    """Measure one claim on joints (T, J, 3): (passed, measured values)."""
    skel = get_skeleton(skeleton)
    m = Measurements(joints, skel, fps or skel.fps, thresholds)
    return _CHECKS[claim.action](m, claim)


def check_caption(
    joints: np.ndarray,
    caption: str,
    skeleton: str | Skeleton = "t2m",
    fps: float | None = None,
    segments: list[tuple[int, int]] | None = None,
    thresholds: Thresholds = DEFAULT_THRESHOLDS,
) -> CaptionCheck:
    """Check `caption` against global joints (T, J, 3) (Y up, skeleton units).

    A caption of one action is measured on the whole clip. One of several actions in sequence is
    measured clause by clause: on the given `segments` ([start, end) frames, one per claim) when
    the caller knows them, otherwise on the best ordered split of the clip into consecutive parts
    (on a grid of about 0.25 s) for which every clause holds.
    """
    skel = get_skeleton(skeleton)
    fps = float(fps or skel.fps)
    joints = np.asarray(joints, dtype=np.float64)
    claims = parse_caption(caption)
    if not claims:
        return CaptionCheck(applies=False, passed=False, details={"reason": "caption not understood"})
    Measurements(joints, skel, fps, thresholds)  # validate the input once, with a clear message

    def holds(claim: Claim, start: int, end: int) -> tuple[bool, dict]:
        return _CHECKS[claim.action](Measurements(joints[start:end], skel, fps, thresholds), claim)

    T = joints.shape[0]
    if segments is not None:
        if len(segments) != len(claims):
            return CaptionCheck(True, False, claims, {"reason": f"{len(segments)} segments for {len(claims)} claims"})
        results = [holds(c, a, b) for c, (a, b) in zip(claims, segments)]
        return CaptionCheck(
            True,
            all(r[0] for r in results),
            claims,
            {"segments": [list(s) for s in segments], "claims": [r[1] for r in results]},
        )
    if len(claims) == 1:
        ok, details = holds(claims[0], 0, T)
        return CaptionCheck(True, ok, claims, details)
    split = _find_split(claims, T, fps, holds)
    if split is None:
        return CaptionCheck(True, False, claims, {"reason": "no ordered split of the clip satisfies every clause"})
    results = [holds(c, a, b) for c, (a, b) in zip(claims, split)]
    return CaptionCheck(True, True, claims, {"segments": [list(s) for s in split], "claims": [r[1] for r in results]})


def _find_split(claims, num_frames, fps, holds):
    """Consecutive segments, one per claim, each satisfying its claim; None if there is none."""
    step = max(1, int(round(0.25 * fps)))
    min_len = max(2, int(round(0.5 * fps)))
    grid = list(range(0, num_frames, step)) + [num_frames]
    cache: dict[tuple[int, int, int], bool] = {}

    def ok(i: int, a: int, b: int) -> bool:
        key = (i, a, b)
        if key not in cache:
            cache[key] = holds(claims[i], a, b)[0]
        return cache[key]

    def search(i: int, start: int) -> list[tuple[int, int]] | None:
        if i == len(claims) - 1:
            return [(start, num_frames)] if num_frames - start >= min_len and ok(i, start, num_frames) else None
        for end in grid:
            if end - start < min_len or num_frames - end < min_len * (len(claims) - 1 - i):
                continue
            if ok(i, start, end):
                rest = search(i + 1, end)
                if rest is not None:
                    return [(start, end)] + rest
        return None

    return search(0, 0)
