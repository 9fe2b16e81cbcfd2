"""The benchmark's reference annotator: motion labels from the *realized* end-effector path, rule by rule as in
shared/docs/MOTION_LABEL_GUIDE.md, the way a person labels from plots of position, speed, cumulative rotation and
the gripper command.

It is deliberately independent of the labeler (motionvla_jax/motion): its own code, its own constants (in metres,
degrees and seconds, read off the guide), no normalization by dataset statistics, and a segment-first procedure
(find where the hand moves, split that into stretches of one direction, then name each stretch from its net
motion) instead of the labeler's sliding windows. Codes use the package's layout (x, y, z, tilt, rotate, gripper in
{-1, 0, 1}) only so that the two can be compared.

Rules (R1-R9, each cited in docs/motion.md):
R1 meaning: step t describes pos[t+1] - pos[t] and what follows; the last step continues the final motion.
R2 moving: the speed smoothed over 0.2 s is >= 5 cm/s (1 cm per 0.2 s) at 20 Hz, >= 6.5 cm/s at 10 Hz (0.5-0.7 cm
   per step of settling or creeping is stop); a slow steady drift is motion: >= 2 cm net over 1 s, straight
   (net / path >= 0.75) and steady (the smoothed speed stays >= 40% of its mean over that second, which a
   settling tail does not). Pressing on a table or an end stop does not move the hand, so it is stop by R2 alone.
R3 rest: the hand has come to rest only when it stays below the motion speed for >= 0.2 s; shorter dips (the gaps
   of a key pulse train) stay inside the motion. Motion shorter than 0.15 s that covers < 1 cm is dropped.
R4 direction stretches: inside a motion, each step's direction is the set of axes carrying >= 1/3 of the largest
   axis's displacement over a 0.3 s window; runs shorter than 0.3 s are merged into their longer neighbour.
R5 axes: each stretch is named from its net displacement: an axis is named at >= 0.4 of the largest axis; between
   0.3 and 0.4 only when it visibly moves (>= 2 cm net) ; its sign is the sign of its net motion.
R6 rotation: per base-frame axis (roll, pitch, yaw, integrated from the orientation), rotating where the rate
   smoothed over 0.2 s is >= 5 deg/s, with the same rest rule; a run counts when it turns >= 8 deg at a mean rate
   >= 5 deg/s, or, as an isolated tap with no translation during it, >= 3 deg.
R7 tilt: roll when roll counts, else pitch; when both count with opposite signs and both are < 12 deg, no tilt.
   rotate: yaw (counterclockwise = positive).
R8 gripper: around each step c where the command first takes its new value: c-2 .. c+3 at 20 Hz, c-1 .. c+1 at
   10 Hz (0.1 s before, 0.15 s after, in general); it combines with any motion. A constant command gives no word.
R9 ends: the last step copies the pose words of the step before it.
R10 one intention (a segment is a stretch with one intention; human teleop): inside a motion, a stretch shorter than
   0.5 s that reverses the main axis of the stretch before it by less than 40% of that stretch's net motion (the
   return of an overshoot, a correction's wobble) belongs to that stretch and carries its words; a rest shorter than
   0.4 s between two stretches with the same move words (a hesitation inside a stroke) carries those words too.
R11 boundaries (uncertain by 1-3 steps on teleop): a person draws one boundary where the translation and the rotation
   change a step or two apart, not a segment of one or two steps: runs of the pose words (move, tilt, rotate) shorter
   than 0.15 s are merged into their longer neighbour (the gripper words keep R8's span).
"""

from __future__ import annotations

import numpy as np

DEG = np.pi / 180.0


def _steps(seconds: float, fps: float) -> int:
    return max(1, int(round(seconds * fps)))


def _centered_mean(x: np.ndarray, k: int) -> np.ndarray:
    """Mean of x over the k steps centred on each step (truncated at the ends), along axis 0."""
    n = len(x)
    lo = np.clip(np.arange(n) - k // 2, 0, n)
    hi = np.clip(np.arange(n) - k // 2 + k, 0, n)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1).reshape((-1,) + (1,) * (x.ndim - 1))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of the runs of True."""
    m = np.concatenate([[False], mask.astype(bool), [False]])
    d = np.flatnonzero(m[1:] != m[:-1])
    return list(zip(d[::2], d[1::2]))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [N, 3, 3] of quaternions (x, y, z, w)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def world_rotation_steps(rot: np.ndarray) -> np.ndarray:
    """Base-frame rotation vector of each step R[t+1] R[t]^T (rad), [N-1, 3]: the derivative of the cumulative
    roll/pitch/yaw a person plots."""
    rel = rot[1:] @ np.transpose(rot[:-1], (0, 2, 1))
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    axis = np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]], -1)
    s = np.sin(angle)
    scale = np.where(s > 1e-9, angle / np.where(s > 1e-9, 2 * s, 1.0), 0.5)
    return axis * scale[:, None]


