"""Plain per-step implementations of both labelers: the definitions, written as loops over steps.

They exist to show the vectorized code is right (tests compare the two) and to measure its speed-up
(benchmarks/motion_speed.py). Never used on the library path. Input: one validated episode [T, 7].
"""

from __future__ import annotations

import numpy as np

from motionvla_jax.motion.adaptive import adaptive_plan
from motionvla_jax.motion.config import AdaptiveConfig, FixedConfig
from motionvla_jax.motion.normalize import normalize_pose


def _window(t: int, w: int, steps: int, direction: str) -> range:
    return range(t, min(t + w, steps)) if direction == "forward" else range(max(0, t - w + 1), t + 1)


def _group_sq(d) -> list:
    """Squared group sizes in float32, in the vectorized code's order: (x^2 + y^2) + z^2, roll^2, pitch^2, yaw^2."""
    return [(d[0] * d[0] + d[1] * d[1]) + d[2] * d[2], d[3] * d[3], d[4] * d[4], d[5] * d[5]]


def _sign(x: float) -> int:
    return 1 if x > 0 else (-1 if x < 0 else 0)


def adaptive_reference(actions: np.ndarray, fps: float, q01, q99, config: AdaptiveConfig) -> np.ndarray:
    """int8 [T, 6] codes, one step at a time, in the same float32 arithmetic as the vectorized code.

    Window sums are added in float64 here and by doubling in float32 there: on inputs whose sums are exact in
    float32 (the equality tests use multiples of 1/8) both give the same bits.
    """
    steps = len(actions)
    cfg, direction = config, config.direction
    plan = adaptive_plan(cfg, fps, q01, q99)
    f32 = np.float32
    u = normalize_pose(np.asarray(actions)[:, :6], q01, q99, cfg.normalization, cfg.clip, dtype=f32)
    speed2 = [_group_sq(u[s]) for s in range(steps)]
    w_fast, w_mid, w_slow = plan.w_fast, plan.w_mid, plan.w_slow

    def window_sum(x: np.ndarray, t: int, w: int) -> list:
        idx = _window(t, w, steps, direction)
        return [f32(sum(float(x[s, i]) for s in idx)) for i in range(6)]

    def disp(t: int, w: int) -> list:
        scale = plan.span(w) / f32(len(_window(t, w, steps, direction)))
        return [v * scale for v in window_sum(u, t, w)]

    def moved(s: int, g: int, floor2) -> bool:
        """Group g moved faster than the floor at step s or at one of the `gap` steps before it."""
        return any(speed2[j][g] > floor2[g] for j in range(max(0, s - plan.gap), s + 1))

    def fired(t: int, w: int, gate2, floor2) -> list[bool]:
        n2 = _group_sq(disp(t, w))
        idx = _window(t, w, steps, direction)
        return [bool(n2[g] > gate2[g]) and (floor2 is None or all(moved(s, g, floor2) for s in idx))
                for g in range(4)]

    fast = [fired(t, w_fast, plan.gate2_fast, None) for t in range(steps)]
    mid = [fired(t, w_mid, plan.gate2_mid, [f32(0.0)] * 4) for t in range(steps)]
    slow = [fired(t, w_slow, plan.gate2_slow, plan.floor2) for t in range(steps)]

    def l1(d) -> list:
        """L1 group sizes in float32: (|x| + |y|) + |z|, |roll|, |pitch|, |yaw|."""
        a = [abs(v) for v in d]
        return [(a[0] + a[1]) + a[2], a[3], a[4], a[5]]

    def raw_sum(t: int, w: int) -> list:
        """Forward window sum of u over t .. t+w-1 (the drift test is forward in both directions)."""
        return [f32(sum(float(u[s, i]) for s in range(t, min(t + w, steps)))) for i in range(6)]

    def drift_fired(t: int) -> list[bool]:
        """The drift window t .. t+w_d-1 (wholly inside the episode) moves, per group: far, steady and straight."""
        w, wm = plan.w_drift, plan.w_mid
        if not w or t < 0 or t + w > steps:
            return [False] * 4
        net = raw_sum(t, w)
        far = _group_sq([v * (plan.span(w) / f32(w)) for v in net])  # squared sizes of the displacement
        subs = [raw_sum(s, wm) for s in range(t, t + w - wm + 1)]  # the mid windows inside
        sub2 = [_group_sq([v * (plan.span(wm) / f32(wm)) for v in m]) for m in subs]
        path = [f32(sum(float(l1(m)[g]) for m in subs)) for g in range(4)]  # L1 path of the raw mid-window sums
        net1 = l1(net)
        return [bool(far[g] > plan.gate2_drift[g]) and all(q[g] >= far[g] * plan.steady2 for q in sub2)
                and bool(net1[g] * plan.straight_net >= path[g] * plan.straight_path) for g in range(4)]

    def nearest(flags: list[list[bool]], s: int, g: int, w: int) -> int | None:
        """Start (forward) or end (backward) of the nearest window that fired and spans step s."""
        candidates = range(s, max(s - w, -1), -1) if direction == "forward" else range(s, min(s + w, steps))
        for t in candidates:
            if flags[t][g]:
                return t
        return None

    codes = np.zeros((steps, 6), dtype=np.int8)
    group_of = [0, 0, 0, 1, 2, 3]
    for s in range(steps):
        chosen = [f32(0.0)] * 6
        for g in range(4):
            d = None
            if fast[s][g]:
                d = disp(s, w_fast)
            else:
                for flags, w in ((mid, w_mid), (slow, w_slow)):
                    t = nearest(flags, s, g, w) if cfg.extend else (s if flags[s][g] else None)
                    if t is not None:
                        d = disp(t, w)
                        break
            if d is None and plan.w_drift:  # the drift window whose centre is s
                t = s - plan.w_drift // 2
                if drift_fired(t)[g]:
                    d = [v * (plan.span(plan.w_drift) / f32(plan.w_drift)) for v in raw_sum(t, plan.w_drift)]
            if d is not None:
                for i in range(6):
                    if group_of[i] == g:
                        chosen[i] = d[i]
        # Eq. 1: T_i(t) = T_base_i + beta * mean |u_i| over the tau window, as (sum * (beta / n)) + T_base_i.
        tau_n = f32(len(_window(s, plan.tau, steps, direction)))
        abs_sum = [f32(v) for v in window_sum(np.abs(u), s, plan.tau)]
        pos2 = _group_sq(chosen)[0]
        sign = [0] * 6
        for i in range(6):
            thr = abs_sum[i] * (plan.beta / tau_n) + plan.base[i]
            share = i >= 3 or chosen[i] * chosen[i] >= plan.share2 * pos2
            sign[i] = (1 if chosen[i] > thr else -1 if chosen[i] < -thr else 0) if share else 0
        codes[s, :3] = sign[:3]
        codes[s, 3] = sign[3] if sign[3] != 0 else sign[4]
        codes[s, 4] = sign[5]
        g_now = float(actions[s, 6])
        if direction == "forward":
            ahead, behind = min(s + plan.w_grip, steps - 1), max(s - plan.w_grip_behind, 0)
            change = float(actions[ahead, 6]) - float(actions[behind, 6])
        else:
            change = g_now - float(actions[max(s - plan.w_grip, 0), 6])
        codes[s, 5] = _sign(change) if abs(change) > cfg.gripper_threshold else 0

    # Majority vote: each pose word takes the value more than half of the steps s - h .. s + h hold, if any.
    h = plan.half
    raw = codes.copy()
    for s in range(steps if h else 0):
        span = range(max(0, s - h), min(steps, s + h + 1))
        for k in range(5):
            votes = [int(raw[j, k]) for j in span]
            for value in (-1, 0, 1):
                if 2 * votes.count(value) > len(votes):
                    codes[s, k] = value
    m = plan.min_run
    if m > 1:  # a run shorter than m continues the nearest long moving run before it, else the one after it
        raw = codes[:, :5].copy()
        runs, s = [], 0  # (start, end) of the runs of identical pose words
        for t in range(1, steps + 1):
            if t == steps or any(raw[t] != raw[t - 1]):
                runs.append((s, t))
                s = t
        # a rest at either end of the episode continues the rest before or after it: it counts as long
        is_long = [e - b >= m or (r in (0, len(runs) - 1) and not any(raw[b] != 0)) for r, (b, e) in enumerate(runs)]
        for r, (b, e) in enumerate(runs):
            if is_long[r]:
                continue
            before = next((q for q in range(r - 1, -1, -1) if is_long[q]), None)
            after = next((q for q in range(r + 1, len(runs)) if is_long[q]), None)
            for q in (before, after):
                if q is not None and any(raw[runs[q][0]] != 0):
                    codes[b:e, :5] = raw[runs[q][0]]
                    break
    if cfg.stroke_words:  # each stroke's move words from its net motion
        t = 0
        while t < steps:
            if not any(codes[t, :3] != 0):
                t += 1
                continue
            end = t + 1  # the stroke goes on while the next step shares an axis and sign and opposes none
            while end < steps and any(codes[end, i] * codes[end - 1, i] > 0 for i in range(3)) \
                    and not any(codes[end, i] * codes[end - 1, i] < 0 for i in range(3)):
                end += 1
            net = [f32(sum(float(u[j, i]) for j in range(t, end))) for i in range(3)]
            sq = [v * v for v in net]
            norm2 = (sq[0] + sq[1]) + sq[2]
            for i in range(3):
                codes[t:end, i] = _sign(float(net[i])) if sq[i] >= plan.share2 * norm2 else 0
            t = end
    if plan.delay:
        voted = codes[:, :5].copy()
        for s in range(steps):
            codes[s, :5] = voted[s - plan.delay] if s >= plan.delay else 0
    if cfg.continue_last and steps >= 2:
        codes[steps - 1] = codes[steps - 2]
    if cfg.rotation_config is not None:  # tilt and rotate from the rotation config's own labelling
        codes[:, 3:5] = adaptive_reference(actions, fps, q01, q99, cfg.rotation_config)[:, 3:5]
    return codes


