"""The paper's labeler, vectorized over padded batches: fast/mid/slow windows (eqs. 2-5) decide *whether*
the arm moves, adaptive per-dimension thresholds (eq. 1) decide *which* words fire, and a majority vote over
a short span smooths each pose word; see docs/motion.md.

Groups: the position (eqs. 2-5 threshold its 3-D norm with the predefined T = move_threshold) and roll, pitch,
yaw (each a 1-D group with T = angle_threshold). With u the normalized actions, W_X = w_X / fps seconds:
  D_X(t)  = W_X * mean_{window X of t} u       displacement in normalized seconds (truncated windows keep
                                                their mean, so the last step is judged by its own action)
  M_f     = |D_f| > 2 T
  M_m     = |D_m| > T  and  min_{window m} |u_g| > 0
  M_s     = |D_s| > T  and  min_{window s} |u_g| > T / (2 W_s)
A mid or slow window that fires moved at each of its steps and labels all of them (`extend`); a step takes the
displacement of the fast window if it fired, else of the nearest mid window, else of the nearest slow window,
else (extension, `drift_s`) of the drift window centred on it, which fires for a slow move that is far enough,
steady and straight (G_s: the slow window's gate, its speed floor included):
  M_d     = |D_d| > share * G_s W_d / W_s  and  min_{mid windows in d} |D_m| >= steady (W_m / W_d) |D_d|
            and  L1(D_d) >= straight * (W_d / W_m) * mean_{mid windows in d} L1(D_m).
Dimension i then gets its word when |D_i| > T_i(t) = T_base_i + beta * mean_{tau window} |u_i| (eq. 1), and a
position axis also needs at least `axis_share` of the displacement norm. Last, each of x, y, z, tilt and
rotate takes the value that more than half of the steps t - h .. t + h carry, if one does.

How it is fast (docs/motion.md, "Speed"): the batch is labelled in chunks of episodes laid end to end in flat
[K, N] float32 planes (one row per dimension or group) with zero steps between episodes, so every temporary
stays in the L2 cache, every operation runs along long contiguous rows, every window is a few shifted SIMD
passes (`SlidingWindows`), and one gather picks each step's displacement. Norms are compared
squared. `AdaptivePlan` holds every float32 constant, and the per-step reference in reference.py does the same
float32 operations with them, so the two agree bit for bit wherever the window sums are exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from motionvla_jax.motion.config import AdaptiveConfig, half_width_steps, window_steps
from motionvla_jax.motion.fixed import repeat_last_code
from motionvla_jax.motion.normalize import pose_scale
from motionvla_jax.motion.windows import SlidingWindows, shift_steps

# Dimension -> group: x, y, z share the position group 0; roll, pitch, yaw are groups 1, 2, 3.
DIM_GROUP = [0, 0, 0, 1, 2, 3]
F32 = np.float32
# Steps (with padding) per chunk: the big [6, N] float32 temporaries (190 KB each) stay near the 2 MB L2 cache;
# 4096 is slower (about 0.35 ms of Python per chunk), 16384 measured the same as 8192 within noise.
CHUNK_STEPS = 1 << 13
# Reach of a padding step: its windows count as full (their values are never used).
_FAR = 1 << 20


@dataclass(frozen=True)
class AdaptivePlan:
    """Window lengths in steps and every constant in float32, for one config, control rate and statistics."""

    fps: float
    w_fast: int
    w_mid: int
    w_slow: int
    tau: int
    w_grip: int
    w_grip_behind: int  # forward only: g[min(t + w_grip, L-1)] - g[max(t - w_grip_behind, 0)]
    half: int  # majority vote over t - half .. t + half; 0 = off
    gap: int  # a group moves at s when it moved at any of s - gap .. s (the every-step tests)
    delay: int  # pose words of t are computed at t - delay
    slope: np.ndarray  # [6] u = x * slope - offset
    offset: np.ndarray
    gate2_fast: np.ndarray  # [4] (2 T_g)^2: the fast window fires above it
    gate2_mid: np.ndarray  # [4] T_g^2 (or the speed floor's displacement over W_m, if larger): mid window
    gate2_slow: np.ndarray  # [4] the same for the slow window
    floor2: np.ndarray  # [4] (gate_slow / (2 W_s))^2: every step of a firing slow window is faster
    base: np.ndarray  # [6] T_base_i of eq. 1
    beta: np.float32
    share2: np.float32  # axis_share^2
    w_drift: int = 0  # drift window (0 = off); it marks the step w_drift // 2 after its start
    gate2_drift: np.ndarray | None = None  # [4] (drift_share * gate_slow * W_d / W_s)^2
    steady2: np.float32 = F32(0.0)  # (drift_steady * w_mid / w_drift)^2: |S_m|^2 >= steady2 * |S_d|^2
    straight_net: np.float32 = F32(0.0)  # L1(S_d) * straight_net >= path * straight_path (path: sum of L1(S_m))
    straight_path: np.float32 = F32(0.0)
    min_run: int = 0  # pose-word runs shorter than this join a neighbouring segment (0 or 1 = off)

    def span(self, w: int) -> np.float32:
        """W = w / fps: a window's length in seconds."""
        return F32(w / self.fps)

    @property
    def pad(self) -> int:
        """Zero rows between episodes in a chunk: no window reaches from one episode into the next."""
        return max(self.w_slow, self.tau, 2 * self.half + 1, self.gap + 1, self.delay + 1, self.w_drift,
                   self.min_run)


