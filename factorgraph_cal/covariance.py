"""A joint covariance with named parameters: σ by name, correlations, the most correlated pairs
(the covariance object of ROS-Industrial industrial_calibration). Shared by a calibration's Result
and results.json read back (results.load_results)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CORRELATED_PAIRS = 10
"""How many of the most correlated parameter pairs are reported."""


@dataclass(frozen=True)
class Covariance:
    """The joint covariance of the estimated parameters (from gtsam.Marginals)."""

    names: list[str]
    """Parameter names, in the order of the matrix's rows: a1.x … dl1 … (b1.x …)."""
    matrix: np.ndarray
    """The covariance (m²); zero rows and columns for components held by the gauge."""

    @property
    def sigmas(self) -> np.ndarray:
        """Standard deviation of every parameter, in the order of ``names`` (m)."""
        return np.sqrt(np.clip(np.diag(self.matrix), 0, None))

    def sigma(self, name: str) -> float:
        """σ of one parameter by name ('a3.z', 'dl3', 'b1.x'), m."""
        return float(self.sigmas[self.names.index(name)])

    def sigma_of(self) -> dict[str, float]:
        """σ of every parameter, by name."""
        return dict(zip(self.names, map(float, self.sigmas)))

    @property
    def correlation(self) -> np.ndarray:
        """Correlation matrix (0 where a σ is 0)."""
        s = self.sigmas
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.matrix / np.outer(s, s)
        return np.nan_to_num(c)

    def correlated_pairs(self, n: int = CORRELATED_PAIRS) -> list[tuple[str, str, float]]:
        """The n most correlated parameter pairs (name, name, correlation), strongest first."""
        c = self.correlation
        i, j = np.triu_indices(len(self.names), 1)
        order = np.argsort(-np.abs(c[i, j]))[:n]
        return [(self.names[i[k]], self.names[j[k]], float(c[i[k], j[k]])) for k in order]