def _moving_runs(rate: np.ndarray, disp: np.ndarray, fps: float, on: float, min_total: float,
                 drift: np.ndarray | None = None) -> np.ndarray:
    """R2/R3 on one signal: a mask of the steps where it moves (rate in units/s, disp per step [n, k])."""
    k = _steps(0.2, fps)
    moving = rate >= on
    if drift is not None:
        moving |= drift
    # R3: dips below the speed that last < 0.2 s do not end a motion
    for s, e in _runs(~moving):
        if 0 < s and e < len(moving) and e - s < k:
            moving[s:e] = True
    for s, e in _runs(moving):
        if e - s < _steps(0.15, fps) and np.linalg.norm(disp[s:e].sum(0)) < min_total:
            moving[s:e] = False
    return moving


def annotate(pos: np.ndarray, quat: np.ndarray | None, grip_cmd: np.ndarray, fps: float) -> np.ndarray:
    """int8 [N, 6] codes of one episode from realized positions [N, 3] (m), orientations [N, 4] (x, y, z, w) or
    None (no rotation), and the gripper command [N] (1 = open), sampled at fps."""
    n = len(pos)
    codes = np.zeros((n, 6), np.int8)
    if n >= 2:
        _annotate_pose(np.asarray(pos, np.float64), quat, fps, codes)
        codes[-1, :5] = codes[-2, :5]  # R9
        pose = [tuple(int(v) for v in row) for row in codes[:, :5]]
        for a, b, words in _merge_short([(pose[t], t) for t in range(n)], _steps(0.15, fps), labels_too=True):  # R11
            codes[a:b, :5] = words
    _annotate_gripper(np.asarray(grip_cmd, np.float64), fps, codes)
    return codes


