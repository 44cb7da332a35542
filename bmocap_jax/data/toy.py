"""The embedded default dataset: procedural motions on the HumanML3D skeleton.

Per-frame controls of 14 motion families become joints in the jitted `build_poses` (legs by
`kinematics.two_bone_ik`, so planted feet stay still), written in the HumanML3D layout.
See docs/data_io.md, "The embedded toy dataset".
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bmocap_jax import fileio
from bmocap_jax.data import humanml3d as layout
from bmocap_jax.features import humanml3d as codec
from bmocap_jax.features.normalization import group_averaged_stats
from bmocap_jax.skeleton import kinematics as kin
from bmocap_jax.skeleton import rotations as rot
from bmocap_jax.skeleton import topology as topo

FPS = topo.FPS
MAX_FRAMES = 200  # every clip is built at this length, then cut (one compile for all clips)
L = topo.TARGET_BONE_LENGTHS
THIGH = float(L[4])  # left hip -> left knee (the right side is built with its own lengths)
ANKLE_HEIGHT = 0.085
DEFAULT_HOLDOUT = ("kick", "arm_circles")

# Rest directions (unit after normalising) of the torso bones in the body frame (+Z forward,
# +X left, +Y up); they shape the skeleton the codec rescales to the target bone lengths.
_REST = {
    1: (0.62, -0.76, -0.12),
    2: (-0.62, -0.76, -0.12),
    3: (0.0, 1.0, -0.08),
    6: (0.0, 1.0, 0.06),
    9: (0.0, 1.0, 0.03),
    12: (0.0, 1.0, 0.12),
    13: (0.55, 0.8, -0.1),
    14: (-0.55, 0.8, -0.1),
    15: (0.0, 0.9, 0.45),
    16: (1.0, -0.25, -0.05),
    17: (-1.0, -0.25, -0.05),
}


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------------------------
# Controls: what a family specifies per frame.


@dataclasses.dataclass
class Controls:
    """Per-frame body controls, arrays of length T (angles in radians, positions in metres)."""

    pelvis: np.ndarray  # (T, 3) world position of the pelvis joint (before reach limiting)
    yaw: np.ndarray  # (T,) heading about +Y; 0 faces +Z
    torso_pitch: np.ndarray  # forward bend
    torso_roll: np.ndarray  # side bend (positive toward the right, -X)
    torso_twist: np.ndarray  # about the spine, positive turns the chest to the left
    head_pitch: np.ndarray
    head_yaw: np.ndarray
    arm_swing: np.ndarray  # (T, 2) left, right: forward raise of the upper arm
    arm_abduction: np.ndarray  # (T, 2): sideways raise
    arm_twist: np.ndarray  # (T, 2): rotation of the upper arm about itself (elbow bend plane)
    elbow: np.ndarray  # (T, 2): elbow flexion
    ankles: np.ndarray  # (T, 2, 3) world ankle targets, left then right
    foot_pitch: np.ndarray  # (T, 2): toe below horizontal
    foot_yaw: np.ndarray  # (T, 2): toe-out relative to the heading

    @classmethod
    def standing(cls, n: int, width: float = 0.17, height: float = 0.93) -> Controls:
        z = np.zeros(n, np.float32)
        ankles = np.zeros((n, 2, 3), np.float32)
        ankles[:, 0] = (width / 2, ANKLE_HEIGHT, -0.02)
        ankles[:, 1] = (-width / 2, ANKLE_HEIGHT, -0.02)
        return cls(
            pelvis=np.tile(np.array([0.0, height, 0.0], np.float32), (n, 1)),
            yaw=z.copy(),
            torso_pitch=z + 0.05,
            torso_roll=z.copy(),
            torso_twist=z.copy(),
            head_pitch=z.copy(),
            head_yaw=z.copy(),
            arm_swing=np.zeros((n, 2), np.float32) + 0.05,
            arm_abduction=np.zeros((n, 2), np.float32) + 0.12,
            arm_twist=np.zeros((n, 2), np.float32),
            elbow=np.zeros((n, 2), np.float32) + 0.25,
            ankles=ankles,
            foot_pitch=np.zeros((n, 2), np.float32) + 0.55,
            foot_yaw=np.zeros((n, 2), np.float32) + 0.12,
        )

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            f.name: np.asarray(getattr(self, f.name), np.float32) for f in dataclasses.fields(self)
        }


# --------------------------------------------------------------------------------------------
# Pose construction (pure jnp).

_X = np.array([1.0, 0.0, 0.0], np.float32)  # numpy: importing must not start a JAX backend
_Y = np.array([0.0, 1.0, 0.0], np.float32)
_Z = np.array([0.0, 0.0, 1.0], np.float32)


def _about(axis, angle):
    return rot.quat_about_axis(axis, angle)


def _rest(k: int):
    return jnp.asarray(_unit(_REST[k]) * L[k])


def _build_poses(c: dict[str, jax.Array]) -> jax.Array:
    """Controls (arrays with a leading time axis T) -> joints (T, 22, 3)."""
    t_shape = c["yaw"].shape
    heading = _about(_Y, c["yaw"])
    forward = rot.qrot(heading, jnp.broadcast_to(_Z, t_shape + (3,)))

    # Pelvis lowered where a leg could not reach its ankle target.
    hip_l0 = rot.qrot(heading, jnp.broadcast_to(_rest(1), t_shape + (3,)))
    hip_r0 = rot.qrot(heading, jnp.broadcast_to(_rest(2), t_shape + (3,)))
    pelvis = c["pelvis"]
    for hip0, side, (a, b) in ((hip_l0, 0, (L[4], L[7])), (hip_r0, 1, (L[5], L[8]))):
        reach = a + b - 2e-3
        target = c["ankles"][:, side]
        hip = pelvis + hip0
        horiz = jnp.linalg.norm((target - hip)[:, jnp.array([0, 2])], axis=-1)
        max_height = target[:, 1] + jnp.sqrt(jnp.maximum(reach**2 - horiz**2, 0.0))
        drop = jnp.maximum(hip[:, 1] - max_height, 0.0)
        pelvis = pelvis.at[:, 1].add(-drop)

    joints = [None] * topo.NUM_JOINTS
    joints[0] = pelvis
    joints[1] = pelvis + hip_l0
    joints[2] = pelvis + hip_r0

    # Spine: the torso bend is spread over the three spine segments.
    def torso_quat(frac):
        q = rot.qmul(heading, _about(_Y, c["torso_twist"] * frac))
        q = rot.qmul(q, _about(_X, c["torso_pitch"] * frac))
        return rot.qmul(q, _about(_Z, c["torso_roll"] * frac))

    seg = {3: torso_quat(1 / 3), 6: torso_quat(2 / 3), 9: torso_quat(1.0)}
    chest = seg[9]
    for k, parent in ((3, 0), (6, 3), (9, 6)):
        joints[k] = joints[parent] + rot.qrot(seg[k], jnp.broadcast_to(_rest(k), t_shape + (3,)))
    joints[12] = joints[9] + rot.qrot(chest, jnp.broadcast_to(_rest(12), t_shape + (3,)))
    head_q = rot.qmul(rot.qmul(chest, _about(_Y, c["head_yaw"])), _about(_X, c["head_pitch"]))
    joints[15] = joints[12] + rot.qrot(head_q, jnp.broadcast_to(_rest(15), t_shape + (3,)))

    # Arms.
    down = jnp.broadcast_to(-_Y, t_shape + (3,))
    for side, (collar, shoulder, elbow, wrist, sign) in enumerate(
        ((13, 16, 18, 20, 1.0), (14, 17, 19, 21, -1.0))
    ):
        joints[collar] = joints[9] + rot.qrot(
            chest, jnp.broadcast_to(_rest(collar), t_shape + (3,))
        )
        joints[shoulder] = joints[collar] + rot.qrot(
            chest, jnp.broadcast_to(_rest(shoulder), t_shape + (3,))
        )
        arm_q = rot.qmul(chest, _about(_X, -c["arm_swing"][:, side]))
        arm_q = rot.qmul(arm_q, _about(_Z, sign * c["arm_abduction"][:, side]))
        arm_q = rot.qmul(arm_q, _about(_Y, sign * c["arm_twist"][:, side]))
        joints[elbow] = joints[shoulder] + L[elbow] * rot.qrot(arm_q, down)
        fore_q = rot.qmul(arm_q, _about(_X, -c["elbow"][:, side]))
        joints[wrist] = joints[elbow] + L[wrist] * rot.qrot(fore_q, down)

    # Legs: analytic IK, knees toward the heading (slightly outward), feet from pitch and yaw.
    left = rot.qrot(heading, jnp.broadcast_to(_X, t_shape + (3,)))
    for side, (hip, knee, ankle, foot, sign) in enumerate(
        ((1, 4, 7, 10, 1.0), (2, 5, 8, 11, -1.0))
    ):
        pole = forward + 0.15 * sign * left
        joints[knee], joints[ankle] = kin.two_bone_ik(
            joints[hip], c["ankles"][:, side], L[knee], L[ankle], pole
        )
        foot_heading = rot.qmul(heading, _about(_Y, sign * c["foot_yaw"][:, side]))
        toe_dir = rot.qrot(
            rot.qmul(foot_heading, _about(_X, c["foot_pitch"][:, side])),
            jnp.broadcast_to(_Z, t_shape + (3,)),
        )
        joints[foot] = joints[ankle] + L[foot] * toe_dir
    return jnp.stack(joints, axis=-2)


# Generating data runs this program far more than it compiles it, so it is always compiled with
# XLA's default optimisation, even in a process that asks for cheap compiles
# (JAX_DISABLE_MOST_OPTIMIZATIONS, as the tests do): unoptimised, it runs 30 times slower.
_DEFAULT_OPTIMISATION = {
    "xla_backend_optimization_level": 3,
    "xla_llvm_disable_expensive_passes": False,
}
build_poses = jax.jit(_build_poses, compiler_options=_DEFAULT_OPTIMISATION)
build_poses.__doc__ = _build_poses.__doc__


# --------------------------------------------------------------------------------------------
# Shared motion helpers (numpy curves).


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _pulse(t, start, rise, hold, fall):
    """0 -> 1 -> 0 envelope: rise over `rise` s from `start`, hold, fall over `fall` s."""
    up = _smoothstep((t - start) / max(rise, 1e-6))
    down = 1.0 - _smoothstep((t - start - rise - hold) / max(fall, 1e-6))
    return up * down


def _yaw_vectors(yaw):
    forward = np.stack([np.sin(yaw), np.zeros_like(yaw), np.cos(yaw)], -1)
    left = np.stack([np.cos(yaw), np.zeros_like(yaw), -np.sin(yaw)], -1)
    return forward.astype(np.float32), left.astype(np.float32)


def _gait(
    c: Controls,
    t: np.ndarray,
    path: np.ndarray,
    yaw: np.ndarray,
    cadence: float,
    stance: float,
    lift: float | np.ndarray,
    width: float,
    lateral: np.ndarray | None = None,
    start_phase: float = 0.0,
):
    """Alternating footsteps along `path` (T, 3): each foot planted during `stance` of its
    cycle at the path point of its mid-stance, swinging on an arc to the next footprint.

    `lateral` (T, 3) optionally replaces the left vector used to offset the two feet.
    """
    n = len(t)
    forward, left = _yaw_vectors(yaw)
    side_vec = left if lateral is None else lateral
    out = np.zeros((n, 2, 3), np.float32)
    lift_t = np.broadcast_to(np.asarray(lift, np.float32), (n,))
    for foot, sign in ((0, 1.0), (1, -1.0)):
        phase = cadence * t + start_phase + 0.5 * foot
        cycle = np.floor(phase)
        frac = phase - cycle

        # footprint of cycle k: path point at the middle of its stance
        def footprint(k, foot=foot, sign=sign):
            tm = (k + stance / 2 - start_phase - 0.5 * foot) / cadence
            i = np.clip(np.interp(tm, t, np.arange(n)), 0, n - 1)
            p = np.array([np.interp(i, np.arange(n), path[:, d]) for d in range(3)], np.float32)
            sv = np.array(
                [np.interp(i, np.arange(n), side_vec[:, d]) for d in range(3)], np.float32
            )
            p = p + sign * width / 2 * sv
            p[1] = ANKLE_HEIGHT
            return p

        prints = {int(k): footprint(int(k)) for k in np.unique(np.concatenate([cycle, cycle + 1]))}
        for i in range(n):
            k = int(cycle[i])
            if frac[i] < stance:
                out[i, foot] = prints[k]
            else:
                u = (frac[i] - stance) / (1 - stance)
                s = _smoothstep(u)
                p = (1 - s) * prints[k] + s * prints[k + 1]
                p[1] = ANKLE_HEIGHT + lift_t[i] * np.sin(np.pi * u)
                out[i, foot] = p
    c.ankles = out
    swing_phase = cadence * t + start_phase
    return swing_phase


def _arm_swing(c: Controls, phase: np.ndarray, amplitude: float, elbow: float):
    """Arms swing opposite to the legs; elbows bend more on the forward swing."""
    s = np.sin(2 * np.pi * phase)
    c.arm_swing[:, 0] = amplitude * s
    c.arm_swing[:, 1] = -amplitude * s
    c.elbow[:, 0] = elbow + 0.3 * amplitude * (1 + s)
    c.elbow[:, 1] = elbow + 0.3 * amplitude * (1 - s)


def _path(t, speed, turn_rate, yaw0, lateral=False):
    """Arc path of the pelvis on the ground at constant speed; heading follows the path."""
    yaw = yaw0 + turn_rate * t
    direction = yaw + (np.pi / 2 if lateral else 0.0)
    dt = np.diff(t, prepend=t[0])
    vx = speed * np.sin(direction) * dt
    vz = speed * np.cos(direction) * dt
    path = np.stack([np.cumsum(vx), np.zeros_like(t), np.cumsum(vz)], -1).astype(np.float32)
    return path, yaw.astype(np.float32)


def _place_feet_standing(c: Controls, width: float, stagger: float = 0.0):
    """Ankles fixed around the initial pelvis, rotated with the initial heading."""
    forward, left = _yaw_vectors(c.yaw[:1])
    base = c.pelvis[0] * np.array([1, 0, 1], np.float32)
    for foot, sign in ((0, 1.0), (1, -1.0)):
        p = base + sign * width / 2 * left[0] - 0.02 * forward[0] + sign * stagger / 2 * forward[0]
        p[1] = ANKLE_HEIGHT
        c.ankles[:, foot] = p


# --------------------------------------------------------------------------------------------
# Families: each returns (controls, caption parameters).


def _walk(rng, t):
    c = Controls.standing(len(t))
    speed = rng.uniform(0.8, 1.6)
    step = rng.uniform(0.45, 0.68)
    turn = rng.choice([0.0, 0.0, rng.uniform(-0.6, 0.6)])
    path, yaw = _path(t, speed, turn, rng.uniform(-np.pi, np.pi))
    c.yaw = yaw
    c.pelvis = path + np.array([0, 0.93, 0], np.float32)
    cadence = speed / (2 * step)
    phase = _gait(
        c,
        t,
        path,
        yaw,
        cadence,
        stance=0.6,
        lift=rng.uniform(0.06, 0.12),
        width=rng.uniform(0.14, 0.2),
    )
    c.pelvis[:, 1] += 0.015 * np.cos(4 * np.pi * phase)
    c.torso_twist = -0.12 * np.sin(2 * np.pi * phase).astype(np.float32)
    c.torso_pitch += rng.uniform(0.0, 0.12)
    _arm_swing(c, phase, rng.uniform(0.2, 0.55), rng.uniform(0.15, 0.45))
    pace = "slowly" if speed < 1.05 else ("quickly" if speed > 1.35 else "at a normal pace")
    direction = (
        "forward"
        if turn == 0.0
        else ("in a curve to the left" if turn > 0 else "in a curve to the right")
    )
    return c, {"pace": pace, "direction": direction}


def _run(rng, t):
    c = Controls.standing(len(t))
    speed = rng.uniform(2.0, 3.4)
    step = rng.uniform(0.8, 1.1)
    turn = rng.choice([0.0, rng.uniform(-0.5, 0.5)])
    path, yaw = _path(t, speed, turn, rng.uniform(-np.pi, np.pi))
    c.yaw = yaw
    cadence = speed / (2 * step)
    c.pelvis = path + np.array([0, 0.9, 0], np.float32)
    phase = _gait(c, t, path, yaw, cadence, stance=0.38, lift=rng.uniform(0.18, 0.3), width=0.12)
    c.pelvis[:, 1] += 0.035 * np.cos(4 * np.pi * phase)
    c.torso_pitch += rng.uniform(0.1, 0.25)
    c.torso_twist = -0.18 * np.sin(2 * np.pi * phase).astype(np.float32)
    _arm_swing(c, phase, rng.uniform(0.5, 0.9), rng.uniform(1.1, 1.5))
    return c, {
        "pace": "fast" if speed > 2.7 else "",
        "direction": "forward" if turn == 0.0 else "in a curve",
    }


def _jump(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    forward, _ = _yaw_vectors(c.yaw)
    jumps = int(rng.integers(1, 4))
    distance = rng.choice([0.0, rng.uniform(0.3, 0.8)])
    height = rng.uniform(0.15, 0.4)
    depth = rng.uniform(0.15, 0.3)
    period = (t[-1] - 0.6) / jumps
    offset = np.zeros(len(t), np.float32)
    lift = np.zeros(len(t), np.float32)
    crouch = np.zeros(len(t), np.float32)
    airborne = np.zeros(len(t), bool)
    flight = np.sqrt(8 * height / 9.81)
    for j in range(jumps):
        t0 = 0.4 + j * period
        crouch += depth * (
            _pulse(t, t0, 0.35, 0.0, 0.2) + 0.7 * _pulse(t, t0 + 0.55 + flight, 0.1, 0.0, 0.35)
        )
        u = (t - (t0 + 0.55)) / flight
        air = (u > 0) & (u < 1)
        airborne |= air
        lift += np.where(air, 4 * height * u * (1 - u), 0.0).astype(np.float32)
        offset += distance * _smoothstep(np.clip(u, 0, 1)).astype(np.float32)
    c.pelvis = (
        np.array([0, 0.93, 0], np.float32)
        + offset[:, None] * forward
        - 0.06 * crouch[:, None] * forward
    ).astype(np.float32)
    c.pelvis[:, 1] += lift - crouch
    _place_feet_standing(c, 0.2)
    base = c.ankles.copy()
    c.ankles = base + (offset[:, None, None] * forward[:, None, :])
    c.ankles[:, :, 1] = ANKLE_HEIGHT + np.maximum(lift - 0.05, 0.0)[:, None]
    c.torso_pitch = (0.1 + 1.1 * crouch).astype(np.float32)
    swing = -0.8 * crouch / max(depth, 1e-3) + 2.2 * (lift / height)
    c.arm_swing[:] = swing[:, None]
    c.foot_pitch[:] = (0.55 + 0.5 * airborne)[:, None]
    return c, {"count": jumps, "direction": "forward" if distance > 0 else "in place"}


def _squat(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    forward, _ = _yaw_vectors(c.yaw)
    reps = int(rng.integers(1, 5))
    depth = rng.uniform(0.25, 0.45)
    period = (t[-1] - 0.4) / reps
    down = sum(
        _pulse(t, 0.2 + r * period, 0.45 * period, 0.1 * period, 0.4 * period) for r in range(reps)
    )
    c.pelvis[:, 1] -= depth * down
    c.pelvis -= (0.35 * depth * down)[:, None] * forward
    _place_feet_standing(c, rng.uniform(0.25, 0.4))
    c.torso_pitch = (0.05 + rng.uniform(0.5, 0.9) * down).astype(np.float32)
    c.arm_swing[:] = (0.1 + rng.uniform(1.1, 1.5) * down)[:, None]
    c.elbow[:] = 0.1
    return c, {"count": reps, "depth": "deep" if depth > 0.37 else ""}


def _wave(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    _place_feet_standing(c, 0.18)
    side = int(rng.integers(0, 2))
    both = rng.uniform() < 0.2
    freq = rng.uniform(1.5, 3.0)
    up = _pulse(t, 0.3, 0.6, t[-1] - 1.8, 0.6)
    arms = [0, 1] if both else [side]
    for s in arms:
        c.arm_abduction[:, s] = 0.12 + rng.uniform(2.0, 2.5) * up
        c.arm_swing[:, s] = 0.05 + 0.3 * up
        c.arm_twist[:, s] = 1.4 * up
        c.elbow[:, s] = 0.25 + up * (0.6 + 0.45 * np.sin(2 * np.pi * freq * t))
    c.torso_roll = (0.05 * up * (1 if side == 1 else -1)).astype(np.float32)
    c.head_yaw = (0.2 * up * (1 if side == 0 else -1)).astype(np.float32)
    return c, {
        "side": "both hands" if both else ("their left hand" if side == 0 else "their right hand")
    }


def _kick(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    forward, left = _yaw_vectors(c.yaw)
    _place_feet_standing(c, 0.2)
    side = int(rng.integers(0, 2))
    kicks = int(rng.integers(1, 4))
    height = rng.uniform(0.35, 0.85)
    period = (t[-1] - 0.4) / kicks
    swing = rng.uniform(0.2, 0.35)  # seconds up, and down again: a kick is fast
    env = sum(
        _pulse(t, 0.3 + k * period + rng.uniform(0, 0.3), swing, 0.05, swing * 1.3)
        for k in range(kicks)
    )
    reach = 0.35 + 0.5 * height
    c.ankles[:, side] += env[:, None] * (reach * forward) + np.outer(env * height, [0, 1, 0])
    stance = 1 - side
    c.pelvis += (0.06 * env)[:, None] * (left[0] * (1 if stance == 0 else -1))
    c.pelvis -= (0.08 * env)[:, None] * forward
    c.torso_pitch = (0.05 - 0.35 * env * height).astype(np.float32)
    c.arm_abduction[:] = (0.12 + 0.7 * env)[:, None]
    c.arm_swing[:, stance] = 0.05 + 0.5 * env
    c.foot_pitch[:, side] = 0.55 - 0.9 * env
    return c, {"side": "left leg" if side == 0 else "right leg", "count": kicks}


def _punch(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    _place_feet_standing(c, 0.3, stagger=0.25)
    freq = rng.uniform(0.8, 1.8)
    guard = _pulse(t, 0.1, 0.4, t[-1] - 0.8, 0.3)
    c.pelvis[:, 1] -= 0.04 * guard
    lead = int(rng.integers(0, 2))
    for s in (0, 1):
        phase = 2 * np.pi * freq * t + np.pi * (s != lead)
        extend = np.maximum(np.sin(phase), 0.0) ** 2 * guard
        c.arm_swing[:, s] = 0.05 + guard * (1.0 + 0.45 * extend)
        c.arm_abduction[:, s] = 0.12 + 0.2 * guard
        c.elbow[:, s] = 0.25 + guard * (1.9 - 1.8 * extend)
        c.torso_twist += ((0.3 if s == 0 else -0.3) * extend).astype(np.float32) * -1
    return c, {"pace": "quickly" if freq > 1.4 else ""}


def _turn(rng, t):
    c = Controls.standing(len(t))
    angle = rng.choice([np.pi / 2, np.pi, 1.5 * np.pi, 2 * np.pi]) * rng.choice([-1, 1])
    yaw0 = rng.uniform(-np.pi, np.pi)
    turning = _smoothstep((t - 0.4) / max(t[-1] - 0.9, 0.5))
    c.yaw = (yaw0 + angle * turning).astype(np.float32)
    path = np.zeros((len(t), 3), np.float32)
    cadence = rng.uniform(1.0, 1.6)
    moving = _smoothstep(np.gradient(turning) / max(np.gradient(turning).max(), 1e-6) * 3)
    phase = _gait(c, t, path, c.yaw, cadence, stance=0.65, lift=0.07 * moving, width=0.2)
    c.pelvis[:, 1] += 0.01 * np.cos(4 * np.pi * phase) * moving
    _arm_swing(c, phase, 0.15, 0.3)
    deg = int(round(abs(angle) * 180 / np.pi))
    return c, {"angle": deg, "direction": "left" if angle > 0 else "right"}


def _sit_down(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    forward, _ = _yaw_vectors(c.yaw)
    _place_feet_standing(c, rng.uniform(0.22, 0.32))
    stand_up = rng.uniform() < 0.5
    seat = rng.uniform(0.45, 0.55)
    t_down = rng.uniform(0.4, 1.0)
    duration = rng.uniform(1.0, 1.6)
    if stand_up:
        hold = max(t[-1] - t_down - 2 * duration - 0.3, 0.3)
        s = _pulse(t, t_down, duration, hold, duration)
    else:
        s = _smoothstep((t - t_down) / duration)
    c.pelvis[:, 1] = 0.93 - (0.93 - seat) * s
    c.pelvis -= (0.3 * s)[:, None] * forward
    transition = np.sin(np.pi * np.clip(s, 0, 1))
    c.torso_pitch = (0.05 + 0.7 * transition + 0.05 * s).astype(np.float32)
    c.arm_swing[:] = (0.05 + 0.9 * transition + 0.5 * s)[:, None]
    c.elbow[:] = (0.25 + 0.6 * s)[:, None]
    return c, {"stand_up": stand_up}


def _arm_circles(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    _place_feet_standing(c, 0.25)
    both = rng.uniform() < 0.7
    side = int(rng.integers(0, 2))
    radius = rng.uniform(0.25, 0.55)
    freq = rng.uniform(0.8, 1.8) * rng.choice([-1, 1])
    up = _pulse(t, 0.2, 0.5, t[-1] - 1.2, 0.5)
    for s in [0, 1] if both else [side]:
        ang = 2 * np.pi * freq * t
        c.arm_abduction[:, s] = 0.12 + up * (1.45 + radius * np.sin(ang))
        c.arm_swing[:, s] = 0.05 + up * radius * np.cos(ang)
        c.elbow[:, s] = 0.25 - 0.2 * up
    return c, {
        "side": "both arms" if both else ("their left arm" if side == 0 else "their right arm"),
        "direction": "forward" if freq > 0 else "backward",
    }


def _bend(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    forward, _ = _yaw_vectors(c.yaw)
    _place_feet_standing(c, rng.uniform(0.15, 0.3))
    reps = int(rng.integers(1, 4))
    amount = rng.uniform(0.8, 1.4)
    period = (t[-1] - 0.4) / reps
    env = sum(
        _pulse(t, 0.2 + r * period, 0.4 * period, 0.15 * period, 0.4 * period) for r in range(reps)
    )
    c.torso_pitch = (0.05 + amount * env).astype(np.float32)
    c.pelvis -= (0.12 * env)[:, None] * forward
    c.pelvis[:, 1] -= 0.03 * env
    c.arm_swing[:] = (0.05 + amount * env)[:, None]  # arms hang toward the floor
    c.head_pitch = (0.2 * env).astype(np.float32)
    return c, {"count": reps, "depth": "deeply" if amount > 1.15 else ""}


def _side_step(rng, t):
    c = Controls.standing(len(t))
    yaw0 = rng.uniform(-np.pi, np.pi)
    direction = rng.choice([-1.0, 1.0])  # +1: toward the body's left
    speed = rng.uniform(0.3, 0.7)
    path, yaw = _path(t, direction * speed, 0.0, yaw0, lateral=True)
    c.yaw = np.full(len(t), yaw0, np.float32)
    c.pelvis = path + np.array([0, 0.92, 0], np.float32)
    cadence = speed / 0.35
    phase = _gait(c, t, path, c.yaw, cadence, stance=0.6, lift=0.07, width=rng.uniform(0.2, 0.32))
    c.pelvis[:, 1] += 0.012 * np.cos(4 * np.pi * phase)
    c.arm_abduction[:] = (0.15 + 0.15 * np.abs(np.sin(2 * np.pi * phase)))[:, None]
    return c, {"direction": "left" if direction > 0 else "right"}


def _jumping_jacks(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    _, left = _yaw_vectors(c.yaw)
    freq = rng.uniform(0.8, 1.4)
    phase = 2 * np.pi * freq * np.maximum(t - 0.4, 0)
    open_ = _smoothstep((0.5 * (1 - np.cos(phase)) - 0.2) / 0.6)  # quick switches between stances
    hop = 0.1 * 4 * open_ * (1 - open_)  # airborne while the feet move
    _place_feet_standing(c, 0.16)
    for foot, sign in ((0, 1.0), (1, -1.0)):
        c.ankles[:, foot] += (sign * 0.22 * open_)[:, None] * left
    c.ankles[:, :, 1] += hop[:, None]
    c.pelvis[:, 1] += hop - 0.04 * open_
    c.arm_abduction[:] = (0.15 + 2.6 * open_)[:, None]
    c.elbow[:] = 0.2
    return c, {"count": int(freq * (t[-1] - 0.4))}


def _lunge(rng, t):
    c = Controls.standing(len(t))
    c.yaw[:] = rng.uniform(-np.pi, np.pi)
    forward, _ = _yaw_vectors(c.yaw)
    _place_feet_standing(c, 0.18)
    side = int(rng.integers(0, 2))
    reps = int(rng.integers(1, 3))
    length = rng.uniform(0.5, 0.75)
    period = (t[-1] - 0.4) / reps
    env = sum(
        _pulse(t, 0.2 + r * period, 0.35 * period, 0.2 * period, 0.35 * period) for r in range(reps)
    )
    step = _smoothstep(np.clip(env * 1.6, 0, 1))
    c.ankles[:, side] += (length * step)[:, None] * forward
    lift = np.clip(env * 1.6, 0, 1)
    c.ankles[:, side, 1] = ANKLE_HEIGHT + 0.08 * np.sin(np.pi * lift) * (env < 0.62)
    c.pelvis += (0.45 * length * env)[:, None] * forward
    c.pelvis[:, 1] -= 0.3 * env
    back = 1 - side
    c.foot_pitch[:, back] = 0.55 + 0.6 * env  # back heel rises, the toe stays on the floor
    c.ankles[:, back, 1] = ANKLE_HEIGHT + float(L[10]) * (
        np.sin(c.foot_pitch[:, back]) - np.sin(0.55)
    )
    c.torso_pitch = (0.05 + 0.1 * env).astype(np.float32)
    return c, {"side": "left leg" if side == 0 else "right leg", "count": reps}


FAMILIES: dict[str, Callable] = {
    "walk": _walk,
    "run": _run,
    "jump": _jump,
    "squat": _squat,
    "wave": _wave,
    "kick": _kick,
    "punch": _punch,
    "turn": _turn,
    "sit_down": _sit_down,
    "arm_circles": _arm_circles,
    "bend": _bend,
    "side_step": _side_step,
    "jumping_jacks": _jumping_jacks,
    "lunge": _lunge,
}


# --------------------------------------------------------------------------------------------
# Captions (word -> lemma/POS for the template vocabulary, HumanML3D token style).

_LEXICON = {
    "a": "a/DET",
    "the": "the/DET",
    "person": "person/NOUN",
    "man": "man/NOUN",
    "woman": "woman/NOUN",
    "someone": "someone/PRON",
    "they": "they/PRON",
    "their": "their/DET",
    "his": "his/DET",
    "her": "her/DET",
    "walks": "walk/VERB",
    "runs": "run/VERB",
    "jogs": "jog/VERB",
    "jumps": "jump/VERB",
    "hops": "hop/VERB",
    "squats": "squat/VERB",
    "down": "down/ADV",
    "waves": "wave/VERB",
    "kicks": "kick/VERB",
    "punches": "punch/VERB",
    "turns": "turn/VERB",
    "around": "around/ADV",
    "sits": "sit/VERB",
    "circles": "circle/VERB",
    "bends": "bend/VERB",
    "over": "over/ADV",
    "steps": "step/VERB",
    "sideways": "sideways/ADV",
    "does": "do/VERB",
    "jumping": "jumping/ADJ",
    "jacks": "jack/NOUN",
    "lunges": "lunge/VERB",
    "forward": "forward/ADV",
    "backward": "backward/ADV",
    "slowly": "slowly/ADV",
    "quickly": "quickly/ADV",
    "fast": "fast/ADV",
    "at": "at/ADP",
    "normal": "normal/ADJ",
    "pace": "pace/NOUN",
    "in": "in/ADP",
    "curve": "curve/NOUN",
    "to": "to/ADP",
    "left": "left/ADJ",
    "right": "right/ADJ",
    "with": "with/ADP",
    "hand": "hand/NOUN",
    "hands": "hand/NOUN",
    "both": "both/DET",
    "leg": "leg/NOUN",
    "arm": "arm/NOUN",
    "arms": "arm/NOUN",
    "place": "place/NOUN",
    "times": "time/NOUN",
    "once": "once/ADV",
    "twice": "twice/ADV",
    "three": "three/NUM",
    "four": "four/NUM",
    "deep": "deep/ADJ",
    "deeply": "deeply/ADV",
    "and": "and/CCONJ",
    "stands": "stand/VERB",
    "up": "up/ADV",
    "again": "again/ADV",
    "degrees": "degree/NOUN",
    "ninety": "ninety/NUM",
    "hundred": "hundred/NUM",
    "eighty": "eighty/NUM",
    "seventy": "seventy/NUM",
    "sixty": "sixty/NUM",
    "full": "full/ADJ",
    "circle": "circle/NOUN",
    "half": "half/ADJ",
    "quarter": "quarter/NOUN",
    "side": "side/NOUN",
    "step": "step/NOUN",
    "touches": "touch/VERB",
    "toes": "toe/NOUN",
    "reaches": "reach/VERB",
    "floor": "floor/NOUN",
    "boxing": "boxing/NOUN",
    "air": "air/NOUN",
    "is": "be/AUX",
    "of": "of/ADP",
    "kick": "kick/NOUN",
    "squat": "squat/NOUN",
    "rotates": "rotate/VERB",
    "body": "body/NOUN",
    "lowers": "lower/VERB",
    "themselves": "themselves/PRON",
    "sitting": "sitting/NOUN",
    "position": "position/NOUN",
    "greets": "greet/VERB",
    "by": "by/ADP",
    "waving": "wave/VERB",
    "moves": "move/VERB",
    "high": "high/ADJ",
    "alternating": "alternate/VERB",
    "punching": "punch/VERB",
    "jogging": "jog/VERB",
    "lunge": "lunge/NOUN",
    "front": "front/NOUN",
    "stretches": "stretch/VERB",
    "keeps": "keep/VERB",
    "legs": "leg/NOUN",
    "spreads": "spread/VERB",
}
_COUNT = {1: "once", 2: "twice", 3: "three times", 4: "four times"}
_ANGLE = {
    90: "ninety degrees",
    180: "half a circle",
    270: "two hundred seventy degrees",
    360: "a full circle",
}


def _templates(family: str, p: dict) -> list[str]:
    who = ["a person", "a man", "someone", "a woman"]
    count = _COUNT.get(p.get("count", 1), "three times")
    out = {
        "walk": [
            f"{{w}} walks {p.get('direction', 'forward')} {p.get('pace', '')}",
            f"{{w}} walks {p.get('pace', '')}",
            f"{{w}} is walking {p.get('direction', 'forward')}",
        ],
        "run": [
            f"{{w}} runs {p.get('direction', 'forward')} {p.get('pace', '')}",
            "{w} jogs forward quickly",
            f"{{w}} runs {p.get('pace', '')}",
        ],
        "jump": [
            f"{{w}} jumps {p.get('direction', '')} {count}",
            f"{{w}} hops {p.get('direction', '')}",
            f"{{w}} jumps {count}",
        ],
        "squat": [
            f"{{w}} squats down {count}",
            f"{{w}} does a {p.get('depth', '')} squat",
            "{w} squats",
        ],
        "wave": [
            f"{{w}} waves with {p.get('side', 'their right hand')}",
            "{w} greets someone by waving",
            f"{{w}} waves {p.get('side', '').replace('their ', 'the ')}",
        ],
        "kick": [
            f"{{w}} kicks with the {p.get('side', 'right leg')}",
            f"{{w}} kicks forward {count}",
            f"{{w}} does a high kick with their {p.get('side', 'right leg')}",
        ],
        "punch": [
            f"{{w}} punches forward {p.get('pace', '')}",
            "{w} is boxing in the air",
            "{w} punches with alternating hands",
        ],
        "turn": [
            f"{{w}} turns around to the {p.get('direction', 'left')}",
            f"{{w}} turns {_ANGLE.get(p.get('angle', 180), 'around')}",
            f"{{w}} rotates their body to the {p.get('direction', 'left')}",
        ],
        "sit_down": [
            "{w} sits down" + (" and stands up again" if p.get("stand_up") else ""),
            "{w} lowers themselves to a sitting position",
            "{w} sits down",
        ],
        "arm_circles": [
            f"{{w}} circles {p.get('side', 'both arms')} {p.get('direction', 'forward')}",
            f"{{w}} circles {p.get('side', 'both arms').replace('their ', 'the ')}",
            "{w} moves their arms in a circle",
        ],
        "bend": [
            f"{{w}} bends over {p.get('depth', '')} {count}",
            "{w} bends forward and touches their toes",
            "{w} bends down",
        ],
        "side_step": [
            f"{{w}} steps sideways to the {p.get('direction', 'left')}",
            f"{{w}} side steps to the {p.get('direction', 'left')}",
            "{w} steps sideways",
        ],
        "jumping_jacks": [
            "{w} does jumping jacks",
            "{w} is doing jumping jacks",
            "{w} jumps and spreads their arms and legs",
        ],
        "lunge": [
            f"{{w}} lunges forward with the {p.get('side', 'left leg')}",
            f"{{w}} does a lunge {count}",
            "{w} lunges forward",
        ],
    }[family]
    return [" ".join(s.format(w=who[i % len(who)]).split()) for i, s in enumerate(out)]


def caption_for(text: str) -> layout.Caption:
    words = text.split()
    tokens = tuple(_LEXICON.get(w, f"{w}/NOUN") for w in words)
    return layout.Caption(text, tokens, 0.0, 0.0)


# --------------------------------------------------------------------------------------------
# Dataset assembly.


@dataclasses.dataclass(frozen=True)
class ToyClip:
    id: str
    family: str
    joints: np.ndarray  # (T, 22, 3), raw construction (before the codec's processing)
    captions: tuple[layout.Caption, ...]
    params: dict


def family_names() -> tuple[str, ...]:
    return tuple(FAMILIES)


def encode_clip(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(features (T-1, 263), new_joints (T-1, 22, 3)) for a clip of at most MAX_FRAMES frames.

    Clips are padded to MAX_FRAMES and encoded with their length, so every clip shares one
    compiled encoder (the result equals encoding the clip alone).
    """
    n = joints.shape[0]
    padded = np.concatenate([joints, np.repeat(joints[-1:], MAX_FRAMES - n, axis=0)], axis=0)
    feats = np.asarray(codec.encode(padded, length=n))
    new_joints = np.asarray(codec.decode(feats))
    return feats[: n - 1], new_joints[: n - 1]


