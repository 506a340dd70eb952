"""B closed loops stepped together: the plant (3.1), the noise and the violation counting on (B, n) arrays.

Run k still draws its noise from its own seed (the k-th child of the master seed), with the same calls in the
same order as :func:`~stochmpc.sim.closed_loop.simulate` (an output-feedback run: its process noise, its
measurement noise, then its observer's initial error), so its numbers are those of the one-at-a-time path;
the controller is a batched stepper (:func:`~stochmpc.control.batched.batched_controller`), and a batch ends as
a :class:`BatchOutcome`, one row per run of what its :class:`~stochmpc.sim.closed_loop.RunRecord` holds, which a
campaign reduces as it reduces records (only the kept runs become RunRecords). Documents are therefore the same
whatever B: exactly in counts and strategies, to round-off in costs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
from numpy.random.bit_generator import ISeedSequence
from scipy import special

from ..control.batched import batched_controller
from ..noise import TruncatedGaussianNoise
from .closed_loop import VIOLATION_TOL, RunRecord, Scenario, counted_from, noise_sequences

# the methods whose closed loops can be stepped together (stochmpc.control.batched.batched_controller)
BATCHED_METHODS = ("psmpc-fixed", "tsmpc", "nominal", "ifsmpc", "rismpc", "psmpc-of-fixed")
DEFAULT_BATCH = 4096         # loops stepped together where the method is batched (``--batch``), at most
BATCH_BYTES = 128 * 2**20    # and no more than this much memory for a batch's trajectories (about
                             # 300 MB of a worker's memory at most: the building's 604 runs)


def default_batch(scenario: Scenario) -> int:
    """DEFAULT_BATCH, or fewer where a batch's states, inputs, noise and flags would exceed BATCH_BYTES."""
    n, m, nw, nc = scenario.system.n, scenario.system.m, scenario.system.nw, len(scenario.constraints)
    per_run = 8 * (scenario.steps + 1) * (2 * n + 2 * m + nw + 2 * nc)
    return int(min(DEFAULT_BATCH, max(64, BATCH_BYTES // per_run)))


PILOT_RUNS = 64              # the default B's pilot: the campaign's first runs stepped together
PILOT_ALONE = 8              # campaigns of this many runs or fewer go one at a time, without a pilot
PILOT_MISS_RATE = 0.5        # misses per loop-step (scalar steps, solver calls, fruitless region products) allowed
PILOT_STEPS = 50             # the pilot's runs are this many steps long at most (the campaign's first steps)


def pilot_misses(ctrl) -> int:
    """What a batched stepper did that stepping loops together does not amortise: its scalar steps (a loop
    through the scalar controller's own code), its other solver calls, and its region products that certified no
    loop."""
    return int(ctrl.scalar_steps + ctrl.misses)


def pilot_batch(scenario: Scenario, seed: int, runs: int) -> int:
    """The default ``--batch`` of a campaign: :func:`default_batch` where a pilot finds that stepping runs together
    pays, else 1.

    The pilot steps the campaign's first min(runs, PILOT_RUNS) runs (seed ``seed``) together over their first
    min(steps, PILOT_STEPS) steps and counts its misses
    (:func:`pilot_misses`): the work a batched step does per loop rather than once for all. Where most loops are
    answered by the regions they met before, a batched step costs a few products for all loops; where loops keep
    entering new regions (many active sets, as ``rismpc`` on ``four-room``) or walk many stored regions before one
    certifies them (``psmpc-fixed`` on ``four-room``), each miss costs about a lone step or more, and one at a time
    is faster. The runs are stepped together if the pilot's misses stay at or below PILOT_MISS_RATE per loop-step.
    Measured on the built-in cases (``docs/performance.md``): every (case, method) pair at 0.30 misses per
    loop-step or fewer was faster together (1.7 to 160 times at 64 to 1024 runs), those at 1.6 and 2.1 were slower
    (0.25 to 0.9 times). The pilot stops as soon as its misses exceed the rate; it cost 1 to 35 lone runs
    there (0.01 to 1.2 s). The choice depends on the case, the method and the seed alone, not on the machine or its load: the same
    campaign is always batched the same way. A campaign of PILOT_ALONE runs or fewer goes one at a time without a
    pilot; the pilot's runs are not kept.

    Whatever it chooses, the document has the same counts and strategies, and costs equal to round-off (the
    batched path's sums are grouped differently): the pilot changes how fast the numbers come, not which.
    """
    if runs <= PILOT_ALONE:
        return 1
    seeds = child_seeds(seed, range(min(runs, PILOT_RUNS)))
    pilot = dataclasses.replace(scenario, steps=min(scenario.steps, PILOT_STEPS))
    allowed = PILOT_MISS_RATE * len(seeds) * pilot.steps
    done = _simulate_batch(pilot, seeds, [False] * len(seeds), give_up=lambda c: pilot_misses(c) > allowed)
    return default_batch(scenario) if done is not None else 1


# the constants of NumPy's SeedSequence hash (numpy/random/bit_generator.pyx), for child_states
INIT_A, MULT_A, INIT_B, MULT_B = 0x43b0d7e5, 0x931e8875, 0x8b51f9dd, 0x58f38ded
MIX_MULT_L, MIX_MULT_R, MASK32, XSHIFT = 0xca01f9dd, 0x4973f715, 0xFFFFFFFF, 16


def _words(n: int) -> list[int]:
    out = [n & MASK32] if n == 0 else []
    while n > 0:
        out.append(n & MASK32)
        n >>= 32
    return out


def child_states(seed: int, ks: np.ndarray) -> np.ndarray:
    """(len(ks), 4) uint64: ``SeedSequence(seed, spawn_key=(k,)).generate_state(4, np.uint64)`` for every k at once.

    NumPy's SeedSequence hash (its mix_entropy and generate_state, word for word) on uint32 arrays, one lane per
    run: the same bits as building every child (tested against NumPy), at a fraction of the per-run cost that
    otherwise rivals a batched closed loop's. Valid for ``0 <= k < 2**32``.
    """
    ks = np.asarray(ks, dtype=np.uint64)
    run = _words(int(seed))
    if len(run) < 4:
        run = run + [0] * (4 - len(run))
    R = ks.size
    entropy = [np.full(R, w, dtype=np.uint32) for w in run] + [ks.astype(np.uint32)]
    h = INIT_A

    def hashmix(value):
        nonlocal h
        value = value ^ np.uint32(h)
        h = (h * MULT_A) & MASK32
        value = value * np.uint32(h)
        return value ^ (value >> np.uint32(XSHIFT))

    def mix(x, y):
        r = np.uint32(MIX_MULT_L) * x - np.uint32(MIX_MULT_R) * y
        return r ^ (r >> np.uint32(XSHIFT))

    pool = [hashmix(entropy[i]) for i in range(4)]
    for i_src in range(4):
        for i_dst in range(4):
            if i_src != i_dst:
                pool[i_dst] = mix(pool[i_dst], hashmix(pool[i_src]))
    for i_src in range(4, len(entropy)):
        for i_dst in range(4):
            pool[i_dst] = mix(pool[i_dst], hashmix(entropy[i_src]))
    hb = INIT_B
    state = np.empty((R, 8), dtype=np.uint32)
    for i in range(8):
        v = pool[i % 4] ^ np.uint32(hb)
        hb = (hb * MULT_B) & MASK32
        v = v * np.uint32(hb)
        state[:, i] = v ^ (v >> np.uint32(XSHIFT))
    return np.ascontiguousarray(state.astype("<u4")).view("<u8").astype(np.uint64)

class ChildSeed(ISeedSequence):
    """``SeedSequence(seed, spawn_key=(k,))`` with its PCG64 seed words already computed (see :func:`child_states`).

    ``numpy.random.default_rng`` accepts it and gives the very stream of the SeedSequence it stands for.
    """

    __slots__ = ("entropy", "spawn_key", "_state")

    def __init__(self, seed: int, k: int, state: np.ndarray) -> None:
        self.entropy, self.spawn_key, self._state = seed, (k,), state

    def generate_state(self, n_words, dtype=np.uint32):
        if n_words == 4 and np.dtype(dtype) == np.uint64:
            return self._state.copy()
        return np.random.SeedSequence(self.entropy, spawn_key=self.spawn_key).generate_state(n_words, dtype)


class SeedBlock:
    """Runs' seeds as :func:`child_seeds` gives them, made only when asked for: the seed words of all at once.

    Indexing gives a :class:`ChildSeed` (an int) or a SeedBlock (a slice); ``states`` (R, 4) are the words.
    """

    __slots__ = ("seed", "ks", "states")

    def __init__(self, seed: int, ks: np.ndarray, states: np.ndarray) -> None:
        self.seed, self.ks, self.states = seed, ks, states

    def __len__(self) -> int:
        return self.ks.size

    def __getitem__(self, i):
        if isinstance(i, slice):
            return SeedBlock(self.seed, self.ks[i], self.states[i])
        return ChildSeed(self.seed, int(self.ks[i]), self.states[i])

    def __iter__(self):
        return (self[i] for i in range(len(self)))


def seed_block(seed: int, indices) -> SeedBlock | list:
    """:func:`child_seeds` as a SeedBlock (a list of SeedSequences where k is outside ``0 <= k < 2**32``)."""
    ks = np.asarray(list(indices) if not isinstance(indices, range) else indices, dtype=np.int64)
    if ks.size and (ks.min() < 0 or ks.max() >= 2**32):
        return [np.random.SeedSequence(seed, spawn_key=(int(k),)) for k in ks]
    return SeedBlock(int(seed), ks, child_states(seed, ks))


def child_seeds(seed: int, indices) -> list:
    """Run k's seed, the k-th child of ``SeedSequence(seed)``, for every k of ``indices``."""
    ks = np.asarray(list(indices), dtype=np.int64)
    if ks.size and (ks.min() < 0 or ks.max() >= 2**32):
        return [np.random.SeedSequence(seed, spawn_key=(int(k),)) for k in ks]
    states = child_states(seed, ks)
    return [ChildSeed(seed, int(k), states[i]) for i, k in enumerate(ks)]


def batch_supported(scenario: Scenario) -> bool:
    """Can ``scenario``'s runs be stepped together? (A batched controller for its controllers.)

    A preview (known offsets and time-varying bounds) is the same for every run at a given t, since all runs start
    at t = 0 and step in lockstep: the plant gets the offset of step t on (B, n) arrays, the violations are counted
    against the bounds of time t, and ``psmpc-fixed`` is batched with it
    (:class:`~stochmpc.control.batched.BatchedPreviewPSMPC`); the other methods' steppers refuse a preview.

    A case's measurement noise does not matter to the state-feedback controllers: they measure the state, and the
    process noise is drawn first from each run's stream, so it is the same with or without it. The
    output-feedback one (``psmpc-of-fixed``) measures y = C x + v, drawn as the one-at-a-time path draws it.
    """
    if getattr(type(scenario), "run", None) is not Scenario.run or not hasattr(scenario, "controller_factory"):
        return False          # networks, fleets and tracking scenarios have loops of their own
    return batched_controller(scenario.controller_factory, 1) is not None


# NumPy's PCG64 (numpy/random/src/pcg64): a 128-bit LCG with the XSL-RR output, for pcg64_doubles
PCG_MULT = (2549297995355413924 << 64) + 4865540595714422341
M32, M64, M128 = np.uint64(0xFFFFFFFF), (1 << 64) - 1, (1 << 128) - 1


def _mul64(x: np.ndarray, y0: np.ndarray, y1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) of the 128-bit products x y of uint64 arrays, y given as its 32-bit halves (y1, y0)."""
    s32 = np.uint64(32)
    x0, x1 = x & M32, x >> s32
    p00, p01, p10, p11 = x0 * y0, x0 * y1, x1 * y0, x1 * y1
    mid = (p00 >> s32) + (p01 & M32) + (p10 & M32)
    return p11 + (p01 >> s32) + (p10 >> s32) + (mid >> s32), (p00 & M32) | (mid << s32)


def _split(c: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """128-bit constants (Python ints) as (1, len(c)) uint64 rows: their high words, low words and its halves."""
    ch = np.array([(v >> 64) & M64 for v in c], dtype=np.uint64)[None]
    cl = np.array([v & M64 for v in c], dtype=np.uint64)[None]
    return ch, cl, cl & M32, cl >> np.uint64(32)


def _mul128(xh, xl, c) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo) of x c mod 2^128 for x = (xh, xl) of shape (R, 1) and the split constants c, (R, len(c))."""
    ch, cl, c0, c1 = c
    hi, lo = _mul64(xl, c0, c1)
    hi += xl * ch
    hi += xh * cl
    return hi, lo


PCG_CHUNK = 1024             # runs drawn together: (PCG_CHUNK, size) words stay in cache


def pcg64_doubles(states: np.ndarray, size: int) -> np.ndarray:
    """(R, size): ``default_rng(seed).random(size)`` for every run, its seed words ``states`` (R, 4) uint64.

    NumPy's PCG64 seeded with the words (pcg64_set_seed: the state s = (w_0, w_1), the stream i = (w_2, w_3),
    inc = 2 i + 1, S_0 = (inc + s) a + inc) and stepped S_k = a S_{k-1} + inc before output k, so that
    S_k = a^(k+1) (s + inc) + (1 + a + ... + a^k) inc: every run's every draw at once. Each output is XSL-RR,
    rotr(hi ^ lo, hi >> 58), and a double is its top 53 bits over 2^53, as Generator.random.
    """
    states = np.asarray(states, dtype=np.uint64).reshape(-1, 4)
    powers, sums, a, acc = [], [], (PCG_MULT * PCG_MULT) & M128, 1 + PCG_MULT
    for _ in range(size):
        powers.append(a)
        sums.append(acc)
        a, acc = (a * PCG_MULT) & M128, (acc * PCG_MULT + 1) & M128
    powers, sums = _split(powers), _split(sums)
    one, s58, s63, s11 = np.uint64(1), np.uint64(58), np.uint64(63), np.uint64(11)
    result = np.empty((states.shape[0], size))
    for r in range(0, states.shape[0], PCG_CHUNK):
        sh, sl, ih, il = (states[r:r + PCG_CHUNK, j:j + 1] for j in range(4))
        inc_h = (ih << one) | (il >> s63)
        inc_l = (il << one) | one
        base_l = sl + inc_l
        base_h = sh + inc_h + (base_l < sl).astype(np.uint64)
        h1, l1 = _mul128(base_h, base_l, powers)
        h2, l2 = _mul128(inc_h, inc_l, sums)
        lo = l1 + l2
        hi = h1 + h2 + (lo < l1).astype(np.uint64)
        x = hi ^ lo
        rot = hi >> s58
        out = (x >> rot) | (x << ((np.uint64(64) - rot) & s63))
        np.multiply(out >> s11, 1.0 / 9007199254740992.0, out=result[r:r + PCG_CHUNK])
    return result


def _seed_words(seeds: list) -> np.ndarray:
    """(R, 4) uint64: the words PCG64 is seeded with from every seed (``generate_state(4, np.uint64)``)."""
    if isinstance(seeds, SeedBlock):
        return seeds.states
    return np.array([s._state if type(s) is ChildSeed else s.generate_state(4, np.uint64) for s in seeds],
                    dtype=np.uint64).reshape(len(seeds), 4)


def uniforms(seeds: list, size: int) -> np.ndarray:
    """(R, size): ``np.random.default_rng(s).random(size)`` for every seed s, bit for bit.

    Drawn for all runs at once (:func:`pcg64_doubles`) where the first seed's stream confirms that
    ``default_rng`` is the PCG64 it reproduces; else (another NumPy) one generator per run.
    """
    if not seeds or not size:
        return np.empty((len(seeds), size))
    u = pcg64_doubles(_seed_words(seeds), size)
    if np.array_equal(u[0], np.random.default_rng(seeds[0]).random(size)):
        return u
    return np.stack([np.random.default_rng(s).random(size) for s in seeds])


def process_noise(scenario: Scenario, seeds: list) -> np.ndarray:
    """(B, steps, n_w): run b's process noise, the very numbers ``noise_sequences(scenario, seeds[b])[0]`` gives.

    Truncated-Gaussian noise (the academic example) is drawn by inverse CDF: each run's uniforms are those of its
    own generator in the same calls (:func:`uniforms`), and the transform, elementwise, is applied to all runs
    at once.
    """
    noise, steps = scenario.noise, scenario.steps
    if type(noise) is not TruncatedGaussianNoise:
        return np.stack([noise_sequences(scenario, s)[0] for s in seeds])
    laws = [(l, law) for l, law in enumerate(noise.laws) if law is not None]
    out = np.zeros((len(seeds), steps, noise.dim))
    if not laws:
        return out
    # one call for every law: doubles are drawn one 64-bit word each, so the stream is that of one call per law
    u = uniforms(seeds, len(laws) * steps).reshape(len(seeds), len(laws), steps).transpose(1, 0, 2)
    for i, (l, law) in enumerate(laws):
        lo = special.ndtr(-law.half_support / law.sigma)
        out[:, :, l] = law.sigma * special.ndtri(lo + u[i] * (1 - 2 * lo))
    return np.clip(out, -noise._given_bound, noise._given_bound)


def output_feedback_noise(scenario: Scenario, seeds: list, ctrl) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(w, v, e_0) of every run, (B, steps, n_w), (B, steps, p), (B, n): an output-feedback run's draws.

    Run b draws from its own generator exactly what :func:`~stochmpc.sim.closed_loop.simulate` draws, in the same
    order: its process noise, its measurement noise, then the ``history`` pairs of the observer's stationary
    error (:func:`~stochmpc.sim.closed_loop.stationary_estimation_error`), whose recursion
    e <- (A - L C) e + Bw w - L v runs for all runs at once.
    """
    sc = scenario
    if sc.measurement_noise is None or sc.system.C is None:
        raise ValueError("measurement_noise: an output-feedback method needs system.C and [measurement_noise]")
    AL, L, history = ctrl.estimation_error_dynamics()
    Wn, Vn, Wh, Vh = [], [], [], []
    for s in seeds:
        w, v, rng = noise_sequences(sc, s)
        Wn.append(w)
        Vn.append(v)
        Wh.append(sc.noise.sample(rng, history))
        Vh.append(sc.measurement_noise.sample(rng, history))
    Wh, Vh = np.asarray(Wh), np.asarray(Vh)
    E = np.zeros((len(seeds), AL.shape[0]))
    ALt, Bwt, Lt = AL.T, sc.system.Bw.T, L.T
    for i in range(history):
        E = E @ ALt + Wh[:, i] @ Bwt - Vh[:, i] @ Lt
    return np.asarray(Wn), np.asarray(Vn), E


class BatchOutcome:
    """B runs stepped together, as arrays (what their RunRecords hold, one row per run).

    ``violations`` (B, n_c, steps) bool, ``excess`` (B, n_c), ``cost``, ``input_abs_sum``, ``mean_square_state``
    (B,), ``counts`` {name: (B,) int}, ``step_times`` (steps,) (every run's: the batched step's wall time over B),
    ``strategy`` (B, steps) int8, ``saturated`` (B, m) or None, ``X``, ``U`` the trajectories, ``keep`` (B,) bool.
    A campaign reduces these directly (:func:`stochmpc.sim.montecarlo.run_batch`); :meth:`records` gives the
    RunRecords, the same as one at a time.
    """

    __slots__ = ("violations", "excess", "cost", "input_abs_sum", "mean_square_state", "counts", "step_times",
                 "strategy", "saturated", "X", "U", "keep")

    def __init__(self, **fields) -> None:
        for k in self.__slots__:
            setattr(self, k, fields[k])

    def __len__(self) -> int:
        return self.cost.shape[0]

    def record(self, b: int) -> RunRecord:
        """Run b's RunRecord."""
        keep, strat = bool(self.keep[b]), self.strategy[b]
        return RunRecord(self.violations[b], {k: int(v[b]) for k, v in self.counts.items()}, self.step_times.copy(),
                         float(self.cost[b]), float(self.input_abs_sum[b]), float(self.mean_square_state[b]),
                         self.X[b].copy() if keep else None, self.U[b].copy() if keep else None,
                         excess=self.excess[b], saturated=self.saturated[b] if self.saturated is not None else None,
                         strategy_steps=strat if strat.any() else None)

    def records(self) -> list[RunRecord]:
        """Every run's RunRecord, in order."""
        return [self.record(b) for b in range(len(self))]


def simulate_outcomes(scenario: Scenario, seed: int, indices, keep: list[bool], batch: int) -> list[BatchOutcome]:
    """Runs ``indices`` of master seed ``seed`` (run k: the k-th child), ``batch`` at a time, as BatchOutcomes."""
    seeds = seed_block(seed, indices)
    return [_simulate_batch(scenario, seeds[s:s + batch], keep[s:s + batch]) for s in range(0, len(seeds), batch)]


def simulate_runs(scenario: Scenario, seed: int, indices, keep: list[bool], batch: int) -> list[RunRecord]:
    """Runs ``indices`` of master seed ``seed`` (run k: the k-th child), ``batch`` at a time, as RunRecords in order."""
    return [r for o in simulate_outcomes(scenario, seed, indices, keep, batch) for r in o.records()]


def simulate_batch(scenario: Scenario, seeds: list, keep: list[bool]) -> list[RunRecord]:
    """Run ``len(seeds)`` closed loops of ``scenario`` together, one per seed.

    Parameters
    ----------
    scenario : Scenario
        A scenario :func:`batch_supported` accepts.
    seeds : list of numpy.random.SeedSequence
        One per run: its stream gives that run's process noise, drawn up front as in
        :func:`~stochmpc.sim.closed_loop.simulate`.
    keep : list of bool
        Keep the trajectory of that run in its record.

    Returns
    -------
    list of RunRecord
        One per seed, as :func:`~stochmpc.sim.closed_loop.simulate` returns it; ``step_times`` holds each step's
        wall time shared evenly by the B runs stepped together (the per-run cost of a batched step).

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> from stochmpc.sim.batch import simulate_batch
    >>> plant = sm.LinearSystem(A=[[1.6, 1.1], [-0.7, 1.2]], B=[[1.0], [1.0]])
    >>> noise = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> cons = [sm.ChanceConstraint("state", a=[1.0, 0.1364], b=0.5, p=0.2)]
    >>> design = sm.design_psmpc(plant, noise, cons, Q=1.0, R=1.0, N=5, tightening="quantile")
    >>> sc = sm.Scenario(plant, noise, tuple(cons), lambda: sm.FixedGainPSMPC(design),
    ...                  x0=[0.3, -0.2], steps=20, Q=np.eye(2), R=np.eye(1))
    >>> seeds = [np.random.SeedSequence(0, spawn_key=(k,)) for k in range(5)]
    >>> together = simulate_batch(sc, seeds, [False] * 5)
    >>> alone = [sm.simulate(sc, s) for s in seeds]
    >>> all((a.violations == b.violations).all() for a, b in zip(together, alone))
    True
    >>> bool(np.allclose([a.cost for a in together], [b.cost for b in alone], rtol=1e-9))
    True
    """
    return _simulate_batch(scenario, seeds, keep).records()


def _simulate_batch(scenario: Scenario, seeds: list, keep: list[bool],
                    give_up: Callable[[object], bool] | None = None) -> BatchOutcome | None:
    """:func:`simulate_batch` as a BatchOutcome; None if ``give_up(stepper)`` holds before a step or at the end (the
    pilot's limit)."""
    sc = scenario
    B, steps = len(seeds), sc.steps
    sys = sc.system
    n, m = sys.n, sys.m
    ctrl = batched_controller(sc.controller_factory, B)
    if ctrl is None:
        raise ValueError("scenario: its controller is not batched (see stochmpc.sim.batch.batch_supported)")
    output_feedback = getattr(ctrl, "measures", "state") == "output"
    XT, UT = np.empty((steps + 1, B, n)), np.empty((steps, B, m))      # time-major: a step's states are contiguous
    X, U = XT.transpose(1, 0, 2), UT.transpose(1, 0, 2)                 # (B, steps + 1, n), (B, steps, m) views
    XT[0] = np.asarray(sc.x0, dtype=float)
    if output_feedback:
        # w, then v, then the observer's initial error from each run's stream, as simulate draws them
        Wn, Vn, E0 = output_feedback_noise(sc, seeds, ctrl)
        X[:, 0] += E0
        Ct = sys.C.T
    else:
        # each run's noise from its own stream, the same calls as the one-at-a-time path
        Wn = process_noise(sc, seeds)                                    # (B, steps, n_w)
    times = np.zeros(steps)
    strat = np.zeros((B, steps), dtype=np.int8)
    fallback = np.zeros(B, dtype=np.int64)
    infeasible = np.zeros(B, dtype=np.int64)
    softened = np.zeros(B, dtype=np.int64)
    limits = sc.input_limits
    saturated = np.zeros((B, m), dtype=np.int64) if limits is not None else None
    At, Bt, Bwt = sys.A.T, sys.B.T, sys.Bw.T
    preview = sc.preview
    timer = time.perf_counter
    for t in range(steps):
        if give_up is not None and give_up(ctrl):
            return None
        t0 = timer()
        x = XT[t]
        u = ctrl.step(x @ Ct + Vn[:, t] if output_feedback else x)          # (5.1)
        times[t] = (timer() - t0) / B
        if limits is not None:
            applied = np.clip(u, limits[0], limits[1])
            saturated += np.abs(applied - u) > 1e-9 * np.maximum(1.0, np.abs(applied))
            u = applied
        UT[t] = u
        strat[:, t] = ctrl.strategy
        fallback += ctrl.fallback
        infeasible += ctrl.infeasible
        softened += ctrl.softened
        nxt = XT[t + 1]
        np.matmul(x, At, out=nxt)                                      # (3.1): x_{t+1} = A x_t + B u_t + Bw w_t
        nxt += u @ Bt
        nxt += Wn[:, t] @ Bwt
        if preview is not None:
            nxt += preview.offset[min(t, preview.length - 1)]          # the known offset of step t, every run's
    if give_up is not None and give_up(ctrl):
        return None
    # violations, their excess and the cost of every run at once, as simulate does per run
    xs = X[:, :-1]
    nc = len(sc.constraints)
    bounds = np.array([c.b for c in sc.constraints], dtype=float).reshape(nc)
    over = (np.stack([c.value(xs, U, sys) for c in sc.constraints], axis=1) if nc
            else np.zeros((B, 0, steps))) - bounds[None, :, None]
    if preview is not None:
        over -= preview.deltas(0, steps).T[None]                        # the bounds of time t (e.g. (4.18) at night)
    viol = over > VIOLATION_TOL * np.maximum(1.0, np.abs(bounds))[None, :, None]
    counted = np.arange(steps)[None, :] >= counted_from(sc)[:, None]
    excess = np.where(counted[None], np.maximum(over, 0.0), 0.0).sum(axis=2)
    # sum_t x_t'Q x_t + u_t'R u_t, time-major: one product per weight and a two-operand contraction (round-off)
    cost = np.einsum("tbj,tbj->b", XT[:-1] @ sc.Q, XT[:-1]) + np.einsum("tbj,tbj->b", UT @ sc.R, UT)
    energy = np.abs(U).sum(axis=(1, 2))
    half = steps // 2
    mss = np.mean(np.sum(X[:, half:steps] ** 2, axis=2), axis=1) if steps else np.full(B, np.nan)
    counts = {"reset": (strat == 1).sum(axis=1), "predict": (strat == 2).sum(axis=1), "fallback": fallback,
              "infeasible": infeasible, "softened": softened}
    return BatchOutcome(violations=viol, excess=excess, cost=cost, input_abs_sum=energy, mean_square_state=mss,
                        counts=counts, step_times=times, strategy=strat, saturated=saturated, X=X, U=U,
                        keep=np.asarray(keep, dtype=bool).reshape(B))
