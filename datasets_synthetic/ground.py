"""The ground robot of seed 001: a differential drive with 1000 Hz encoders and 200 Hz velocities.

The robot follows a planned loop with a pure-pursuit controller (50 Hz, acceleration
limited). The true motion uses :func:`semslam.core.motion.diff_drive_step` with the
true (not the nominal) wheel base. Within one control period the wheel speeds are
constant, so the 1 ms poses are exact arcs from the period's start pose.

Encoder errors: a constant per-wheel scale error, slip (a per-period multiplicative
noise on each wheel's travel) and a random walk of the counted travel; ticks are
floored to whole counts. Velocity errors: scale, bias and white noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from datasets_synthetic.planner import plan_loop, pure_pursuit_target
from datasets_synthetic.world import World
from semslam.core.motion import diff_drive_step
from semslam.core.records import EncoderTicks, VelocitySamples
from semslam.core.types import FloatArray, IntArray

NS_PER_MS = 1_000_000


@dataclass(frozen=True, slots=True)
class GroundRobotParams:
    wheel_base: float = 0.4
    metres_per_tick: float = 2 * math.pi * 0.08 / 2048
    max_speed: float = 0.8
    max_yaw_rate: float = 1.2
    max_accel: float = 0.8
    max_yaw_accel: float = 3.0
    lookahead: float = 0.5
    control_hz: float = 50.0


@dataclass(frozen=True, slots=True)
class OdometryNoise:
    wheel_base_error: float = 0.01
    scale_sigma: float = 0.005
    slip_sigma: float = 0.02
    random_walk: float = 0.0005  # metres / sqrt(s)
    velocity_scale_sigma: float = 0.01
    velocity_sigma: float = 0.01
    yaw_rate_bias_sigma: float = 0.005
    yaw_rate_sigma: float = 0.01


@dataclass(frozen=True, slots=True)
class GroundMotion:
    """The true motion at 1 kHz plus the route that produced it."""

    stamps: IntArray  # ns, one per ms
    poses: FloatArray  # (N, 3) world_from_robot
    left: FloatArray  # true per-ms wheel travel (m), row i: from stamp i-1 to i (row 0: 0)
    right: FloatArray
    linear: FloatArray  # true body speed during the period ending at each stamp
    angular: FloatArray
    route: FloatArray
    true_wheel_base: float


def drive(
    world: World,
    duration_s: float,
    rng: np.random.Generator,
    params: GroundRobotParams,
    noise: OdometryNoise,
) -> GroundMotion:
    """Plan a loop and drive it for ``duration_s`` seconds."""
    loop_len = max(15.0, min(0.45 * duration_s * params.max_speed, 250.0))
    route = plan_loop(world, rng, loop_len)
    seg = np.hypot(*np.diff(route, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    wb = params.wheel_base * (1.0 + noise.wheel_base_error * float(rng.standard_normal()))
    sub = round(1000 / params.control_hz)
    dt = sub / 1000.0
    n_ctrl = math.ceil(duration_s * params.control_hz)
    # start on the route, facing along it
    d0 = route[min(3, len(route) - 1)] - route[0]
    x, y, th = float(route[0, 0]), float(route[0, 1]), math.atan2(d0[1], d0[0])
    v = w = 0.0
    s = 0.0  # progress along the route
    total = float(cum[-1])
    reverse = False
    ctrl_pose = np.empty((n_ctrl, 3))
    ctrl_v = np.empty(n_ctrl)
    ctrl_w = np.empty(n_ctrl)
    rcur = route
    laps = 0
    for k in range(n_ctrl):
        ctrl_pose[k] = (x, y, th)
        # progress: the closest route point near the current progress
        lo = int(np.searchsorted(cum, s, side="right")) - 1
        win = slice(max(lo - 2, 0), min(lo + 12, len(rcur)))
        d = np.hypot(rcur[win, 0] - x, rcur[win, 1] - y)
        j = int(np.argmin(d)) + win.start
        s = max(s, float(cum[j]))
        if s >= total - 0.3:
            laps += 1
            reverse = not reverse
            rcur = route[::-1] if reverse else route
            seg = np.hypot(*np.diff(rcur, axis=0).T)
            cum = np.concatenate([[0.0], np.cumsum(seg)])
            s = 0.0
        tx, ty = pure_pursuit_target(rcur, cum, s, params.lookahead)
        if math.hypot(tx - x, ty - y) < 0.4 * params.lookahead:
            # a target on top of the robot (a route doubling back on itself): move it on
            s += 0.5 * params.lookahead
            tx, ty = pure_pursuit_target(rcur, cum, s, params.lookahead)
        alpha = math.atan2(ty - y, tx - x) - th
        alpha = (alpha + math.pi) % (2 * math.pi) - math.pi
        if abs(alpha) > 1.0:
            v_cmd = 0.0
            w_cmd = math.copysign(params.max_yaw_rate * 0.7, alpha)
        else:
            v_cmd = params.max_speed * (1.0 - 0.7 * abs(alpha))
            w_cmd = 2.0 * v_cmd * math.sin(alpha) / params.lookahead
            w_cmd = max(-params.max_yaw_rate, min(params.max_yaw_rate, w_cmd))
        dv = max(-params.max_accel * dt, min(params.max_accel * dt, v_cmd - v))
        dw = max(-params.max_yaw_accel * dt, min(params.max_yaw_accel * dt, w_cmd - w))
        v += dv
        w += dw
        ctrl_v[k], ctrl_w[k] = v, w
        l = (v - w * wb / 2) * dt
        r = (v + w * wb / 2) * dt
        x, y, th = (float(q) for q in diff_drive_step(np.array([x, y, th]), l, r, wb))
    # expand to 1 ms: pose at period k, sub-step j (1..sub) is the arc from ctrl_pose[k]
    lms = (ctrl_v - ctrl_w * wb / 2) / 1000.0
    rms = (ctrl_v + ctrl_w * wb / 2) / 1000.0
    steps = np.arange(1, sub + 1, dtype=np.float64)
    base = np.repeat(ctrl_pose, sub, axis=0)
    jj = np.tile(steps, n_ctrl)
    poses = diff_drive_step(base, np.repeat(lms, sub) * jj, np.repeat(rms, sub) * jj, wb)
    poses = np.concatenate([ctrl_pose[:1], poses])
    n = poses.shape[0]
    n_keep = round(duration_s * 1000) + 1
    poses = poses[: min(n, n_keep)]
    n = poses.shape[0]
    left = np.concatenate([[0.0], np.repeat(lms, sub)])[:n]
    right = np.concatenate([[0.0], np.repeat(rms, sub)])[:n]
    lin = np.concatenate([[0.0], np.repeat(ctrl_v, sub)])[:n]
    ang = np.concatenate([[0.0], np.repeat(ctrl_w, sub)])[:n]
    stamps = np.arange(n, dtype=np.int64) * NS_PER_MS
    return GroundMotion(stamps, poses, left, right, lin, ang, route, wb)


def encoder_ticks(
    motion: GroundMotion,
    rng: np.random.Generator,
    params: GroundRobotParams,
    noise: OdometryNoise,
    rate_hz: float = 1000.0,
) -> EncoderTicks:
    """Cumulative tick counts sampled at ``rate_hz`` (a divisor of 1000)."""
    n = motion.stamps.shape[0]
    sub = round(1000 / params.control_hz)
    n_periods = (n + sub - 1) // sub
    out = []
    for travel in (motion.left, motion.right):
        scale = 1.0 + noise.scale_sigma * float(rng.standard_normal())
        slip = 1.0 + noise.slip_sigma * np.repeat(rng.standard_normal(n_periods), sub)[:n]
        walk = np.cumsum(rng.standard_normal(n)) * noise.random_walk * math.sqrt(1e-3)
        measured = np.cumsum(travel * scale * slip) + walk
        out.append(np.floor(measured / params.metres_per_tick).astype(np.int64))
    step = round(1000 / rate_hz)
    idx = np.arange(0, n, step)
    return EncoderTicks(
        motion.stamps[idx], out[0][idx], out[1][idx], params.metres_per_tick, params.wheel_base
    )


def velocity_samples(
    motion: GroundMotion, rng: np.random.Generator, noise: OdometryNoise, rate_hz: float = 200.0
) -> VelocitySamples:
    step = round(1000 / rate_hz)
    idx = np.arange(0, motion.stamps.shape[0], step)
    m = idx.shape[0]
    scale = 1.0 + noise.velocity_scale_sigma * float(rng.standard_normal())
    bias = noise.yaw_rate_bias_sigma * float(rng.standard_normal())
    lin = motion.linear[idx] * scale + noise.velocity_sigma * rng.standard_normal(m)
    ang = motion.angular[idx] + bias + noise.yaw_rate_sigma * rng.standard_normal(m)
    return VelocitySamples(motion.stamps[idx], lin, ang)