def make_clip(seed: int, index: int, family: str | None = None) -> ToyClip:
    """Clip `index` of dataset `seed` (family chosen round-robin unless given)."""
    names = family_names()
    family = names[index % len(names)] if family is None else family
    rng = np.random.default_rng([seed, index])
    duration = rng.uniform(3.5, 9.5)
    n = int(round(duration * FPS)) + 1
    t = np.arange(MAX_FRAMES, dtype=np.float32) / FPS
    controls, caption_params = FAMILIES[family](rng, t)
    joints = np.asarray(build_poses({k: jnp.asarray(v) for k, v in controls.arrays().items()}))[:n]
    texts = _templates(family, caption_params)
    return ToyClip(
        f"{index:06d}",
        family,
        joints,
        tuple(caption_for(s) for s in texts),
        {"family": family, "frames": n, **{k: v for k, v in caption_params.items()}},
    )


def assign_splits(
    ids: Sequence[str], families: Sequence[str], seed: int, holdout: Sequence[str]
) -> dict[str, list[str]]:
    """80/5/15 train/val/test over clips of non-held-out families; held-out ones -> 'ood'."""
    rng = np.random.default_rng([seed, 7])
    inside = [i for i, f in zip(ids, families) if f not in holdout]
    order = rng.permutation(len(inside))
    n_train = int(round(0.8 * len(inside)))
    n_val = int(round(0.05 * len(inside)))
    shuffled = [inside[i] for i in order]
    splits = {
        "train": sorted(shuffled[:n_train]),
        "val": sorted(shuffled[n_train : n_train + n_val]),
        "test": sorted(shuffled[n_train + n_val :]),
        "ood": sorted(i for i, f in zip(ids, families) if f in holdout),
    }
    splits["train_val"] = sorted(splits["train"] + splits["val"])
    splits["all"] = sorted(ids)
    return splits


