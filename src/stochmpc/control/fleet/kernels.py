"""Compiled loops of a robot's on-line step (thesis §8.3): the rows of the others, the far test, one
initialisation's terms (:func:`candidate_terms`), the broadcast, and the certified active sets of
``SDPCAgent._solve`` (:func:`kkt_search`, :func:`guess_rows`, :func:`shift_active`).

A robot meets o others (obstacles and neighbours) at N times, each with r faces. Vectorised in numpy, building
their rows takes about forty array operations on arrays of o N r numbers; at o N r = 5 000 each costs about a
microsecond of call overhead and little of arithmetic, so the row building alone was 60-70 us of a 250 us jam step.
The same loops compiled (numba, cached on disk) take a third of that, and the far test a tenth.

The kernels write into buffers the agent allocated once and return nothing the agent must copy. The face of
(8.31)/(8.37) is the face of largest margin. Margins within TIE (1e-9 m) of each other count as equal, and of tied
faces the one furthest clockwise from the pair's difference d is kept. Symmetric starts (the circle swaps, the
parking case) make two faces tie exactly, and (8.31) does not say which to take; before this rule the last bit of
the arithmetic chose, and with it how the robots set off. The rule depends on the geometry only (a rotated case
gives the rotated plans; -d picks -h, so the robots' labels do not matter), and both robots of a pair compute the
same d, so they keep the same face. Clockwise, not counter-clockwise: with the right-hand rule of
``robots.swirl = 30`` the counter-clockwise choice jammed the 8-robot swap in 40 of 40 runs, the clockwise one in
none (nor does it without swirl).
"""

from __future__ import annotations

import numpy as np
from numba import njit

TIE = 1e-9       # margins (m) closer than this are equal: the face furthest clockwise from d is kept


@njit(cache=True)
def _tied_pick(marg, top, faces, gx, gy):  # pragma: no cover - compiled
    """Of the faces whose margin is within TIE of the largest, the one furthest clockwise from (gx, gy)."""
    pick = -1
    turn = -np.inf
    for h in range(marg.shape[0]):
        if marg[h] >= top - TIE:
            c = gy * faces[h, 0] - gx * faces[h, 1]                               # h x d: > 0 clockwise of d
            if c > turn:
                pick, turn = h, c
    return pick