def adaptive_plan(config: AdaptiveConfig, fps: float, q01: np.ndarray, q99: np.ndarray) -> AdaptivePlan:
    w_fast, w_mid, w_slow = (window_steps(s, fps) for s in (config.fast_s, config.mid_s, config.slow_s))
    slope, offset = pose_scale(q01, q99, config.normalization, F32)
    gate = np.array((config.move_threshold,) + (config.angle_threshold,) * 3)
    # Physical speed floors (state input in metres and radians): a window must also cover floor * W of the
    # group's own units, i.e. floor * W * slope / fps in normalized seconds (D = W * mean(x) * slope).
    floor = np.array((config.move_floor or 0.0,) + (config.angle_floor or 0.0,) * 3)
    unit = np.array((float(np.max(slope[:3])),) + tuple(float(v) for v in slope[3:6])) / fps

    def floored(w: int) -> np.ndarray:
        return np.maximum(gate, floor * (w / fps) * unit)

    gate_fast, gate_mid, gate_slow = 2.0 * floored(w_fast), floored(w_mid), floored(w_slow)
    w_drift = window_steps(config.drift_s, fps) if config.drift_s > 0 else 0
    drift = {}
    if w_drift:
        n_sub = w_drift - w_mid + 1  # mid windows inside the drift window
        gate_drift = config.drift_share * gate_slow * (w_drift / w_slow)  # a share of the slow gate's speed
        drift = dict(w_drift=w_drift, gate2_drift=(gate_drift ** 2).astype(F32),
                     steady2=F32((config.drift_steady * w_mid / w_drift) ** 2),
                     straight_net=F32(n_sub * w_mid), straight_path=F32(config.drift_straight * w_drift))
    return AdaptivePlan(**drift,
        fps=fps, w_fast=w_fast, w_mid=w_mid, w_slow=w_slow, tau=window_steps(config.tau_s, fps),
        w_grip=window_steps(config.gripper_s, fps), w_grip_behind=half_width_steps(config.gripper_behind_s, fps),
        half=half_width_steps(config.smooth_s, fps), gap=half_width_steps(config.gap_s, fps),
        delay=half_width_steps(config.delay_s, fps), min_run=half_width_steps(config.min_segment_s, fps),
        slope=slope, offset=offset, gate2_fast=(gate_fast ** 2).astype(F32), gate2_mid=(gate_mid ** 2).astype(F32),
        gate2_slow=(gate_slow ** 2).astype(F32), floor2=((gate_slow / (2.0 * w_slow / fps)) ** 2).astype(F32),
        base=np.asarray(config.axis_thresholds, F32),
        beta=F32(config.beta), share2=F32(config.axis_share ** 2))


def group_sq(d: np.ndarray, out: np.ndarray, sq: np.ndarray | None = None) -> np.ndarray:
    """Pose planes d [6, N] -> out [4, N] squared group sizes: |xyz|^2 = (x^2 + y^2) + z^2, roll^2, pitch^2, yaw^2.
    sq: optional [6, N] buffer for d * d."""
    sq = np.multiply(d, d, out=sq)
    np.add(sq[0], sq[1], out=out[0])
    out[0] += sq[2]
    out[1:] = sq[3:]
    return out


