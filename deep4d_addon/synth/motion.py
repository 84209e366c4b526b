"""Procedural motion capture for the synthetic performer: walk, run, jump and wave.

Every motion is written as joint-angle curves (keyframes from gait charts, interpolated with Catmull-Rom
splines, periodic for the gaits), with per-seed variation of speed, amplitude and timing plus a little
smooth noise on every channel.  The root is then *solved*, not animated: its height keeps the lowest point
of the soles on the floor, and while a foot is planted the root moves exactly so that the planted point of
the sole stays still (no foot skating); in flight it follows a ballistic arc.  That gives the pelvis bob,
the forward travel and the jump arc from the leg angles alone.

Each generator returns ``frames + preroll`` frames: the first ``preroll`` frames are the motion *before*
frame 0, used to settle the cloth simulation so the first captured frame already moves naturally.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rig import quat
from ..core.errors import Deep4DError
from ..rig.skeleton import Motion, Skeleton, forward_kinematics
from . import rig

FPS = 30.0
GRAVITY = 9.81


# -- curves ------------------------------------------------------------------------------------------------

def periodic_curve(keys, phase) -> np.ndarray:
    """Periodic Catmull-Rom spline through ``keys`` [(phase in [0, 1), value), ...] at ``phase`` (any reals)."""
    k = np.asarray(sorted(keys), dtype=np.float64)
    x, y = k[:, 0], k[:, 1]
    n = len(x)
    # Extend by one period on each side so every segment has neighbours.
    xe = np.concatenate([x[-2:] - 1.0, x, x[:2] + 1.0])
    ye = np.concatenate([y[-2:], y, y[:2]])
    p = np.mod(np.asarray(phase, dtype=np.float64), 1.0)
    i = np.searchsorted(xe, p, side="right") - 1        # segment [xe[i], xe[i+1]]
    i = np.clip(i, 1, n + 2)
    return _hermite(xe, ye, i, p)


def curve(keys, t) -> np.ndarray:
    """Catmull-Rom spline through ``keys`` [(time, value), ...], held constant outside the keys."""
    k = np.asarray(sorted(keys), dtype=np.float64)
    x, y = k[:, 0], k[:, 1]
    if len(x) == 1:
        return np.full(np.shape(t), y[0])
    xe = np.concatenate([[x[0] - 1.0], x, [x[-1] + 1.0]])
    ye = np.concatenate([[y[0]], y, [y[-1]]])
    t = np.clip(np.asarray(t, dtype=np.float64), x[0], x[-1])
    i = np.clip(np.searchsorted(xe, t, side="right") - 1, 1, len(x) - 1)
    return _hermite(xe, ye, i, t)


def _hermite(xe, ye, i, p):
    x0, x1 = xe[i], xe[i + 1]
    y0, y1 = ye[i], ye[i + 1]
    h = np.maximum(x1 - x0, 1e-9)
    m0 = (ye[i + 1] - ye[i - 1]) / np.maximum(xe[i + 1] - xe[i - 1], 1e-9) * h
    m1 = (ye[i + 2] - ye[i]) / np.maximum(xe[i + 2] - xe[i], 1e-9) * h
    s = np.clip((p - x0) / h, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1) * y0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * y1 + (s3 - s2) * m1


def smoothstep(a, b, x):
    s = np.clip((np.asarray(x, dtype=np.float64) - a) / (b - a), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def smooth_noise(rng: np.random.Generator, t: np.ndarray, amplitude: float, fmin=0.15, fmax=0.9, n=3):
    """A sum of ``n`` random sinusoids (``fmin``..``fmax`` Hz): slow, natural-looking variation."""
    out = np.zeros_like(t, dtype=np.float64)
    for _ in range(n):
        f = rng.uniform(fmin, fmax)
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) * rng.uniform(0.5, 1.0)
    return out * (amplitude / np.sqrt(n))


# -- clips -------------------------------------------------------------------------------------------------

@dataclass
class Clip:
    """A generated motion: ``preroll`` settling frames, then the captured ones."""
    name: str
    motion: Motion            # all frames, pre-roll included
    preroll: int
    contacts: np.ndarray      # (T, 2) bool, left / right foot planted

    def captured(self) -> Motion:
        m = self.motion
        return Motion(m.root_positions[self.preroll:], m.local_rotations[self.preroll:], m.fps)


_WALK = {
    # Thigh angle from the vertical (world, + = forward) and knee flexion in degrees over the cycle from
    # this foot's heel strike.  The foot is planted for the first ``stance`` of the cycle; there its ankle
    # follows from the foot's pitch (toes down, + ; "pitch" keys: heel strike, foot flat, heel rise, push-off)
    # so the sole really rests on the floor, and in swing from the ankle dorsiflexion keys.
    "hip_flex": [(0.0, 20), (0.1, 18), (0.3, 2), (0.5, -17), (0.6, -8), (0.7, 8), (0.8, 20), (0.88, 24),
                 (0.95, 21)],
    "knee": [(0.0, 3), (0.13, 16), (0.3, 7), (0.42, 5), (0.6, 38), (0.7, 60), (0.76, 62), (0.86, 40),
             (0.95, 7)],
    "pitch": [(0.0, -14), (0.05, -4), (0.09, 0), (0.38, 0), (0.46, 6), (0.53, 18), (0.6, 38)],
    "ankle": [(0.55, -15), (0.62, -12), (0.68, -4), (0.74, 4), (0.85, 5), (0.95, 1), (1.0, 0)],
    "stance": 0.6,
}
_RUN = {
    "hip_flex": [(0.0, 28), (0.12, 16), (0.3, -10), (0.4, -16), (0.5, -5), (0.62, 25), (0.78, 46), (0.9, 38)],
    "knee": [(0.0, 18), (0.1, 36), (0.25, 25), (0.38, 18), (0.5, 62), (0.65, 100), (0.8, 74), (0.92, 28)],
    "pitch": [(0.0, -8), (0.04, 0), (0.2, 0), (0.3, 12), (0.38, 34)],
    "ankle": [(0.34, -22), (0.42, -20), (0.5, -14), (0.7, 2), (0.85, 6), (0.95, 3), (1.0, 2)],
    "stance": 0.38,
}


def _gait(rng, total: int, fps: float, spec: dict, *, cycle: float, amp: float, arm_swing: float,
          arm_abd: float, elbow: float, elbow_swing: float, lean: float, yaw: float, list_: float,
          turn_rate: float, noise: float) -> tuple[dict, np.ndarray]:
    t = np.arange(total) / fps
    phase0 = rng.uniform(0.0, 1.0)
    # The cadence drifts a little over the clip, as people's do.
    inst = (1.0 / cycle) * (1.0 + smooth_noise(rng, t, 0.03, 0.05, 0.2, 2))
    phase = phase0 + np.concatenate([[0.0], np.cumsum(inst[:-1] / fps)])
    ch: dict[str, np.ndarray] = {}
    hip_mean = np.mean([v for _, v in spec["hip_flex"]])
    stance = spec["stance"]
    contacts = np.zeros((total, 2), dtype=bool)
    thigh = {}
    for side, off in (("L", 0.0), ("R", 0.5)):
        p = phase + off
        thigh[side] = hip_mean + amp * (periodic_curve(spec["hip_flex"], p) - hip_mean)
        ch[f"{side}_knee"] = np.maximum(amp * periodic_curve(spec["knee"], p), 0.0)
        ch[f"{side}_hip_abd"] = 2.0 + 1.5 * np.cos(2 * np.pi * (p - 0.25))
        ch[f"{side}_hip_rot"] = 2.0 * np.sin(2 * np.pi * p)
        contacts[:, 0 if side == "L" else 1] = np.mod(p, 1.0) < stance
        # The arm swings with the opposite leg, a little late.
        other = periodic_curve(spec["hip_flex"], p + 0.5 - 0.04) - hip_mean
        swing = arm_swing * other / 20.0
        ch[f"{side}_arm_flex"] = swing
        ch[f"{side}_arm_abd"] = arm_abd + 1.5 * np.cos(2 * np.pi * p)
        ch[f"{side}_arm_twist"] = 8.0
        ch[f"{side}_elbow"] = elbow + elbow_swing * np.clip(swing / max(arm_swing, 1e-6), -1, 1)
        ch[f"{side}_wrist_flex"] = 8.0 + 4.0 * np.sin(2 * np.pi * (p - 0.1))
    ch["pelvis_yaw"] = -yaw * np.cos(2 * np.pi * phase)
    ch["pelvis_list"] = -list_ * np.sin(2 * np.pi * (phase - 0.05))
    tilt = 4.0 + 1.5 * np.cos(4 * np.pi * phase)
    ch["pelvis_tilt"] = tilt
    _add_noise(rng, ch, t, noise)
    tilt = ch["pelvis_tilt"]
    for side, off in (("L", 0.0), ("R", 0.5)):
        p = np.mod(phase + off, 1.0)
        thigh[side] = thigh[side] + smooth_noise(rng, t, noise)
        ch[f"{side}_hip_flex"] = thigh[side] + tilt
        # Planted: the ankle angle that gives the sole its pitch; swinging: the ankle keys.  Blend near
        # toe-off and heel strike so the curve stays smooth.
        shin = thigh[side] - ch[f"{side}_knee"]
        pitch = np.where(p > 0.8, curve(spec["pitch"], 0.0), curve(spec["pitch"], p))
        planted = -shin - pitch
        swing_ankle = curve(spec["ankle"], p)
        w = smoothstep(stance - 0.04, stance + 0.03, p) * (1.0 - smoothstep(0.97, 1.0, p))
        ch[f"{side}_ankle"] = (1.0 - w) * planted + w * swing_ankle
        # The toes stay flat on the floor while the heel rises, and relax in the swing.
        pitch_end = curve(spec["pitch"], stance)
        toe = np.where(p < stance, np.maximum(curve(spec["pitch"], p), 0.0),
                       pitch_end * (1.0 - smoothstep(stance, stance + 0.12, p)))
        ch[f"{side}_toe"] = toe
    ch["spine_flex"] = lean + 1.0 * np.cos(4 * np.pi * phase)
    ch["spine_twist"] = -1.5 * ch["pelvis_yaw"]
    ch["spine_lat"] = 0.6 * ch["pelvis_list"]
    ch["neck_flex"] = -0.5 * lean
    ch["head_flex"] = -0.4 * ch["spine_flex"] - 0.5 * tilt + 4.0
    ch["head_twist"] = -0.5 * (ch["pelvis_yaw"] + ch["spine_twist"])
    ch["heading"] = np.degrees(turn_rate) * t + rng.uniform(-20, 20)
    return ch, contacts


def _add_noise(rng, ch: dict, t: np.ndarray, amount: float) -> None:
    for name in sorted(ch):
        if name == "heading":
            continue
        scale = 1.0 if not name.endswith(("toe", "hip_rot")) else 0.4
        ch[name] = ch[name] + smooth_noise(rng, t, amount * scale)


def _seed_sign(rng) -> float:
    return 1.0 if rng.uniform() < 0.5 else -1.0


def walk(rng, total: int, fps: float = FPS):
    speed = rng.uniform(0.94, 1.06)
    return _gait(rng, total, fps, _WALK, cycle=1.08 / speed, amp=rng.uniform(0.92, 1.08),
                 arm_swing=rng.uniform(13, 20), arm_abd=rng.uniform(8, 11), elbow=rng.uniform(14, 20),
                 elbow_swing=8.0, lean=rng.uniform(2, 5), yaw=rng.uniform(4, 7), list_=rng.uniform(2, 4),
                 turn_rate=_seed_sign(rng) * np.radians(rng.uniform(6, 14)), noise=1.2)


def run(rng, total: int, fps: float = FPS):
    speed = rng.uniform(0.95, 1.05)
    return _gait(rng, total, fps, _RUN, cycle=0.70 / speed, amp=rng.uniform(0.93, 1.07),
                 arm_swing=rng.uniform(28, 38), arm_abd=rng.uniform(10, 14), elbow=rng.uniform(80, 92),
                 elbow_swing=14.0, lean=rng.uniform(8, 12), yaw=rng.uniform(6, 9), list_=rng.uniform(3, 5),
                 turn_rate=_seed_sign(rng) * np.radians(rng.uniform(10, 22)), noise=1.5)


def jump(rng, total: int, fps: float = FPS):
    """Standing broad jumps: crouch with the arms swung back, take off, fly, land and absorb, stand."""
    t = np.arange(total) / fps
    depth = rng.uniform(0.9, 1.1)
    one = {
        "hip_flex": [(0, 3), (0.25, 5), (0.7, 72 * depth), (0.88, -6), (1.0, 12), (1.2, 45), (1.38, 38),
                     (1.58, 68 * depth), (2.0, 10), (2.3, 3)],
        "knee": [(0, 3), (0.25, 5), (0.7, 98 * depth), (0.88, 2), (1.0, 22), (1.2, 62), (1.38, 30),
                 (1.58, 92 * depth), (2.0, 12), (2.3, 3)],
        "ankle": [(0, 0), (0.25, 0), (0.7, 27 * depth), (0.88, -32), (1.0, -22), (1.2, -2), (1.38, -8),
                  (1.58, 27 * depth), (2.0, 5), (2.3, 0)],
        "toe": [(0, 0), (0.7, 0), (0.86, 32), (0.97, 4), (1.1, 0), (2.3, 0)],
        "spine_flex": [(0, 3), (0.25, 5), (0.7, 38 * depth), (0.88, -3), (1.1, 10), (1.38, 16),
                       (1.58, 36 * depth), (2.0, 8), (2.3, 3)],
        "arm_flex": [(0, 5), (0.25, 0), (0.7, -55), (0.88, 105), (1.0, 118), (1.3, 70), (1.45, 40),
                     (1.58, 30), (2.0, 8), (2.3, 5)],
        "arm_abd": [(0, 10), (0.7, 14), (0.88, 20), (1.0, 22), (1.58, 18), (2.3, 10)],
        "elbow": [(0, 15), (0.7, 22), (0.88, 28), (1.1, 40), (1.58, 52), (2.3, 15)],
    }
    period = 2.3 + rng.uniform(0.2, 0.5)
    start = rng.uniform(0.1, 0.4)
    keys: dict[str, list] = {k: [] for k in one}
    flights = []
    n = int(np.ceil((t[-1] - start) / period)) + 1
    for i in range(n):
        t0 = start + i * period
        s = 1.0 + rng.uniform(-0.06, 0.06)          # this jump's tempo
        for k, kv in one.items():
            keys[k] += [(t0 + s * a, v * (1.0 + rng.uniform(-0.05, 0.05))) for a, v in kv]
        flights.append((t0 + s * 0.95, t0 + s * 1.38, rng.uniform(0.6, 0.9)))
    ch = {}
    for k, kv in keys.items():
        # Jumps follow each other: keep the keys strictly increasing in time.
        kv = sorted(kv)
        xs = [kv[0]]
        for a, v in kv[1:]:
            if a > xs[-1][0] + 1e-3:
                xs.append((a, v))
        ch[k] = curve(xs, t)
    for side in "LR":
        for k in ("hip_flex", "knee", "ankle", "toe", "arm_flex", "arm_abd", "elbow"):
            ch[f"{side}_{k}"] = ch[k].copy()
        ch[f"{side}_hip_abd"] = np.full_like(t, 5.0)
        ch[f"{side}_hip_rot"] = np.full_like(t, -4.0)
        ch[f"{side}_arm_twist"] = np.full_like(t, 10.0)
    for k in ("hip_flex", "knee", "ankle", "toe", "arm_flex", "arm_abd", "elbow"):
        del ch[k]
    ch["neck_flex"] = -0.35 * ch["spine_flex"]
    ch["head_flex"] = -0.25 * ch["spine_flex"]
    ch["heading"] = np.full_like(t, rng.uniform(-25, 25))
    _add_noise(rng, ch, t, 1.0)
    contacts = np.ones((total, 2), dtype=bool)
    for a, b, _d in flights:
        contacts[(t > a) & (t < b)] = False
    return ch, contacts, flights


def wave(rng, total: int, fps: float = FPS, preroll: int = 0):
    """Standing idle (breathing, weight shifts) while one arm rises and waves, then comes down."""
    t = np.arange(total) / fps
    side = "R" if rng.uniform() < 0.7 else "L"
    other = "L" if side == "R" else "R"
    ch: dict[str, np.ndarray] = {}
    sway = np.sin(2 * np.pi * t / rng.uniform(2.6, 3.6) + rng.uniform(0, 2 * np.pi))
    for s, sign in (("L", 1.0), ("R", -1.0)):
        ch[f"{s}_hip_abd"] = 4.0 + sign * 2.6 * sway
        ch[f"{s}_hip_rot"] = np.full_like(t, -5.0)
        ch[f"{s}_knee"] = 4.0 + 3.0 * np.maximum(0.0, -sign * sway)
        ch[f"{s}_hip_flex"] = 5.0 + 1.5 * np.maximum(0.0, -sign * sway)
        ch[f"{s}_ankle"] = 1.5 * np.maximum(0.0, -sign * sway)
        ch[f"{s}_arm_abd"] = np.full_like(t, 8.0)
        ch[f"{s}_elbow"] = np.full_like(t, 12.0)
        ch[f"{s}_arm_twist"] = np.full_like(t, 5.0)
        ch[f"{s}_wrist_flex"] = np.full_like(t, 6.0)
    ch["pelvis_list"] = 2.0 * sway
    ch["spine_lat"] = -1.5 * sway
    ch["pelvis_tilt"] = np.full_like(t, 3.0)
    breath = np.sin(2 * np.pi * t / rng.uniform(3.4, 4.2))
    ch["spine_flex"] = 2.0 + 1.0 * breath
    # The waving arm: up (raise), wave at f Hz, and down again if the clip is long enough.
    dur = t[-1]
    t_up = max(preroll / fps * 0.4, 0.1) + rng.uniform(0.0, 0.3)
    up = smoothstep(t_up, t_up + 0.6, t)
    if dur - t_up > 4.5:
        t_down = dur - rng.uniform(1.2, 1.6)
        up = up * (1.0 - smoothstep(t_down, t_down + 0.7, t))
    f = rng.uniform(1.8, 2.4)
    wv = np.sin(2 * np.pi * f * (t - t_up))
    amp = rng.uniform(20, 28)
    ch[f"{side}_arm_abd"] = 8.0 + up * (rng.uniform(95, 110) - 8.0)
    ch[f"{side}_arm_flex"] = up * rng.uniform(12, 22)
    ch[f"{side}_arm_twist"] = 5.0 + up * 75.0
    ch[f"{side}_elbow"] = 12.0 + up * (rng.uniform(85, 100) - 12.0 + amp * wv)
    ch[f"{side}_wrist_dev"] = up * 14.0 * np.sin(2 * np.pi * f * (t - t_up) - 0.6)
    ch[f"{side}_clav_raise"] = up * 9.0
    ch[f"{other}_arm_flex"] = 2.0 * sway
    lean = 1.0 if side == "L" else -1.0
    ch["spine_lat"] = ch["spine_lat"] - lean * 3.0 * up
    ch["head_lat"] = lean * 4.0 * up
    ch["head_twist"] = lean * 6.0 * up + 3.0 * np.sin(2 * np.pi * t / 5.0)
    ch["head_flex"] = np.full_like(t, 2.0)
    # The performer turns the upper body towards whoever they wave at (feet planted: the legs counter-turn).
    turn = (1.0 if rng.uniform() < 0.5 else -1.0) * rng.uniform(20.0, 35.0)
    yaw = turn * smoothstep(t_up - 0.3, t_up + 0.35, t)
    if dur - t_up > 4.5:
        yaw = yaw * (1.0 - smoothstep(t_down - 0.2, t_down + 0.6, t))
    ch["pelvis_yaw"] = 0.45 * yaw
    ch["spine_twist"] = 0.55 * yaw
    ch["L_hip_rot"] = ch["L_hip_rot"] + 0.45 * yaw
    ch["R_hip_rot"] = ch["R_hip_rot"] - 0.45 * yaw
    ch["heading"] = np.full_like(t, rng.uniform(-30, 30))
    _add_noise(rng, ch, t, 1.0)
    contacts = np.ones((total, 2), dtype=bool)
    return ch, contacts


# -- the root ----------------------------------------------------------------------------------------------

def solve_root(skeleton: Skeleton, local_rot: np.ndarray, contacts: np.ndarray, fps: float,
               flights=None) -> np.ndarray:
    """Root positions (T, 3) that keep planted feet still and the soles on the floor (z = 0).

    ``contacts`` (T, 2): left/right foot planted.  Frames with no planted foot are flight: the root then
    travels at constant horizontal speed and on a ballistic arc.  ``flights`` optionally gives, per flight
    phase in order, the distance (m) the feet travel forward during it (a broad jump); otherwise the flight
    keeps the speed of the stance before it.
    """
    T = len(local_rot)
    pos, rot = forward_kinematics(skeleton, Motion(np.zeros((T, 3)), local_rot, fps))
    pts = rig.foot_points(pos, rot)                                  # (T, 2, 3, 3), root at the origin
    low_k = np.argmin(pts[..., 2], axis=2)                           # lowest sole point of each foot
    lowest = np.min(pts[..., 2].reshape(T, -1), axis=1)
    planted = np.take_along_axis(pts, low_k[:, :, None, None], axis=2)[:, :, 0]      # (T, 2, 3)

    step = np.zeros((T, 2))
    valid = np.zeros(T, dtype=bool)
    for t in range(1, T):
        both = contacts[t] & contacts[t - 1]
        if both.any():
            # The lower of two planted feet carries the weight and stays put; the other may roll off.
            d, w = [], []
            for f in np.nonzero(both)[0]:
                k = low_k[t, f]
                d.append(pts[t - 1, f, k, :2] - pts[t, f, k, :2])
                w.append(pts[t, f, k, 2])
            w = np.exp(-(np.array(w) - min(w)) / 0.004)
            step[t] = np.sum(np.array(d) * w[:, None], axis=0) / w.sum()
            valid[t] = True
    valid[0] = True
    z = -lowest

    # Flight phases: runs of frames without a valid stance step.
    runs = []
    t = 1
    while t < T:
        if not valid[t]:
            a = t
            while t < T and not valid[t]:
                t += 1
            runs.append((a, t))          # frames a .. t-1 are in flight (steps a .. t)
        else:
            t += 1
    heading_dir = None
    for i, (a, b) in enumerate(runs):
        n_steps = min(b + 1, T) - a       # steps from frame a-1 to frame b (landing)
        before = step[max(1, a - int(0.3 * fps)):a]
        v = before.mean(axis=0) if len(before) else np.zeros(2)
        total = v * n_steps
        if flights is not None and i < len(flights) and b < T:
            fwd = quat.rotate(rot[a - 1, 0], np.array([0.0, -1.0, 0.0]))[:2]
            fwd = fwd / max(np.linalg.norm(fwd), 1e-9)
            heading_dir = fwd
            rel0 = planted[a - 1].mean(axis=0)[:2]
            rel1 = planted[b].mean(axis=0)[:2]
            total = flights[i] * fwd + rel0 - rel1
        step[a:a + n_steps] = total / n_steps
        # Ballistic height between take-off (a-1) and landing (b).
        t0, t1 = a - 1, min(b, T - 1)
        tt = np.arange(t0, t1 + 1)
        z0, z1 = z[t0], z[t1] if b < T else z[t0]
        lin = z0 + (z1 - z0) * (tt - t0) / max(t1 - t0, 1)
        z[t0:t1 + 1] = lin + 0.5 * GRAVITY * (tt - t0) * (t1 - tt) / fps ** 2
    del heading_dir
    # A light smoothing of the velocity hides the switch of support from one foot to the other.
    k = np.array([0.25, 0.5, 0.25])
    for _ in range(2):
        padded = np.concatenate([step[:1], step, step[-1:]])
        step = k[0] * padded[:-2] + k[1] * padded[1:-1] + k[2] * padded[2:]
    step[0] = 0.0
    xy = np.cumsum(step, axis=0)
    root = np.zeros((T, 3))
    root[:, :2] = xy
    root[:, 2] = z
    return root


def _clear_swing_foot(skeleton: Skeleton, ch: dict, contacts: np.ndarray, local: np.ndarray, root: np.ndarray,
                      fps: float, clearance: float = 0.02) -> bool:
    """Foot-clearance fix-up: where a swinging foot would scuff the floor, lift its toes (ankle dorsiflexion)
    or, when the heel is the lowest point, the whole foot (hip flexion).  Edits ``ch``; False if nothing to do."""
    T = len(local)
    pos, rot = forward_kinematics(skeleton, Motion(root, local, fps))
    pts = rig.foot_points(pos, rot)
    changed = False
    for f, side in enumerate("LR"):
        swing = ~contacts[:, f]
        # Progress through each swing phase, 0 at toe-off and 1 at heel strike.
        prog = np.zeros(T)
        t = 0
        while t < T:
            if swing[t]:
                a = t
                while t < T and swing[t]:
                    t += 1
                n = t - a
                prog[a:t] = (np.arange(n) + 1.0) / (n + 1.0)
            else:
                t += 1
        need = np.where(swing, clearance * np.sin(np.pi * prog) ** 0.6, -1.0)
        toe_def = np.maximum(0.0, need - pts[:, f, 1:, 2].min(axis=1))
        heel_def = np.maximum(0.0, need - pts[:, f, 0, 2])
        if toe_def.max() < 1e-4 and heel_def.max() < 1e-4:
            continue
        changed = True
        kern = np.exp(-0.5 * (np.arange(-4, 5) / 1.5) ** 2)
        kern /= kern.sum()

        def spread(d):
            # widen then smooth, so the correction eases in and out instead of kinking the curve
            wide = np.max(np.stack([np.roll(d, k) for k in range(-2, 3)]), axis=0)
            return np.convolve(np.pad(wide, 4, mode="edge"), kern, mode="valid")
        ch[f"{side}_ankle"] = ch[f"{side}_ankle"] + np.degrees(spread(toe_def) * 1.3 / 0.19)
        ch[f"{side}_hip_flex"] = ch[f"{side}_hip_flex"] + np.degrees(spread(heel_def) * 1.3 / 0.35)
    return changed


def _centre(root: np.ndarray, preroll: int) -> np.ndarray:
    """Put the captured part of the path in the middle of the stage (x, y); the floor stays at z = 0."""
    seg = root[preroll:, :2]
    mid = 0.5 * (seg.min(axis=0) + seg.max(axis=0))
    out = root.copy()
    out[:, :2] -= mid
    return out


MOTIONS = ("walk", "run", "jump", "wave")


def make_clip(kind: str, skeleton: Skeleton, rng: np.random.Generator, frames: int, preroll: int,
              fps: float = FPS) -> Clip:
    total = frames + preroll
    flights = None
    if kind == "walk":
        ch, contacts = walk(rng, total, fps)
    elif kind == "run":
        ch, contacts = run(rng, total, fps)
    elif kind == "jump":
        ch, contacts, fl = jump(rng, total, fps)
        flights = [d for _a, _b, d in fl]
    elif kind == "wave":
        ch, contacts = wave(rng, total, fps, preroll)
    else:
        raise ValueError(kind)
    local = rig.pose(ch, total)
    root = solve_root(skeleton, local, contacts, fps, flights)
    if kind in ("walk", "run"):
        for _ in range(2):
            if not _clear_swing_foot(skeleton, ch, contacts, local, root, fps):
                break
            local = rig.pose(ch, total)
            root = solve_root(skeleton, local, contacts, fps, flights)
    root = _centre(root, preroll)
    return Clip(kind, Motion(root, local, fps), preroll, contacts)


# -- external motion ---------------------------------------------------------------------------------------

# The most frames a resampled motion may have (a drive's codes, like an animate performance's plan.MAX_FRAMES).
MAX_RESAMPLED_FRAMES = 2_000_000


def resample(motion: Motion, fps: float, name: str = "the motion") -> Motion:
    """The motion at ``fps`` (linear root, slerp rotations); same duration.  A Deep4DError naming ``name`` when
    that is more than :data:`MAX_RESAMPLED_FRAMES` frames (a Frame Time of 1e308 was an OverflowError)."""
    if abs(motion.fps - fps) < 1e-6 or motion.num_frames < 2:
        return Motion(motion.root_positions.copy(), motion.local_rotations.copy(), fps)
    T = motion.num_frames
    with np.errstate(over="ignore"):
        dur = (T - 1) / motion.fps
        frames = dur * fps
    if not (np.isfinite(frames) and frames < MAX_RESAMPLED_FRAMES):
        count = f"{frames:.3g}" if np.isfinite(frames) else "infinitely many"
        raise Deep4DError(f"{name}: {T:,} frames at {motion.fps:.6g} fps are {count} frames at {fps:.6g} fps, more "
                          f"than the {MAX_RESAMPLED_FRAMES:,} a drive makes")
    n = int(np.floor(frames + 1e-6)) + 1
    src = np.arange(n) * (motion.fps / fps)
    i0 = np.clip(np.floor(src).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = src - i0
    root = (1 - w)[:, None] * motion.root_positions[i0] + w[:, None] * motion.root_positions[i1]
    rots = quat.slerp(motion.local_rotations[i0], motion.local_rotations[i1], w[:, None])
    return Motion(root, rots, fps)