@njit(cache=True)
def other_rows(own_pos, own_var, zt, centres, var_o, tilde, sign, dist, f, share, zbar_f, flip, faces,
               face_G, face_G0, faces_z_neg, faces_signed, margin, G, G0, b, r0, nv, first_a, first_b,
               best, bvals, best_z, az, bz, idx):  # pragma: no cover - compiled
    """The rows (8.32)/(8.38) at k = 1..N-1 and (8.44)/(8.47) on z~ of the others ``idx`` (in that order; the
    p-th of them writes entry p of the outputs), from row ``r0`` of ``G``, ``G0``, ``b`` on; the k = 0 conditions
    into ``first_a``, ``first_b``. Returns the next free row.

    Per other i and time k, with s the orientation sign, d = s (z_k|t-1 - c_k) and Z = Z_i + Z_j:
    delta_h = h'd - (r_i + r_j) - f sqrt(h' Z h) (8.30)/(8.36); the face of largest delta_h (8.31)/(8.37)
    gives the row -a' z_k <= -(a' z_k|t-1 - share delta + min(max(share delta, 0), margin)), a = s h.
    The margin is asked only out of the share's own slack: a row never asks more than the previous plan gave, so
    the shifted previous plan stays admissible when the share is (nearly) zero. Every row written is written
    whole (the rows on z~ zero their first ``nv`` columns): the buffer's rows held other rows when there were more
    others (a robot left radio range, a plan expired).
    """
    o = idx.shape[0]
    N = centres.shape[1]
    r = faces.shape[0]
    nth = face_G.shape[1]
    n = face_G0.shape[1]
    marg = np.empty(r)
    f0 = np.empty(r)
    f1 = np.empty(r)
    hh0 = np.empty(r)
    hh01 = np.empty(r)
    hh1 = np.empty(r)
    for h in range(r):                # the faces' products, in the order the margins' formula takes them
        f0[h] = faces[h, 0]
        f1[h] = faces[h, 1]
        hh0[h] = f0[h] * f0[h]
        hh01[h] = 2.0 * f0[h] * f1[h]
        hh1[h] = f1[h] * f1[h]
    row = r0
    for p in range(o):
        i = idx[p]
        s = sign[i]
        ff = f[i] * f[i]
        for k in range(N):
            gx = (own_pos[k, 0] - centres[i, k, 0]) * s
            gy = (own_pos[k, 1] - centres[i, k, 1]) * s
            v0 = (own_var[k, 0] + var_o[i, k, 0]) * ff
            v1 = (own_var[k, 1] + var_o[i, k, 1]) * ff
            v2 = (own_var[k, 2] + var_o[i, k, 2]) * ff
            di = dist[i]
            for h in range(r):        # no branch and no reduction here: the loop runs on vector registers
                q = hh0[h] * v0 + hh01[h] * v1 + hh1[h] * v2                   # h0^2 v0 + 2 h0 h1 v1 + h1^2 v2
                q = q if q > 0.0 else 0.0
                marg[h] = f0[h] * gx + f1[h] * gy - di - np.sqrt(q)             # (8.30), (8.36)
            top = -np.inf
            for h in range(r):
                if marg[h] > top:
                    top = marg[h]
            pick = _tied_pick(marg, top, faces, gx, gy)                          # (8.31), (8.37)
            margin_pick = marg[pick]
            slack = share[i] * margin_pick
            asked = min(max(slack, 0.0), margin)
            value = s * (faces[pick, 0] * own_pos[k, 0] + faces[pick, 1] * own_pos[k, 1]) - slack + asked
            best[p, k] = pick
            bvals[p, k] = value
            cell = (pick + flip[i]) * (N + 1) + k                                 # the signed (face, k) table row
            if k == 0:                       # x_bar_t alone: a condition on the initialisation, not a QP row
                for c in range(n):
                    first_a[p, c] = -face_G0[cell, c]
                first_b[p] = value - margin
            else:                                                                 # (8.32), (8.38)
                for c in range(nth):
                    G[row, c] = face_G[cell, c]
                for c in range(n):
                    G0[row, c] = face_G0[cell, c]
                b[row] = -value
                row += 1
    for p in range(o):                                                            # (8.44), (8.47) on z~
        i = idx[p]
        s = sign[i]
        dx = (zt[0] - tilde[i, 0]) * s
        dy = (zt[1] - tilde[i, 1]) * s
        top = -np.inf
        for h in range(r):
            marg[h] = faces[h, 0] * dx + faces[h, 1] * dy - dist[i] - zbar_f[i, h]
            if marg[h] > top:
                top = marg[h]
        pick = _tied_pick(marg, top, faces, dx, dy)
        best_z[p] = pick
        face = pick + flip[i]
        ax = faces_signed[face, 0]
        ay = faces_signed[face, 1]
        az[p, 0] = ax
        az[p, 1] = ay
        value = ax * zt[0] + ay * zt[1] - share[i] * marg[pick] + margin
        bz[p] = value
        for c in range(nv):
            G[row, c] = 0.0
        for c in range(nth - nv):
            G[row, nv + c] = faces_z_neg[face, c]
        for c in range(n):
            G0[row, c] = 0.0
        b[row] = -value
        row += 1
    return row


@njit(cache=True)
def far_room(own_pos, own_var, zt, centres, var_o, tilde, dist, f, share, zbar_max, cos_face, keep,
             move, move_z):  # pragma: no cover - compiled
    """Per other i: how far z_k (k = 0..N-1) and z~ may move before a row of i can bind, into ``move[i]`` and
    ``move_z[i]`` (see ``SDPCAgent._split_far``): share (|z_k|t-1 - c_k| cos(pi / r) - (r_i + r_j)
    - f sqrt(tr Z)) - keep, and share (|z~ - z~_j| cos(pi / r) - (r_i + r_j) - zbar_max) - keep."""
    o = centres.shape[0]
    N = centres.shape[1]
    for i in range(o):
        for k in range(N):
            gx = own_pos[k, 0] - centres[i, k, 0]
            gy = own_pos[k, 1] - centres[i, k, 1]
            tr = own_var[k, 0] + var_o[i, k, 0] + own_var[k, 2] + var_o[i, k, 2]
            if tr < 0.0:
                tr = 0.0
            reach = np.sqrt(gx * gx + gy * gy) * cos_face - dist[i] - f[i] * np.sqrt(tr)
            move[i, k] = share[i] * reach - keep
        dx = zt[0] - tilde[i, 0]
        dy = zt[1] - tilde[i, 1]
        move_z[i] = share[i] * (np.sqrt(dx * dx + dy * dy) * cos_face - dist[i] - zbar_max[i]) - keep


