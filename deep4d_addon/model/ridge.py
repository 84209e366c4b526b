"""Ridge regression with its penalty chosen by k-fold cross-validation (numpy only): eval's linear baselines
and the training starts (the landmark base, the appearance part's first coefficients) share it."""
from __future__ import annotations

import numpy as np

__all__ = ["RIDGE_BIAS", "RidgeCV"]

RIDGE_BIAS = 100.0      # the constant feature standing in for the intercept (its penalty becomes negligible)


class RidgeCV:
    """Ridge regression X -> Y with the penalty chosen by k-fold cross-validation, in closed form.

    Each fold's validation error is computed from the Gram matrices alone, so trying many penalties costs
    a few D x D x M products per fold however many frames there are.
    """

    def __init__(self, folds: int = 5, grid=None, seed: int = 0):
        self.folds = folds
        self.grid = np.logspace(-7, 1, 17) if grid is None else np.asarray(grid)
        self.seed = seed

    def fit(self, X: np.ndarray, Y: np.ndarray) -> "RidgeCV":
        X = self._design(X)
        Y = np.asarray(Y, dtype=np.float64)
        N = len(X)
        folds = min(self.folds, N)
        fold_of = np.random.default_rng(self.seed).permutation(N) % max(folds, 1)
        G = X.T @ X
        H = X.T @ Y
        scale = max(np.trace(G[:-1, :-1]) / max(G.shape[0] - 1, 1), 1e-30)   # the features', not the bias's
        errs = np.zeros(len(self.grid))
        if folds >= 2:
            for f in range(folds):
                m = fold_of == f
                Gf, Hf = X[m].T @ X[m], X[m].T @ Y[m]
                yy = float((Y[m] ** 2).sum())
                evals, Q = np.linalg.eigh(G - Gf)
                Z = Q.T @ (H - Hf)                       # (D, M)
                A = Q.T @ Hf                             # (D, M)
                M_ = Q.T @ Gf @ Q                        # (D, D)
                S = Z @ Z.T                              # (D, D)
                za = (Z * A).sum(axis=1)                 # (D,)
                for i, lam in enumerate(self.grid):
                    d = 1.0 / (np.maximum(evals, 0.0) + lam * scale)
                    errs[i] += yy - 2.0 * float((d * za).sum()) + float((M_ * S * np.outer(d, d)).sum())
            best = int(np.argmin(errs))
        else:
            best = len(self.grid) // 2
        self.lam = float(self.grid[best])
        self.W = np.linalg.solve(G + self.lam * scale * np.eye(G.shape[0]), H)
        return self

    @staticmethod
    def _design(X):
        X = np.asarray(X, dtype=np.float64)
        return np.concatenate([X, np.full((len(X), 1), RIDGE_BIAS)], axis=1)

    def predict(self, X: np.ndarray) -> np.ndarray:
        return (self._design(X) @ self.W).astype(np.float32)