def fixed_reference(actions: np.ndarray, config: FixedConfig) -> np.ndarray:
    """int8 [T, 6] codes of the ECoT-style baseline, one step at a time."""
    steps = len(actions)
    theta, look = config.threshold, config.lookahead
    codes = np.zeros((steps, 6), dtype=np.int8)
    for t in range(steps):
        delta = [0.0] * 6
        for s in range(t, min(t + look, steps)):
            for i in range(6):
                delta[i] += float(actions[s, i])
        l1 = abs(delta[0]) + abs(delta[1]) + abs(delta[2])
        cap = config.l1_cap * theta
        if l1 > cap:
            for i in range(3):
                delta[i] *= cap / l1
        for i in range(3, 6):
            delta[i] /= config.angle_divisor
        sign = [1 if d > theta else (-1 if d < -theta else 0) for d in delta]
        codes[t, :3] = sign[:3]
        codes[t, 3] = sign[3] if sign[3] != 0 else sign[4]
        codes[t, 4] = sign[5]
        change = float(actions[min(t + look, steps - 1), 6]) - float(actions[t, 6])
        g_theta = config.effective_gripper_threshold
        codes[t, 5] = 1 if change > g_theta else (-1 if change < -g_theta else 0)
    if config.repeat_last and steps >= 2:
        codes[steps - 1] = codes[steps - 2]
    return codes