def adaptive_codes(actions: np.ndarray, lengths: np.ndarray, fps: float, q01: np.ndarray, q99: np.ndarray,
                   config: AdaptiveConfig) -> np.ndarray:
    """int8 [B, T, 6] codes of padded actions [B, T, 7] (already validated); steps past a length get zeros."""
    batch, steps = actions.shape[:2]
    plan = adaptive_plan(config, fps, q01, q99)
    codes = np.empty((batch, steps, 6), dtype=np.int8)
    per_chunk = max(1, CHUNK_STEPS // (steps + plan.pad))
    scratch = _Scratch()
    lengths = lengths.astype(np.int32)
    with np.errstate(invalid="ignore", over="ignore"):  # NaN/inf padding past a length is allowed
        for b0 in range(0, batch, per_chunk):  # a loop over chunks of episodes, not over steps
            b1 = min(batch, b0 + per_chunk)
            _label_chunk(actions[b0:b1], lengths[b0:b1], plan, config, codes[b0:b1], scratch)
    if config.rotation_config is not None:  # tilt and rotate from the rotation config's own labelling
        codes[..., 3:5] = adaptive_codes(actions, lengths, fps, q01, q99, config.rotation_config)[..., 3:5]
    return codes


class _Scratch:
    """Large buffers shared by the chunks of one call: a fresh large array costs page faults every time."""

    def __init__(self) -> None:
        self._flat: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype, fill=None) -> np.ndarray:
        size = math.prod(shape)
        buf = self._flat.get(name)
        if buf is None or buf.size < size or buf.dtype != dtype:
            buf = self._flat[name] = np.empty(size, dtype=dtype)
        view = buf[:size].reshape(shape)
        if fill is not None:
            view.fill(fill)
        return view

    def windows(self, name: str, x: np.ndarray, op) -> SlidingWindows:
        """`SlidingWindows` whose blocks live in this scratch under `name`."""
        return SlidingWindows(x, op, lambda key, like: self.get(name + key, like.shape, like.dtype))