@njit(cache=True)
def relaxed_optimum(W, w_goal, x0, Yx, lam, Xt, nth, fixed_b, tight, first_fixed, out):  # pragma: no cover
    """The relaxed optimum of (8.48) (terminal equality (8.39) only) for x_bar_t = ``x0``: ``out`` = W x0 + w_goal,
    its blocks theta*, phi* = R theta*, the linear term in phi, positions and fixed rows' left-hand sides (see
    ``SDPCAgent._build_offline``). Returns (0.5 |phi*|^2 + ft' phi* + x0' Y x0 + tr(Lam X_t) packed, the largest
    residual of the fixed rows, whose first len(tight) rows lose ``tight``, x0' Y x0)."""
    m, n = W.shape
    for i in range(m):
        acc = w_goal[i]
        for j in range(n):
            acc += W[i, j] * x0[j]
        out[i] = acc
    jx = 0.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += Yx[i, j] * x0[j]
        jx += x0[i] * acc
    value = jx
    for i in range(nth):
        p = out[nth + i]
        value += (0.5 * p + out[2 * nth + i]) * p
    for i in range(Xt.shape[0]):
        value += lam[i] * Xt[i]
    worst = -np.inf
    nt = tight.shape[0]
    for i in range(fixed_b.shape[0]):
        v = out[first_fixed + i] - fixed_b[i]
        if i < nt:
            v += tight[i]
        if v > worst:
            worst = v
    return value, worst, jx


@njit(cache=True)
def moves_within(pos, own_pos, z, zt, move2, move_z2):  # pragma: no cover - compiled
    """True when the plan's positions ``pos`` (k = 0..N-1, stacked) stay within sqrt(move2[k]) of ``own_pos[k]``
    and its z~ ``z`` within sqrt(move_z2) of ``zt`` (the far test, ``SDPCAgent._split_far``)."""
    dx = z[0] - zt[0]
    dy = z[1] - zt[1]
    if dx * dx + dy * dy > move_z2:
        return False
    for k in range(own_pos.shape[0]):
        dx = pos[2 * k] - own_pos[k, 0]
        dy = pos[2 * k + 1] - own_pos[k, 1]
        if dx * dx + dy * dy > move2[k]:
            return False
    return True


@njit(cache=True)
def guess_rows(next_fixed, next_other, keys, r0, neq, N, rows, act):  # pragma: no cover - compiled
    """The rows of this step's problem guessed active from the last step's shifted active set (see
    ``SDPCAgent._solve``): the ``neq`` equality rows first, then every fixed row ``r`` (< ``r0``) with
    ``next_fixed[r]`` and every row of an other ``keys[p]`` at time k (k = 1..N-1; N on z~) with
    ``next_other[keys[p], k]``, into ``act``. Returns how many (0 when no inequality row is guessed)."""
    na = 0
    for r in range(neq):
        act[na] = r
        na += 1
    for r in range(neq, r0):
        if next_fixed[r]:
            act[na] = r
            na += 1
    o = keys.shape[0]
    K = next_other.shape[0]
    for p in range(o):
        key = keys[p]
        if key >= K:
            continue
        for k in range(1, N):
            if next_other[key, k]:
                act[na] = r0 + p * (N - 1) + k - 1
                na += 1
        if next_other[key, N]:
            act[na] = r0 + o * (N - 1) + p
            na += 1
    if na == neq:
        return 0
    return na


