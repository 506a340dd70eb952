"""Noise models for w_t (zero mean, white, covariance W) and their scalar projections.

Every model is parameterised by its *true* covariance ``cov`` (the W of the thesis); the shape
parameters of each family are derived from it, so that W means the same to every method.

Two structures are supported, which is what the exact quantile tightening (2.22) needs:

* elliptical families (``gaussian``, ``student-t``): a' w is a scaled univariate variable for
  any covariance;
* product families (``uniform``, ``triangular``, ``truncated-gaussian``): independent components,
  so ``cov`` must be diagonal and a' w is a weighted sum of independent scalars.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy import optimize, special

from ._checks import InputError, as_int, as_matrix, as_scalar, check_covariance

DISTRIBUTIONS = ("gaussian", "truncated-gaussian", "uniform", "triangular", "student-t", "empirical")


# ----------------------------------------------------------------------------- scalar laws
class ScalarLaw:
    """A zero-mean scalar distribution: what one term of g' E_i w looks like."""

    std: float
    half_support: float = np.inf  # P(|Z| > half_support) = 0
    symmetric: bool = True

    def cdf(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def tail_point(self, eps: float) -> float:
        """A point t with P(|Z| > t) <= eps."""
        raise NotImplementedError  # pragma: no cover

    def negated(self) -> ScalarLaw:
        return self


@dataclass(frozen=True)
class NormalLaw(ScalarLaw):
    std: float

    def cdf(self, x):
        return special.ndtr(np.asarray(x) / self.std)

    def tail_point(self, eps):
        return float(-special.ndtri(eps / 2)) * self.std


@dataclass(frozen=True)
class UniformLaw(ScalarLaw):
    half_support: float

    @property
    def std(self):
        return self.half_support / np.sqrt(3.0)

    def cdf(self, x):
        return np.clip((np.asarray(x) + self.half_support) / (2 * self.half_support), 0.0, 1.0)

    def tail_point(self, eps):
        return self.half_support


@dataclass(frozen=True)
class TriangularLaw(ScalarLaw):
    half_support: float

    @property
    def std(self):
        return self.half_support / np.sqrt(6.0)

    def cdf(self, x):
        b = self.half_support
        z = np.clip(np.asarray(x, dtype=float) / b, -1.0, 1.0)
        return np.where(z < 0, 0.5 * (1 + z) ** 2, 1 - 0.5 * (1 - z) ** 2)

    def tail_point(self, eps):
        return self.half_support


@dataclass(frozen=True)
class TruncatedNormalLaw(ScalarLaw):
    """N(0, sigma^2) conditioned on |Z| <= half_support."""

    sigma: float
    half_support: float

    @property
    def std(self):
        return self.sigma * np.sqrt(_truncated_variance_factor(self.half_support / self.sigma))

    def cdf(self, x):
        b, s = self.half_support, self.sigma
        lo = special.ndtr(-b / s)
        mass = 1 - 2 * lo
        z = np.clip(np.asarray(x, dtype=float), -b, b)
        return np.clip((special.ndtr(z / s) - lo) / mass, 0.0, 1.0)

    def tail_point(self, eps):
        return self.half_support


@dataclass(frozen=True)
class StudentTLaw(ScalarLaw):
    """Student-t with ``df`` > 2 degrees of freedom scaled to standard deviation ``std``."""

    df: float
    std: float

    @property
    def scale(self):
        return self.std * np.sqrt((self.df - 2) / self.df)

    def cdf(self, x):
        return special.stdtr(self.df, np.asarray(x) / self.scale)

    def tail_point(self, eps):
        return float(special.stdtrit(self.df, 1 - eps / 2)) * self.scale


@dataclass(frozen=True)
class EmpiricalLaw(ScalarLaw):
    """The empirical distribution of (centred) samples."""

    sorted_samples: np.ndarray = field(repr=False)

    @property
    def std(self):
        return float(np.sqrt(np.mean(self.sorted_samples**2)))

    @property
    def half_support(self):
        return float(np.max(np.abs(self.sorted_samples)))

    symmetric = False

    def cdf(self, x):
        return np.searchsorted(self.sorted_samples, np.asarray(x), side="right") / self.sorted_samples.size

    def tail_point(self, eps):
        return self.half_support

    def negated(self):
        return EmpiricalLaw(np.sort(-self.sorted_samples))


def _truncated_variance_factor(beta: float) -> float:
    """Var of N(0,1) truncated to [-beta, beta]."""
    mass = 2 * special.ndtr(beta) - 1
    return float(1 - 2 * beta * np.exp(-0.5 * beta**2) / np.sqrt(2 * np.pi) / mass)


TRUNCATION_LIMIT = 1e3     # bounds beyond this many standard deviations are no truncation at all


def truncated_normal_sigma(variance: float, bound: float) -> float:
    """Scale sigma of N(0, sigma^2) truncated to [-bound, bound] whose variance is ``variance``."""
    if bound > TRUNCATION_LIMIT * np.sqrt(variance):
        raise InputError("bound", f"{bound:g} is beyond {TRUNCATION_LIMIT:g} standard deviations, where truncation "
                         "changes nothing; use distribution = \"gaussian\"")
    if variance >= bound**2 / 3:
        raise InputError("bound", f"a truncated Gaussian on [-{bound:g}, {bound:g}] has variance below "
                         f"{bound**2 / 3:.4g} (the uniform's); cov entry {variance:.4g} is too large")

    def gap(log_s):
        s = np.exp(log_s)
        return s * s * _truncated_variance_factor(bound / s) - variance

    lo, hi = np.log(np.sqrt(variance)) - 1, np.log(bound) + 6
    return float(np.exp(optimize.brentq(gap, lo, hi, xtol=1e-14)))


# ----------------------------------------------------------------------------- noise models
class NoiseModel:
    """Zero-mean white noise w_t in R^{n_w}."""

    kind: str
    cov: np.ndarray

    @property
    def dim(self) -> int:
        return self.cov.shape[0]

    @property
    def bound(self) -> float:
        """Infinity-norm bound of the support (``inf`` if unbounded)."""
        return np.inf

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` independent draws of w.

        Parameters
        ----------
        rng : numpy.random.Generator
            The stream to draw from (stochmpc makes it from a ``SeedSequence`` child).
        size : int
            Number of draws.

        Returns
        -------
        numpy.ndarray
            Shape (size, n_w), one draw per row.
        """
        if not isinstance(rng, np.random.Generator):
            raise InputError("rng", f"must be a numpy.random.Generator (numpy.random.default_rng(seed)), got "
                             f"{type(rng).__name__}")
        if isinstance(size, (bool, np.bool_)) or not isinstance(size, (int, np.integer)) or size < 0:
            raise InputError("size", f"must be a whole number >= 0, got {size!r}")
        return self._draw(rng, int(size))

    def _draw(self, rng: np.random.Generator, size: int) -> np.ndarray:
        raise NotImplementedError  # pragma: no cover

    def projection_terms(self, a: np.ndarray) -> list[tuple[float, ScalarLaw]]:
        """a' w as a sum of independent terms ``coef * Z``; used by the quantile tightening (2.22)."""
        raise NotImplementedError  # pragma: no cover

    def component_bounds(self) -> np.ndarray:
        """Per-component bound of |w_l| (``inf`` where unbounded); used by (2.21)."""
        return np.full(self.dim, np.inf)

    def scaled(self, factor: float) -> NoiseModel:
        """The same family with covariance ``factor * cov`` (W_bar of (3.23))."""
        raise NotImplementedError  # pragma: no cover

    def to_dict(self) -> dict:
        return {"distribution": self.kind, "cov": self.cov.tolist()}


def _psd_factor(cov: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh(cov)
    return V * np.sqrt(np.clip(lam, 0, None))


class GaussianNoise(NoiseModel):
    """w ~ N(0, cov): unbounded, the law of the thesis' Gaussian factor N^-1(1-p) (§2.2).

    Parameters
    ----------
    cov : array_like
        Covariance W (n_w x n_w, symmetric positive semidefinite).

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> w = sm.GaussianNoise(np.diag([1e-4, 4e-4]))
    >>> w.dim, w.bound
    (2, inf)
    >>> w.sample(np.random.default_rng(np.random.SeedSequence(0)), 5).shape
    (5, 2)
    """

    kind = "gaussian"

    def __init__(self, cov: ArrayLike) -> None:
        self.cov = check_covariance("cov", cov)
        self._L = _psd_factor(self.cov)

    def _draw(self, rng, size):
        return rng.standard_normal((size, self.dim)) @ self._L.T

    def projection_terms(self, a):
        s = float(np.sqrt(max(a @ self.cov @ a, 0.0)))
        return [(1.0, NormalLaw(s))] if s > 0 else []

    def scaled(self, factor):
        return GaussianNoise(factor * self.cov)


class StudentTNoise(NoiseModel):
    """Multivariate Student-t with ``df`` > 2, scaled so that its covariance is ``cov`` (heavy tails, unbounded).

    Parameters
    ----------
    cov : array_like
        Covariance W (not the scale matrix: the scale is ``cov * (df - 2) / df``).
    df : float
        Degrees of freedom, > 2 so that the covariance exists.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> w = sm.StudentTNoise(np.eye(1), df=5)
    >>> draws = w.sample(np.random.default_rng(np.random.SeedSequence(0)), 200_000)
    >>> print(round(float(draws.var()), 1))              # the covariance asked for
    1.0
    """

    kind = "student-t"

    def __init__(self, cov: ArrayLike, df: float) -> None:
        self.cov = check_covariance("cov", cov)
        self.df = as_scalar("df", df)
        if self.df <= 2:
            raise InputError("df", f"must be > 2 for the covariance to exist, got {self.df:g}")
        self._L = _psd_factor(self.cov)

    def _draw(self, rng, size):
        z = rng.standard_normal((size, self.dim)) @ self._L.T
        g = rng.chisquare(self.df, size=(size, 1))
        return z * np.sqrt((self.df - 2) / g)

    def projection_terms(self, a):
        s = float(np.sqrt(max(a @ self.cov @ a, 0.0)))
        return [(1.0, StudentTLaw(self.df, s))] if s > 0 else []

    def scaled(self, factor):
        return StudentTNoise(factor * self.cov, self.df)

    def to_dict(self):
        return {**super().to_dict(), "df": self.df}


class _ProductNoise(NoiseModel):
    """Independent components; ``cov`` must be diagonal."""

    def __init__(self, cov: ArrayLike, bound: float | None = None) -> None:
        self.cov = check_covariance("cov", cov)
        off = self.cov - np.diag(np.diag(self.cov))
        if np.any(np.abs(off) > 1e-12 * max(1.0, np.abs(self.cov).max())):
            raise InputError("cov", f"must be diagonal for {self.kind} noise (its components are independent)")
        self._given_bound = None if bound is None else as_scalar("bound", bound, positive=True)
        self.laws = [self._law(v) if v > 0 else None for v in np.diag(self.cov)]

    def _law(self, variance: float) -> ScalarLaw:
        raise NotImplementedError  # pragma: no cover

    @property
    def bound(self):
        return float(max((law.half_support for law in self.laws if law is not None), default=0.0))

    def component_bounds(self):
        return np.array([0.0 if law is None else law.half_support for law in self.laws])

    def projection_terms(self, a):
        return [(float(c), law) for c, law in zip(a, self.laws) if law is not None and c != 0.0]

    def to_dict(self):
        return {**super().to_dict(), "bound": self.bound}


class UniformNoise(_ProductNoise):
    """Independent uniform components on [-b_l, b_l], b_l = sqrt(3 cov_ll).

    Parameters
    ----------
    cov : array_like
        Diagonal covariance W (the components are independent).
    bound : float, optional
        Infinity-norm bound; it follows from ``cov`` and, when given, is checked against it (to 1 %).

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> w = sm.UniformNoise(np.eye(2) / 12)                  # variance 1/12: uniform on [-0.5, 0.5]
    >>> w.bound, w.component_bounds().tolist()
    (0.5, [0.5, 0.5])
    """

    kind = "uniform"

    def __init__(self, cov: ArrayLike, bound: float | None = None) -> None:
        super().__init__(cov, bound)
        _check_bound_consistency(self)

    def _law(self, v):
        return UniformLaw(float(np.sqrt(3 * v)))

    def _draw(self, rng, size):
        b = self.component_bounds()
        return rng.uniform(-1.0, 1.0, (size, self.dim)) * b

    def scaled(self, factor):
        return UniformNoise(factor * self.cov)


class TriangularNoise(_ProductNoise):
    """Independent symmetric triangular components on [-b_l, b_l], b_l = sqrt(6 cov_ll).

    Parameters
    ----------
    cov : array_like
        Diagonal covariance W.
    bound : float, optional
        Infinity-norm bound; follows from ``cov``, checked when given.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> sm.TriangularNoise(np.eye(1) / 6).bound
    1.0
    """

    kind = "triangular"

    def __init__(self, cov: ArrayLike, bound: float | None = None) -> None:
        super().__init__(cov, bound)
        _check_bound_consistency(self)

    def _law(self, v):
        return TriangularLaw(float(np.sqrt(6 * v)))

    def _draw(self, rng, size):
        b = self.component_bounds()
        return rng.triangular(-1.0, 0.0, 1.0, (size, self.dim)) * b

    def scaled(self, factor):
        return TriangularNoise(factor * self.cov)


class TruncatedGaussianNoise(_ProductNoise):
    """Independent components N(0, sigma_l^2) truncated to [-bound, bound], variance cov_ll.

    Parameters
    ----------
    cov : array_like
        Diagonal covariance W of the truncated law (sigma_l is solved for so that the variance is cov_ll).
    bound : float
        Truncation point (infinity-norm bound), required.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> w = sm.TruncatedGaussianNoise(np.eye(2) / 144, bound=0.2236)    # the thesis' academic example (§4.2.1)
    >>> draws = w.sample(np.random.default_rng(np.random.SeedSequence(0)), 100_000)
    >>> bool(np.abs(draws).max() <= 0.2236), round(float(draws.var() * 144), 2)
    (True, 1.0)
    """

    kind = "truncated-gaussian"

    def __init__(self, cov: ArrayLike, bound: float) -> None:
        if bound is None:
            raise InputError("bound", "is required for truncated-gaussian noise")
        super().__init__(cov, bound)

    def _law(self, v):
        return TruncatedNormalLaw(truncated_normal_sigma(v, self._given_bound), self._given_bound)

    def _draw(self, rng, size):
        out = np.zeros((size, self.dim))
        for l, law in enumerate(self.laws):
            if law is None:
                continue
            # inverse-CDF sampling: one uniform per draw keeps the stream layout fixed
            u = rng.random(size)
            lo = special.ndtr(-law.half_support / law.sigma)
            out[:, l] = law.sigma * special.ndtri(lo + u * (1 - 2 * lo))
        return np.clip(out, -self._given_bound, self._given_bound)

    def scaled(self, factor):
        # W_bar keeps the support; a larger variance on the same support may be impossible,
        # in which case the bound grows with sqrt(factor) (a wider noise, still conservative).
        b = self._given_bound
        if factor * np.max(np.diag(self.cov)) >= b**2 / 3:
            b = b * np.sqrt(factor)
        return TruncatedGaussianNoise(factor * self.cov, b)


class EmpiricalNoise(NoiseModel):
    """Noise resampled (with replacement) from measured samples, centred to zero mean.

    Parameters
    ----------
    samples : array_like
        Measured noise vectors, one per row (at least 2 rows); their mean is removed.

    Examples
    --------
    >>> import stochmpc as sm
    >>> w = sm.EmpiricalNoise([[0.1], [-0.1], [0.3]])
    >>> w.samples.ravel().round(3).tolist(), round(float(w.cov[0, 0]), 4)
    ([0.0, -0.2, 0.2], 0.0267)
    """

    kind = "empirical"

    def __init__(self, samples: ArrayLike) -> None:
        s = as_matrix("samples", samples)
        if s.shape[0] < 2:
            raise InputError("samples", "needs at least 2 samples (rows)")
        self.samples = s - s.mean(axis=0)
        self.cov = check_covariance("samples", np.atleast_2d(np.cov(self.samples.T, bias=True)))

    @property
    def bound(self):
        return float(np.max(np.abs(self.samples)))

    def component_bounds(self):
        return np.max(np.abs(self.samples), axis=0)

    def _draw(self, rng, size):
        return self.samples[rng.integers(0, self.samples.shape[0], size)]

    def projection_terms(self, a):
        return [(1.0, EmpiricalLaw(np.sort(self.samples @ a)))]

    def scaled(self, factor):
        return EmpiricalNoise(self.samples * np.sqrt(factor))

    def to_dict(self):
        return {"distribution": self.kind, "samples": self.samples.tolist()}


def _check_bound_consistency(noise: _ProductNoise) -> None:
    # 1 %: an engineer's rounded bound (0.0173 for cov 1e-4, whose bound is 0.017320...) is the same law
    if noise._given_bound is not None and not np.isclose(noise._given_bound, noise.bound, rtol=1e-2):
        raise InputError("bound", f"{noise._given_bound:g} is inconsistent with cov for {noise.kind} noise "
                         f"(cov implies a bound of {noise.bound:.6g})")


def make_noise(distribution: str, cov: ArrayLike | None = None, bound: float | None = None, df: float | None = None,
               samples: ArrayLike | None = None, dim: int | None = None) -> NoiseModel:
    """Build a noise model from the case-file keys of ``[noise]``.

    Parameters
    ----------
    distribution : str
        One of ``gaussian``, ``truncated-gaussian``, ``uniform``, ``triangular``, ``student-t``,
        ``empirical``.
    cov : array_like
        True covariance W (a number or list is taken as a diagonal when ``dim`` is given).
    bound : float, optional
        Infinity-norm bound (truncated-gaussian: required; uniform/triangular: checked).
    df : float, optional
        Degrees of freedom of the Student-t (> 2).
    samples : array_like, optional
        Rows of measured noise vectors (empirical).
    dim : int, optional
        Dimension n_w; lets ``cov`` be a number (times identity) or a list (the diagonal).

    Returns
    -------
    NoiseModel
        A :class:`GaussianNoise`, :class:`TruncatedGaussianNoise`, :class:`UniformNoise`,
        :class:`TriangularNoise`, :class:`StudentTNoise` or :class:`EmpiricalNoise`.

    Examples
    --------
    >>> import numpy as np
    >>> import stochmpc as sm
    >>> w = sm.make_noise("uniform", cov=np.eye(2) / 144)
    >>> type(w).__name__, round(w.bound, 4)
    ('UniformNoise', 0.1443)
    >>> sm.make_noise("gaussian", cov=[1e-4, 4e-4], dim=2).cov.tolist()      # a list is the diagonal
    [[0.0001, 0.0], [0.0, 0.0004]]
    """
    if distribution not in DISTRIBUTIONS:
        raise InputError("distribution", f"unknown distribution {distribution!r}; one of {', '.join(DISTRIBUTIONS)}")
    if distribution == "empirical":
        if samples is None:
            raise InputError("samples", "is required for empirical noise")
        return EmpiricalNoise(samples)
    if cov is None:
        raise InputError("cov", f"is required for {distribution} noise")
    if dim is not None:
        dim = as_int("dim", dim, minimum=1)
    cov = check_covariance("cov", cov, dim)
    if distribution == "gaussian":
        return GaussianNoise(cov)
    if distribution == "student-t":
        if df is None:
            raise InputError("df", "is required for student-t noise")
        return StudentTNoise(cov, df)
    if distribution == "uniform":
        return UniformNoise(cov, bound)
    if distribution == "triangular":
        return TriangularNoise(cov, bound)
    return TruncatedGaussianNoise(cov, bound)


__all__ = [
    "DISTRIBUTIONS", "NoiseModel", "GaussianNoise", "StudentTNoise", "UniformNoise", "TriangularNoise",
    "TruncatedGaussianNoise", "EmpiricalNoise", "make_noise", "truncated_normal_sigma",
]