def _annotate_pose(pos, quat, fps, codes) -> None:
    n = len(pos)
    d = np.diff(pos, axis=0)  # [n-1, 3]: step t's motion (R1)
    k = _steps(0.2, fps)
    speed = np.linalg.norm(_centered_mean(d, k), axis=1) * fps
    on = 0.05 if fps >= 15 else 0.065
    # R2 drift: >= 2 cm net over 1 s and straight
    w = _steps(1.0, fps)
    c = np.concatenate([np.zeros((1, 3)), np.cumsum(d, 0)])
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(_centered_mean(d, k), axis=1))])
    idx = np.arange(n - 1)
    lo, hi = np.clip(idx - w // 2, 0, n - 1), np.clip(idx - w // 2 + w, 0, n - 1)
    net = np.linalg.norm(c[hi] - c[lo], axis=1)
    plen = path[hi] - path[lo]
    # steady: the smoothed speed never falls below 40% of its mean over the window (a settling tail decays)
    sm = np.linalg.norm(_centered_mean(d, k), axis=1)
    steady = np.array([sm[a:b].min() >= 0.4 * sm[a:b].mean() if b > a else False for a, b in zip(lo, hi)])
    drift = (net >= 0.02 * (hi - lo) / w) & (net >= 0.75 * np.maximum(plen, 1e-12)) & (hi - lo >= w // 2) & steady
    moving = _moving_runs(speed, d, fps, on, 0.01, drift)
    translating = moving.copy()

    # R4: direction stretches inside each motion
    wd = _steps(0.3, fps)
    local = _centered_mean(d, wd)
    for s, e in _runs(moving):
        dirs = []
        for t in range(s, e):
            v = local[t]
            big = np.abs(v).max()
            dirs.append(tuple(int(np.sign(v[i])) if big > 0 and abs(v[i]) >= big / 3 else 0 for i in range(3)))
        segs = _merge_short([(dirs[i], i) for i in range(len(dirs))], _steps(0.3, fps))
        prev = None  # (net motion, words) of the stretch before, for R10
        for (a, b) in segs:
            net_d = d[s + a:s + b].sum(0)
            if prev is not None and _reverses(net_d, prev[0], (b - a) / fps):
                codes[s + a:s + b, :3] = prev[1]  # R10: the return of an overshoot stays in the stroke
                continue
            big = np.abs(net_d).max()
            for i in range(3):  # R5
                r = abs(net_d[i]) / big if big > 0 else 0.0
                if r >= 0.4 or (r >= 0.3 and abs(net_d[i]) >= 0.02):
                    codes[s + a:s + b, i] = int(np.sign(net_d[i]))
            prev = (net_d, codes[s + a, :3].copy())
    _bridge_hesitations(codes, _steps(0.4, fps))

    if quat is None:
        return
    rv = world_rotation_steps(quat_to_matrix(np.asarray(quat, np.float64)))  # [n-1, 3] rad per step
    counted = np.zeros((n - 1, 3), np.int8)
    for j in range(3):
        rate = np.abs(_centered_mean(rv[:, j], k)) * fps
        mask = _moving_runs(rate, rv[:, j:j + 1], fps, 5 * DEG, 3 * DEG)
        # split a rotating run where its direction flips
        for s, e in _runs(mask):
            sm = _centered_mean(rv[s:e, j], k)
            sign = np.sign(sm)
            pieces = _merge_short([(int(v), i) for i, v in enumerate(sign)], _steps(0.3, fps))
            for a, b in pieces:
                total = rv[s + a:s + b, j].sum()
                dur = (b - a) / fps
                tap = not translating[s + a:s + b].any()
                if (abs(total) >= 8 * DEG and abs(total) / dur >= 5 * DEG) or (tap and abs(total) >= 3 * DEG):
                    counted[s + a:s + b, j] = int(np.sign(total))
    roll, pitch, yaw = counted[:, 0], counted[:, 1], counted[:, 2]
    tilt = np.where(roll != 0, roll, pitch)
    # R7: roll and pitch of opposite signs, both small -> no tilt
    for s, e in _runs((roll != 0) & (pitch != 0) & (roll != pitch)):
        small = lambda j: abs(rv[s:e, j].sum()) < 12 * DEG
        if small(0) and small(1):
            tilt[s:e] = 0
    codes[:n - 1, 3] = tilt
    codes[:n - 1, 4] = yaw


def _reverses(net: np.ndarray, before: np.ndarray, seconds: float) -> bool:
    """R10: a stretch (net motion `net`, lasting `seconds`) that briefly reverses the main axis of the stretch before
    it by less than 40% of that stretch's net motion on it."""
    i = int(np.argmax(np.abs(before)))
    return seconds < 0.5 and before[i] * net[i] < 0 and abs(net[i]) < 0.4 * abs(before[i]) \
        and np.linalg.norm(net) < 0.5 * np.linalg.norm(before)


def _bridge_hesitations(codes: np.ndarray, max_len: int) -> None:
    """R10: a rest (no move word) shorter than max_len steps between two stretches with the same move words takes
    those words."""
    words = codes[:, :3]
    moving = np.any(words != 0, axis=1)
    for s, e in _runs(~moving):
        if 0 < s and e < len(words) and e - s < max_len and np.array_equal(words[s - 1], words[e]):
            words[s:e] = words[s - 1]


def _merge_short(labels: list[tuple], min_len: int, labels_too: bool = False) -> list[tuple]:
    """Runs of equal labels as (start, end), runs shorter than min_len merged into their longer neighbour (with
    labels_too: (start, end, label), the label of the run that absorbed the others)."""
    runs = []
    for lab, i in labels:
        if runs and runs[-1][0] == lab:
            runs[-1][2] = i + 1
        else:
            runs.append([lab, i, i + 1])
    changed = True
    while changed and len(runs) > 1:
        changed = False
        j = min(range(len(runs)), key=lambda r: runs[r][2] - runs[r][1])
        if runs[j][2] - runs[j][1] >= min_len:
            break
        left = runs[j - 1] if j > 0 else None
        right = runs[j + 1] if j + 1 < len(runs) else None
        into = left if right is None or (left is not None and left[2] - left[1] >= right[2] - right[1]) else right
        into[1], into[2] = min(into[1], runs[j][1]), max(into[2], runs[j][2])
        del runs[j]
        # neighbours that now carry the same label join
        merged = [runs[0]]
        for r in runs[1:]:
            if r[0] == merged[-1][0]:
                merged[-1][2] = r[2]
            else:
                merged.append(r)
        runs = merged
        changed = True
    return [(r[1], r[2], r[0]) if labels_too else (r[1], r[2]) for r in runs]


def _annotate_gripper(g, fps, codes) -> None:
    """R8."""
    n = len(g)
    before, after = (2, 3) if fps >= 15 else (1, 1)
    for c in range(1, n):
        change = g[c] - g[c - 1]
        if abs(change) >= 0.5:
            codes[max(0, c - before):min(n, c + after + 1), 5] = 1 if change > 0 else -1