def write_toy_dataset(
    out: str | Path,
    clips: int = 280,
    seed: int = 0,
    holdout: Sequence[str] = DEFAULT_HOLDOUT,
    progress: bool = True,
) -> dict:
    """Generate and write the embedded dataset; returns a summary dict."""
    from tqdm import tqdm

    unknown = sorted(set(holdout) - set(FAMILIES))
    if unknown:
        from bmocap_jax.errors import ConfigError

        raise ConfigError(
            f"unknown held-out families {unknown}; families are {', '.join(FAMILIES)}"
        )
    out = Path(out)
    ids, fams = [], []
    train_feats = {}
    for index in tqdm(range(clips), desc="toy clips", disable=not progress):
        clip = make_clip(seed, index)
        feats, joints = encode_clip(clip.joints)
        layout.write_clip(out, clip.id, joints=joints, features=feats, captions=clip.captions)
        ids.append(clip.id)
        fams.append(clip.family)
        train_feats[clip.id] = feats
    splits = assign_splits(ids, fams, seed, holdout)
    for name, members in splits.items():
        layout.write_split(out, name, members)
    layout.write_groups(out, dict(zip(ids, fams)))
    stack = np.concatenate([train_feats[i] for i in splits["train"]], axis=0)
    mean, std = group_averaged_stats(stack)
    layout.write_mean_std(out, mean, std)
    summary = {
        "clips": clips,
        "seed": seed,
        "holdout": list(holdout),
        "families": {f: fams.count(f) for f in FAMILIES},
        "splits": {k: len(v) for k, v in splits.items()},
        "frames": int(sum(train_feats[i].shape[0] for i in ids)),
        "mean_std_from": "train split",
    }
    fileio.write_json(out / "toy.json", summary)
    return summary