@njit(cache=True)
def shift_active(act, na, keys, r0, N, fixed_shift, next_fixed, next_other):  # pragma: no cover - compiled
    """The active rows ``act[:na]`` of the plan applied, as the rows of the next step's problem they become when
    the plan shifts by one step (an input row or a row of an other at k becomes the one at k - 1, none at k = 0;
    the rows on z~ and the terminal rows stay): into ``next_fixed`` (by fixed row) and ``next_other`` (by other's
    key and k; k = N on z~), both cleared first."""
    next_fixed[:] = False
    next_other[:, :] = False
    o = keys.shape[0]
    for i in range(na):
        r = act[i]
        if r < r0:
            s = fixed_shift[r]
            if s >= 0:
                next_fixed[s] = True
        elif r < r0 + o * (N - 1):
            p = (r - r0) // (N - 1)
            k = (r - r0) % (N - 1) + 1
            if k >= 2:
                next_other[keys[p], k - 1] = True
        else:
            next_other[keys[r - r0 - o * (N - 1)], N] = True


@njit(cache=True)
def _dots(G, x, start, seed, out):  # pragma: no cover - compiled
    """out[r] = seed[r] + G[r] x for rows r >= ``start``, each row summed in column order (as a plain loop would),
    four rows at a time so that their sums run side by side."""
    m, n = G.shape
    r = start
    while r + 4 <= m:
        a0 = seed[r]
        a1 = seed[r + 1]
        a2 = seed[r + 2]
        a3 = seed[r + 3]
        for c in range(n):
            xc = x[c]
            a0 += G[r, c] * xc
            a1 += G[r + 1, c] * xc
            a2 += G[r + 2, c] * xc
            a3 += G[r + 3, c] * xc
        out[r] = a0
        out[r + 1] = a1
        out[r + 2] = a2
        out[r + 3] = a3
        r += 4
    while r < m:
        acc = seed[r]
        for c in range(n):
            acc += G[r, c] * x[c]
        out[r] = acc
        r += 1


@njit(cache=True)
def candidate_terms(W, w_goal, x0, Yx, lam, Xt, nth, fixed_b, tight_q, tight_s, tight_f, first_fixed, T,
                    first_a, first_b, row_tol, G, G0, b0, ne, nf, tight, b):  # pragma: no cover - compiled
    """One initialisation (x_bar_t = ``x0``, pack X_t = ``Xt``) of ``SDPCAgent._best`` on its rows, in one pass:
    the k = 0 conditions a' x_bar_t >= b - (row_tol + 1e-9 max |b|) (``first_a``, ``first_b``); the tightenings
    sqrt(max(q' X_t + s, 0)) f of the first rows into ``tight``; the relaxed optimum into ``T`` (see
    :func:`relaxed_optimum`); the right-hand sides b0 - G0 x_bar_t, less ``tight`` on rows ne.., into ``b``.
    Returns (the k = 0 conditions hold, the relaxed optimum's value, the largest residual of its fixed rows,
    x_bar_t' Y x_bar_t, the largest of G phi* + G0 x_bar_t - b0 over the rows after the fixed ones)."""
    nc = first_a.shape[0]
    if nc:
        top = 0.0
        for i in range(nc):
            if abs(first_b[i]) > top:
                top = abs(first_b[i])
        slack = row_tol + 1e-9 * top
        for i in range(nc):
            acc = 0.0
            for c in range(x0.shape[0]):
                acc += first_a[i, c] * x0[c]
            if acc < first_b[i] - slack:
                return False, 0.0, 0.0, 0.0, 0.0
    nt = tight_q.shape[0]
    for i in range(nt):
        acc = 0.0
        for j in range(Xt.shape[0]):
            acc += tight_q[i, j] * Xt[j]
        acc += tight_s[i]
        if acc < 0.0:
            acc = 0.0
        tight[i] = np.sqrt(acc) * tight_f[i]
    value, worst, jx = relaxed_optimum(W, w_goal, x0, Yx, lam, Xt, nth, fixed_b, tight, first_fixed, T)
    worst_o = -np.inf
    n = x0.shape[0]
    first_o = ne + nf
    m = G.shape[0]
    g0x = np.empty(m)
    for r in range(m):
        acc = 0.0
        for c in range(n):
            acc += G0[r, c] * x0[c]
        g0x[r] = acc
        b[r] = b0[r] - acc
    if m > first_o:
        gphi = np.empty(m)
        _dots(G, T[nth:2 * nth], first_o, np.zeros(m), gphi)
        for r in range(first_o, m):
            v = gphi[r] + g0x[r] - b0[r]
            if v > worst_o:
                worst_o = v
    for i in range(nt):
        b[ne + i] -= tight[i]
    return True, value, worst, jx, worst_o


