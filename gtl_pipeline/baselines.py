"""Baselines for the trajectory generator: what a network has to beat on the same data.

Both have :class:`~gtl_pipeline.network.TrajectoryNet`'s interface ``predict(tau) -> (X [n, L_T, p],
T [n])`` (numpy, physical units) and are fitted in closed form in well under a second on 1000 tasks.

* :class:`KNNBaseline`: the mean of the ``k`` nearest training trajectories (and durations) in the
  normalised task space (each parameter standardised by the training tasks' mean and std).
* :class:`PolynomialRidge`: a ridge regression of the flattened trajectory and T on all monomials of
  the normalised task up to ``degree``; optionally one fit per side of ``tau[split_index] = split_at``
  (a task parameter across which the solution map is known to jump: the problem bundle's
  ``switch_parameter``, e.g. the swing-up's initial angle, where the swing direction flips).

:func:`fit_baselines` chooses ``k`` / ``degree`` and ``alpha`` on a validation split by the problem's
metric (the ``statistic`` of the norm-inf error on the error channels) and refits the chosen model
on all the data.  No problem is named here: the caller passes the error channels and the split.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from gtl_pipeline.metrics import norm_inf_error

__all__ = ["KNNBaseline", "PolynomialRidge", "BaselineFit", "fit_baselines", "select_knn", "select_ridge"]

_STD_FLOOR = 1e-12


def _as_data(tau, X, T):
    tau = np.asarray(tau, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64).reshape(-1)
    if tau.ndim != 2 or X.ndim != 3 or X.shape[0] != tau.shape[0] or T.shape[0] != tau.shape[0]:
        raise ValueError(f"need tau [n, m], X [n, L_T, p], T [n]; got {tau.shape}, {X.shape}, {T.shape}")
    if tau.shape[0] < 1:
        raise ValueError("need at least one task")
    return tau, X, T


class _Base:
    m: int
    L_T: int
    p: int

    def _tau(self, tau) -> np.ndarray:
        t = np.asarray(tau, dtype=np.float64)
        t = t[None, :] if t.ndim == 1 else t
        if t.ndim != 2 or t.shape[1] != self.m:
            raise ValueError(f"tau must have shape [n, {self.m}], got {t.shape}")
        return t

    def _norm_fit(self, tau: np.ndarray) -> None:
        self.tau_mean = tau.mean(axis=0)
        std = tau.std(axis=0)
        self.tau_std = np.where(std > _STD_FLOOR, std, 1.0)

    def _norm(self, tau: np.ndarray) -> np.ndarray:
        return (tau - self.tau_mean) / self.tau_std


class KNNBaseline(_Base):
    """Mean of the k nearest training trajectories in the standardised task space."""

    def __init__(self, k: int = 5):
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        self.k = int(k)

    def fit(self, tau, X, T) -> "KNNBaseline":
        tau, X, T = _as_data(tau, X, T)
        self.m, self.L_T, self.p = tau.shape[1], X.shape[1], X.shape[2]
        self._norm_fit(tau)
        self._z = self._norm(tau)
        self._Y = X.reshape(len(X), -1)
        self._T = T
        return self

    def neighbours(self, tau, batch_size: int = 1024) -> np.ndarray:
        """Indices [n, k] of the k nearest training tasks (nearest first)."""
        z = self._norm(self._tau(tau))
        k = min(self.k, len(self._z))
        out = np.empty((len(z), k), dtype=np.int64)
        sq = (self._z**2).sum(axis=1)
        for i in range(0, len(z), batch_size):
            zb = z[i : i + batch_size]
            d2 = (zb**2).sum(axis=1)[:, None] + sq[None, :] - 2.0 * zb @ self._z.T
            part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(self._z) else np.tile(
                np.arange(len(self._z)), (len(zb), 1))
            order = np.argsort(np.take_along_axis(d2, part, axis=1), axis=1, kind="stable")
            out[i : i + batch_size] = np.take_along_axis(part, order, axis=1)
        return out

    def predict(self, tau, batch_size: int = 1024) -> tuple[np.ndarray, np.ndarray]:
        idx = self.neighbours(tau, batch_size)
        X = self._Y[idx].mean(axis=1).reshape(len(idx), self.L_T, self.p)
        return X, self._T[idx].mean(axis=1)

    def describe(self) -> dict[str, Any]:
        return {"kind": "knn", "k": self.k}


def monomial_exponents(m: int, degree: int) -> list[tuple[int, ...]]:
    """Index tuples of all monomials of m variables up to ``degree`` (the constant first)."""
    out: list[tuple[int, ...]] = [()]
    for d in range(1, degree + 1):
        out += list(itertools.combinations_with_replacement(range(m), d))
    return out


class PolynomialRidge(_Base):
    """Ridge regression of (X flattened, T) on the monomials of the standardised task up to ``degree``.

    ``alpha`` is relative: the penalty is ``alpha * n`` times the squared coefficients (the constant is
    not penalised). ``split_index``: fit each side of ``tau[:, split_index] < split_at`` apart (a side
    without training tasks uses the fit of all tasks).
    """

    def __init__(self, degree: int = 3, alpha: float = 1e-6, split_index: int | None = None,
                 split_at: float = 0.0):
        if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or not 0 <= degree <= 8:
            raise ValueError(f"degree must be an integer in [0, 8], got {degree!r}")
        if not (isinstance(alpha, (int, float)) and math.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be a finite number >= 0, got {alpha!r}")
        self.degree, self.alpha = int(degree), float(alpha)
        self.split_index = None if split_index is None else int(split_index)
        self.split_at = float(split_at)

    def features(self, tau) -> np.ndarray:
        z = self._norm(self._tau(tau))
        cols = [np.ones(len(z))] + [np.prod(z[:, list(e)], axis=1) for e in self._exps[1:]]
        return np.stack(cols, axis=1)

    def _solve(self, F: np.ndarray, Y: np.ndarray) -> np.ndarray:
        n, f = F.shape
        reg = np.full(f, self.alpha * max(n, 1))
        reg[0] = 0.0
        A = F.T @ F + np.diag(reg)
        try:
            return np.linalg.solve(A, F.T @ Y)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(F, Y, rcond=None)[0]

    def _side(self, tau: np.ndarray) -> np.ndarray:
        return (tau[:, self.split_index] >= self.split_at).astype(np.int64)

    def fit(self, tau, X, T) -> "PolynomialRidge":
        tau, X, T = _as_data(tau, X, T)
        self.m, self.L_T, self.p = tau.shape[1], X.shape[1], X.shape[2]
        if self.split_index is not None and not -self.m <= self.split_index < self.m:
            raise ValueError(f"split_index {self.split_index} out of range for m={self.m}")
        self._norm_fit(tau)
        self._exps = monomial_exponents(self.m, self.degree)
        F = self.features(tau)
        Y = np.concatenate([X.reshape(len(X), -1), T[:, None]], axis=1)
        self._coef_all = self._solve(F, Y)
        self._coef = {}
        if self.split_index is not None:
            side = self._side(tau)
            for s in (0, 1):
                sel = side == s
                self._coef[s] = self._solve(F[sel], Y[sel]) if sel.any() else self._coef_all
        return self

    def predict(self, tau, batch_size: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        tau = self._tau(tau)
        F = self.features(tau)
        if self.split_index is None:
            Y = F @ self._coef_all
        else:
            side = self._side(tau)
            Y = np.where(side[:, None] == 1, F @ self._coef[1], F @ self._coef[0])
        return Y[:, :-1].reshape(len(tau), self.L_T, self.p), Y[:, -1].copy()

    def describe(self) -> dict[str, Any]:
        return {"kind": "ridge", "degree": self.degree, "alpha": self.alpha, "split_index": self.split_index,
                "split_at": self.split_at}


# ------------------------------------------------------------------------------------ selection
@dataclass
class BaselineFit:
    name: str
    model: Any  # fitted on all the data given to fit_baselines
    params: dict[str, Any]
    val_metric: float  # statistic of the validation norm-inf error of the chosen parameters
    scores: list[dict[str, Any]] = field(default_factory=list)  # every candidate's validation score


def _score(model, tau_va, X_va, channels, statistic) -> float:
    Xp, _ = model.predict(tau_va)
    e = norm_inf_error(Xp, X_va, channels)
    return float(np.median(e) if statistic == "median" else np.mean(e))


def _split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    n_val = max(1, int(round(val_fraction * n)))
    if n - n_val < 1:
        raise ValueError(f"{n} tasks are too few for a validation split")
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def select_knn(tau, X, T, channels: Sequence[int] | None, ks: Sequence[int] = (1, 2, 3, 5, 8, 13, 21),
               val_fraction: float = 0.1, seed: int = 0, statistic: str = "median") -> BaselineFit:
    """k chosen on a validation split by the metric, then refitted on all the data."""
    tau, X, T = _as_data(tau, X, T)
    tr, va = _split(len(tau), val_fraction, seed)
    scores = []
    for k in ks:
        if k > len(tr):
            continue
        s = _score(KNNBaseline(k).fit(tau[tr], X[tr], T[tr]), tau[va], X[va], channels, statistic)
        scores.append({"k": int(k), "val_metric": s})
    best = min(scores, key=lambda r: r["val_metric"])
    return BaselineFit(f"knn_k{best['k']}", KNNBaseline(best["k"]).fit(tau, X, T), {"k": best["k"]},
                       best["val_metric"], scores)


def select_ridge(tau, X, T, channels: Sequence[int] | None, split_index: int | None = None,
                 degrees: Sequence[int] = (1, 2, 3, 4), alphas: Sequence[float] = (1e-8, 1e-6, 1e-4, 1e-2),
                 val_fraction: float = 0.1, seed: int = 0, statistic: str = "median") -> BaselineFit:
    """Degree and alpha chosen on a validation split by the metric, then refitted on all the data."""
    tau, X, T = _as_data(tau, X, T)
    tr, va = _split(len(tau), val_fraction, seed)
    scores = []
    for d in degrees:
        for a in alphas:
            model = PolynomialRidge(d, a, split_index).fit(tau[tr], X[tr], T[tr])
            scores.append({"degree": int(d), "alpha": float(a), "val_metric": _score(model, tau[va], X[va],
                                                                                      channels, statistic)})
    best = min(scores, key=lambda r: r["val_metric"])
    tag = f"poly{best['degree']}" + ("" if split_index is None else "_split")
    model = PolynomialRidge(best["degree"], best["alpha"], split_index).fit(tau, X, T)
    return BaselineFit(tag, model, {"degree": best["degree"], "alpha": best["alpha"], "split_index": split_index},
                       best["val_metric"], scores)


def fit_baselines(tau, X, T, channels: Sequence[int] | None, split_index: int | None = None,
                  val_fraction: float = 0.1, seed: int = 0, statistic: str = "median") -> list[BaselineFit]:
    """kNN, a polynomial ridge fit and (with ``split_index``) the same fit per side of that parameter."""
    kw = {"val_fraction": val_fraction, "seed": seed, "statistic": statistic}
    out = [select_knn(tau, X, T, channels, **kw), select_ridge(tau, X, T, channels, None, **kw)]
    if split_index is not None:
        out.append(select_ridge(tau, X, T, channels, split_index, **kw))
    return out