def _label_chunk(x: np.ndarray, lengths: np.ndarray, plan: AdaptivePlan, config: AdaptiveConfig,
                 out: np.ndarray, scratch: _Scratch) -> None:
    """Codes of the episodes x [nb, T, 7] into out [nb, T, 6]. Episodes lie end to end along the steps axis of
    [K, N] planes, each followed by `plan.pad` zero steps (and N starts with them)."""
    nb, steps = x.shape[:2]
    pad, width = plan.pad, steps + plan.pad
    total = pad + nb * width
    forward = config.direction == "forward"
    short = np.flatnonzero(lengths < steps)

    def body(planes: np.ndarray) -> np.ndarray:
        """The [..., nb, T] view of the steps of planes [..., N] that belong to episodes."""
        return planes[..., pad:].reshape(planes.shape[:-1] + (nb, width))[..., :steps]

    # Where each step sits: real or not, and how many real steps its windows hold (reach, capped per window).
    t = np.arange(steps, dtype=np.int32)
    remaining = lengths[:, None] - t
    valid = scratch.get("valid", (total,), bool, fill=False)
    np.greater(remaining, 0, out=body(valid))
    outside = ~valid
    reach = scratch.get("reach", (total,), F32, fill=_FAR)
    if forward:
        np.maximum(remaining, 1, out=body(reach), casting="unsafe")
    else:
        body(reach)[...] = t + 1

    u = scratch.get("u", (6, total), F32, fill=0.0)
    pose = body(u)
    np.copyto(pose, x[..., :6].transpose(2, 0, 1), casting="unsafe")  # float64 input is rounded to float32 first
    pose *= plan.slope[:, None, None]
    if config.normalization == "affine":
        pose -= plan.offset[:, None, None]
    np.clip(pose, -config.clip, config.clip, out=pose)
    for j in short:
        pose[:, j, lengths[j]:] = 0.0

    def backward_shift(window: np.ndarray, w: int, fill) -> np.ndarray:
        """Forward windows start at t; a backward window of t is the forward one of t - w + 1."""
        return window if forward else shift_steps(window, w - 1, fill)

    # Displacements of a zero step and of the (drift,) slow, mid and fast windows side by side (in rising
    # priority): displacement column 1 + k * total + t is block k's at step t, and one gather picks each step's.
    windows = (plan.w_slow, plan.w_mid, plan.w_fast)
    gates = (plan.gate2_slow, plan.gate2_mid, plan.gate2_fast)
    first = 1 if plan.w_drift else 0  # block of the slow window
    blocks = first + 3
    sums = scratch.windows("u", u, np.add)
    disp = scratch.get("disp", (6, 1 + blocks * total), F32)
    disp[:, 0] = 0.0
    group = np.empty((4, total), dtype=F32)
    fired = []
    mid2 = None  # the drift window's steadiness test reuses the mid windows' squared group sizes
    for k, (w, gate2) in enumerate(zip(windows, gates)):
        d = disp[:, 1 + (first + k) * total:1 + (first + k + 1) * total]
        np.multiply(backward_shift(sums.window(w), w, 0.0), plan.span(w) / np.minimum(reach, F32(w)), out=d)
        size2 = group_sq(d, group, scratch.get("sq", d.shape, F32))
        if k == 1 and plan.w_drift:
            mid2 = size2.copy() if forward else group_sq(sums.window(w) * (plan.span(w) / F32(w)),
                                                            np.empty_like(group), scratch.get("sq", d.shape, F32))
        m = size2 > gate2[:, None]
        m &= valid
        fired.append(m)
    speed2 = group_sq(u, group, scratch.get("sq", u.shape, F32))
    for k, floor2 in ((0, plan.floor2), (1, np.zeros(4, F32))):
        steady = speed2 > floor2[:, None]
        if plan.gap:  # moved at any of s - gap .. s (padding steps never move, so nothing leaks across episodes)
            steady = shift_steps(SlidingWindows(steady, np.logical_or).window(plan.gap + 1), plan.gap, False)
        steady |= outside  # steps past the end do not stop a truncated window
        fired[k] &= backward_shift(SlidingWindows(steady, np.logical_and).window(windows[k]), windows[k], False)

    # Which column each (group, step) uses: the largest of its candidates, 0 (the zero step) when none.
    # Candidate of window k: its own column if it fired; with `extend`, for mid and slow, the column of the
    # nearest firing window that spans the step. Columns grow with the step, so "latest" is a sliding max.
    column_type = np.int16 if 1 + blocks * total < (1 << 15) else np.int32
    step = np.arange(total, dtype=column_type)
    pick = np.zeros((4, total), dtype=column_type)
    if plan.w_drift:
        drift = _drift_fired(sums, mid2, remaining, body, plan, scratch, disp[:, 1:1 + total])
        np.maximum(pick, shift_steps(drift * (step + column_type(1)), plan.w_drift // 2, 0), out=pick)
    for k, w in enumerate(windows):
        column = fired[k] * (step + column_type(1 + (first + k) * total))  # 0 where it did not fire
        if k < 2 and config.extend:
            if forward:  # the latest firing window that starts in t - w + 1 .. t
                column = shift_steps(SlidingWindows(column, np.maximum).window(w), w - 1, 0)
            else:  # the earliest firing window that ends in t .. t + w - 1 (0 stands for "none": lift it)
                none = np.iinfo(column_type).max
                column[column == 0] = none
                column = SlidingWindows(column, np.minimum).window(w)
                column = column * (column != none)
        np.maximum(pick, column, out=pick)
    chosen = scratch.get("chosen", (6, total), F32)
    for i, g in enumerate(DIM_GROUP):
        np.take(disp[i], pick[g], out=chosen[i])

    # Eq. 1 per dimension; thresholds are >= 0, so a step whose group does not move (chosen 0) gets no word.
    tau = plan.tau
    magnitude = np.abs(u, out=scratch.get("abs", u.shape, F32))
    thr = np.multiply(backward_shift(scratch.windows("abs", magnitude, np.add).window(tau), tau, 0.0),
                      plan.beta / np.minimum(reach, F32(tau)), out=scratch.get("thr", u.shape, F32))
    thr += plan.base[:, None]
    up = chosen > thr
    np.negative(thr, out=thr)
    down = chosen < thr
    csq = np.multiply(chosen, chosen, out=scratch.get("sq", chosen.shape, F32))
    share = csq[:3] >= plan.share2 * ((csq[0] + csq[1]) + csq[2])
    up[:3] &= share
    down[:3] &= share
    sign = up.view(np.int8) - down.view(np.int8)

    code = np.empty((6, total), dtype=np.int8)
    code[:3] = sign[:3]
    np.multiply(sign[4], sign[3] == 0, out=code[3])  # tilt: roll, else pitch
    code[3] += sign[3]
    code[4] = sign[5]
    words = code[:5]
    words *= valid  # steps past the end carry no word and no vote
    if plan.half:
        _majority(words, plan.half, remaining, body)
    if plan.min_run > 1:  # padding (stop, at least min_run long) keeps runs from reaching across episodes
        words *= valid  # (the vote may have written into the padding)
        absorb_short_runs(words, plan.min_run)
    if config.stroke_words:
        words *= valid
        name_strokes(words, u, plan.share2)
    if plan.delay:  # with zero words on the padding before each episode, the first `delay` steps become stop
        words *= valid  # (the vote may have written into the padding)
        words[...] = shift_steps(words, plan.delay, 0)
        words *= valid

    # Gripper: the change of the command over the look-ahead, in the input's precision (float64 at most).
    grip = x[..., 6].astype(np.float64)
    w = plan.w_grip
    edge = np.empty((nb, steps + w))
    if forward:  # g[min(t + w, L - 1)] - g[max(t - wb, 0)]
        edge[:, :steps] = grip
        last = grip[np.arange(nb), lengths - 1]
        edge[:, steps:] = last[:, None]
        for j in short:
            edge[j, lengths[j]:] = last[j]
        wb = plan.w_grip_behind
        if wb:
            behind = np.empty((nb, steps))
            behind[:, wb:] = grip[:, :max(steps - wb, 0)]
            behind[:, :wb] = grip[:, :1]
            change = edge[:, w:] - behind
        else:
            change = edge[:, w:] - grip
    else:  # g[t] - g[max(t - w, 0)]
        edge[:, w:] = grip
        edge[:, :w] = grip[:, :1]
        change = grip - edge[:, :steps]
    g = config.gripper_threshold
    np.subtract((change > g).view(np.int8), (change < -g).view(np.int8), out=body(code)[5])

    planes = body(code)
    for i in range(6):  # six strided column writes are faster than one transposing copy of int8
        out[..., i] = planes[i]
    for j in short:
        out[j, lengths[j]:] = 0
    if config.continue_last:
        repeat_last_code(out, lengths)


def _l1_groups(x: np.ndarray, out: np.ndarray, scratch: _Scratch) -> np.ndarray:
    """Pose planes x [6, N] -> out [4, N] L1 group sizes: (|x| + |y|) + |z|, |roll|, |pitch|, |yaw|."""
    a = np.abs(x, out=scratch.get("sq", x.shape, F32))
    np.add(a[0], a[1], out=out[0])
    out[0] += a[2]
    out[1:] = a[3:]
    return out


def _drift_fired(sums: SlidingWindows, mid2: np.ndarray, remaining: np.ndarray, body, plan: AdaptivePlan,
                 scratch: _Scratch, d: np.ndarray) -> np.ndarray:
    """[4, N] bool: the drift window starting at t (forward, whatever the direction: it marks its centre) fires
    for each group; writes its displacements into d [6, N]. The window must lie wholly inside the episode.
    mid2 [4, N]: squared group sizes of the forward mid windows' displacements."""
    total = d.shape[1]
    w, wm = plan.w_drift, plan.w_mid
    s_d = sums.window(w)
    np.multiply(s_d, plan.span(w) / F32(w), out=d)
    size2 = group_sq(d, scratch.get("drift2", (4, total), F32), scratch.get("sq", d.shape, F32))
    fired = size2 > plan.gate2_drift[:, None]  # far enough
    full = scratch.get("full", (total,), bool, fill=False)
    np.greater_equal(remaining, w, out=body(full))
    fired &= full  # (remaining >= w: a real step)
    n_sub = w - wm + 1  # the mid windows inside
    size2 *= plan.steady2
    fired &= scratch.windows("mid2", mid2, np.minimum).window(n_sub) >= size2  # steady
    path = scratch.windows("l1", _l1_groups(sums.window(wm), scratch.get("l1", (4, total), F32), scratch),
                           np.add).window(n_sub)
    net = _l1_groups(s_d, scratch.get("net1", (4, total), F32), scratch)
    net *= plan.straight_net
    fired &= net >= path * plan.straight_path  # straight
    return fired


def absorb_short_runs(words: np.ndarray, min_run: int) -> None:
    """In place: runs of identical columns of words [5, N] shorter than min_run take the words of the nearest run of
    at least min_run before them if that one moves (has a word), else of the nearest such run after them if that
    one moves; otherwise they stay. Runs and their neighbours are those of the input (one pass, no cascade)."""
    total = words.shape[1]
    starts = np.flatnonzero(np.any(words[:, 1:] != words[:, :-1], axis=0))
    starts += 1
    starts = np.concatenate([[0], starts])
    runs = len(starts)
    sizes = np.diff(np.append(starts, total))
    long = sizes >= min_run
    if long.all():
        return
    index = np.arange(runs)
    moving = np.any(words[:, starts] != 0, axis=0) & long
    before = np.maximum.accumulate(np.where(long, index, -1))  # the nearest long run at or before each run
    after = np.minimum.accumulate(np.where(long, index, runs)[::-1])[::-1]  # at or after
    source = index.copy()
    use = ~long & (after < runs) & moving[np.minimum(after, runs - 1)]
    source[use] = after[use]
    use = ~long & (before >= 0) & moving[np.maximum(before, 0)]  # the run before wins
    source[use] = before[use]
    moved = np.flatnonzero(source != index)
    if not len(moved):
        return
    lens = sizes[moved]  # the steps of the runs that change, and the first step of the run each copies
    dst = np.repeat(starts[moved] - np.concatenate([[0], np.cumsum(lens)[:-1]]), lens) + np.arange(lens.sum())
    words[:, dst] = words[:, np.repeat(starts[source[moved]], lens)]


def name_strokes(words: np.ndarray, u: np.ndarray, share2: np.float32) -> None:
    """In place: the move words (rows 0-2 of words [5, N]) of each stroke become those of its net motion, the sum of
    u [6, N] over its steps: axis i where u_i^2 >= share2 * |u_xyz|^2, with its sign. A stroke is a maximal run of
    steps with a move word whose words share an axis and sign with the step before and oppose none of its axes."""
    move = words[:3]
    total = move.shape[1]
    product = move[:, 1:] * move[:, :-1]  # int8: -1 opposed, +1 shared, 0 otherwise
    joined = np.any(product > 0, axis=0)
    joined &= ~np.any(product < 0, axis=0)  # step t + 1 continues the stroke of step t
    moving = np.any(move != 0, axis=0)
    first = moving.copy()
    first[1:] &= ~joined  # a moving step that does not continue the one before starts a stroke
    starts = np.flatnonzero(first)
    if not len(starts):
        return
    stroke = np.cumsum(first) - 1  # the stroke of each step (meaningful where moving)
    sizes = np.bincount(stroke[moving], minlength=len(starts))
    order = np.flatnonzero(moving)  # moving steps in order: the strokes are contiguous runs of it
    net = np.add.reduceat(u[:3, order], np.concatenate([[0], np.cumsum(sizes)[:-1]]), axis=1)
    sq = net * net
    norm2 = (sq[0] + sq[1]) + sq[2]
    named = (sq >= share2 * norm2) * np.sign(net)
    move[:, order] = np.repeat(named.astype(np.int8), sizes, axis=1)


def _majority(words: np.ndarray, half: int, remaining: np.ndarray, body) -> None:
    """In place: each row of words [5, N] takes the value that more than half of the real steps of
    t - half .. t + half hold, if one does. Steps past an episode's end hold 0 and are not counted."""
    total = words.shape[1]
    votes_type = np.int8 if 2 * (2 * half + 1) <= 127 else np.int16  # sums up to 2 (2 half + 1)
    votes = np.empty((10, total), dtype=votes_type)  # value and |value|: #(+1) - #(-1) and #(+1) + #(-1)
    votes[:5] = words
    np.abs(votes[:5], out=votes[5:])
    sums = shift_steps(SlidingWindows(votes, np.add).window(2 * half + 1), half, 0)
    net, nonzero = sums[:5], sums[5:]
    t = np.arange(remaining.shape[1], dtype=np.int32)
    counted = np.ones(total, dtype=votes_type)  # real steps in the truncated span: before t, t, after t
    span = np.minimum(remaining - 1, half)
    span += np.minimum(t, half) + 1
    np.copyto(body(counted), span, casting="unsafe")
    plus = net + nonzero > counted  # 2 #(+1) > n
    minus = nonzero - net > counted  # 2 #(-1) > n
    zero = counted > 2 * nonzero  # 2 #(0) > n
    keep = ~(plus | minus | zero)
    words *= keep
    words += plus.view(np.int8)
    words -= minus.view(np.int8)