@njit(cache=True)
def solution_rows(G, phi, b, neq, lam, act):  # pragma: no cover - compiled
    """DAQP's solution checked: (every row within 1e-6 max(1, max |b|), the equalities on both sides; how many
    rows are active), the active rows (the ``neq`` equalities, then every row of nonzero multiplier) into ``act``."""
    top = 1.0
    for r in range(b.shape[0]):
        if abs(b[r]) > top:
            top = abs(b[r])
    scale = 1e-6 * top
    ok = True
    na = 0
    gphi = np.empty(G.shape[0])
    _dots(G, phi, 0, np.zeros(G.shape[0]), gphi)
    for r in range(G.shape[0]):
        acc = gphi[r] - b[r]
        if acc > scale or (r < neq and -acc > scale):
            ok = False
        if r < neq or lam[r] != 0.0:
            act[na] = r
            na += 1
    return ok, na


@njit(cache=True)
def far_summary(move, move_z, far_move, far, move2):  # pragma: no cover - compiled
    """The far test of ``SDPCAgent._split_far`` from the moves of :func:`far_room`: ``far[i]`` when other i lets the
    plan move ``far_move`` at every k and on z~; over the far others the smallest move per k, squared, into
    ``move2``. Returns (how many are far, the smallest move of z~ over them, squared)."""
    o = move.shape[0]
    N = move.shape[1]
    nfar = 0
    mz = np.inf
    for k in range(N):
        move2[k] = np.inf
    for i in range(o):
        ok = move_z[i] >= far_move
        for k in range(N):
            if move[i, k] < far_move:
                ok = False
        far[i] = ok
        if ok:
            nfar += 1
            if move_z[i] < mz:
                mz = move_z[i]
            for k in range(N):
                if move[i, k] < move2[k]:
                    move2[k] = move[i, k]
    for k in range(N):
        move2[k] = move2[k] * move2[k]
    return nfar, mz * mz


@njit(cache=True)
def kkt_search(G, b, ft, act, na, neq, feas_tol, lam_tol, max_iter, phi, slack_margin,
               dual_margin):  # pragma: no cover - compiled
    """The optimum of min 0.5 |phi|^2 + ft' phi s.t. G phi <= b (its first ``neq`` rows equalities) from a guess
    ``act[:na]`` of its active set (``act`` has room for every row, the equalities first), into ``phi``.

    On a guess, phi = -ft - G_A' lam with G_A G_A' lam = -G_A ft - b_A. The guess is corrected up to ``max_iter``
    times: the inequality row of most negative multiplier leaves it, else the most violated row joins it. A
    point is returned only when the KKT conditions certify it: G_A G_A' positive definite, lam >= -lam_tol on
    the inequality rows, every row within ``feas_tol`` (the equalities on both sides); the Hessian being the
    identity, it is then the unique optimum, whatever the guess. Returns the size of the certified active set
    (in ``act``), -1 without one, and -2 when one is certified but a solver that stops once every row holds to
    a primal tolerance below ``dual_margin`` might stop at another: an active row that, dropped, would be
    violated by at most ``dual_margin`` max(1, |g_r|) (lam_r / (S^-1)_rr, S = G_A G_A'), or an inactive row
    slack by at most ``slack_margin`` max(1, |g_r|). The corrections only choose the guess; they are not a
    solver (they may cycle, and then -1 is returned)."""
    nth = G.shape[1]
    m = G.shape[0]
    neg_b = -b
    res = np.empty(m)
    for _ in range(max_iter + 1):
        if na > nth:
            return -1
        gram = np.empty((na, na))
        rhs = np.empty(na)
        for i in range(na):
            ri = act[i]
            acc = 0.0
            for c in range(nth):
                acc += G[ri, c] * ft[c]
            rhs[i] = -acc - b[ri]
            for j in range(i + 1):
                rj = act[j]
                acc = 0.0
                for c in range(nth):
                    acc += G[ri, c] * G[rj, c]
                gram[i, j] = acc
        for j in range(na):
            dj = gram[j, j]
            for k in range(j):
                dj -= gram[j, k] * gram[j, k]
            if dj <= 1e-10 * max(1.0, gram[j, j]):
                return -1
            dj = np.sqrt(dj)
            gram[j, j] = dj
            for i in range(j + 1, na):
                acc = gram[i, j]
                for k in range(j):
                    acc -= gram[i, k] * gram[j, k]
                gram[i, j] = acc / dj
        lam = np.empty(na)
        for i in range(na):
            acc = rhs[i]
            for k in range(i):
                acc -= gram[i, k] * lam[k]
            lam[i] = acc / gram[i, i]
        for i in range(na - 1, -1, -1):
            acc = lam[i]
            for k in range(i + 1, na):
                acc -= gram[k, i] * lam[k]
            lam[i] = acc / gram[i, i]
        worst_l = -lam_tol
        drop = -1
        for i in range(neq, na):
            if lam[i] < worst_l:
                worst_l = lam[i]
                drop = i
        if drop >= 0:
            for i in range(drop, na - 1):
                act[i] = act[i + 1]
            na -= 1
            continue
        for c in range(nth):
            phi[c] = -ft[c]
        for i in range(na):
            ri = act[i]
            li = lam[i]
            for c in range(nth):
                phi[c] -= li * G[ri, c]
        worst_r = feas_tol
        add = -1
        bad = False
        _dots(G, phi, 0, neg_b, res)
        for r in range(m):
            acc = res[r]
            if r < neq:
                if acc > feas_tol or acc < -feas_tol:
                    bad = True
            elif acc > worst_r:
                worst_r = acc
                add = r
        if bad:
            return -1
        if add < 0:
            # certified. It is also the active set where an active-set solver that stops once every row holds to
            # its primal tolerance (DAQP: 1e-6) stops, when no row is ambiguous at that tolerance (else -2): every
            # active inequality row, dropped, would be violated by lam_r / (S^-1)_rr (S = G_A G_A') > dual_margin
            # max(1, |g_r|), and every inactive row is slack by more than slack_margin max(1, |g_r|)
            e = np.empty(na)
            for i in range(neq, na):
                for k in range(na):
                    e[k] = 0.0
                # (S^-1)_ii = |L^-1 e_i|^2: forward substitution from row i
                sii = 0.0
                for k in range(i, na):
                    acc = 1.0 if k == i else 0.0
                    for j in range(i, k):
                        acc -= gram[k, j] * e[j]
                    e[k] = acc / gram[k, k]
                    sii += e[k] * e[k]
                ri = act[i]
                nrm = 0.0
                for c in range(nth):
                    nrm += G[ri, c] * G[ri, c]
                if lam[i] < dual_margin * max(1.0, np.sqrt(nrm)) * sii:
                    return -2
            mark = np.zeros(m, dtype=np.bool_)
            for i in range(na):
                mark[act[i]] = True
            for r in range(neq, m):
                if mark[r]:
                    continue
                nrm = 0.0
                for c in range(nth):
                    nrm += G[r, c] * G[r, c]
                if res[r] > -slack_margin * max(1.0, np.sqrt(nrm)):
                    return -2
            return na
        act[na] = add
        na += 1
    return -1


@njit(cache=True)
def broadcast_vector(Mth, theta, Mx, x0, Mq, Xt, c, out):  # pragma: no cover - compiled
    """``out`` = Mth theta + Mx x0 + Mq Xt + c: a robot's broadcast (``SDPCAgent._record``) in one pass."""
    for i in range(out.shape[0]):
        acc = 0.0
        for j in range(theta.shape[0]):
            acc += Mth[i, j] * theta[j]
        a2 = 0.0
        for j in range(x0.shape[0]):
            a2 += Mx[i, j] * x0[j]
        a3 = 0.0
        for j in range(Xt.shape[0]):
            a3 += Mq[i, j] * Xt[j]
        out[i] = acc + a2 + a3 + c[i]
