"""Probabilistic movement primitives (Paraschos et al. 2013), eqs. (28)-(31) and (35)-(37).

A trajectory of n joints over a phase z = t/T ∈ [0, 1] is a weighted sum of D normalized Gaussian
basis functions per joint (eqs. 28-29)::

    b_d(z) = exp(−(z − c_d)² / (2h)),   φ_d(z) = b_d(z) / Σ_e b_e(z),   c_d = (d − 1)/(D − 1),
    q_j(t) = φ(t/T)ᵀ ω_j,   q̇_j(t) = φ'(t/T)ᵀ ω_j / T,   q̈_j(t) = φ''(t/T)ᵀ ω_j / T²,

with h = (width/(D − 1))² (``width`` = 1: neighbouring bases cross at e^{-1/8} of their peak). The
weight vector ω ∈ R^{Dn} stacks the joints' ω_j; Φ_t is block diagonal with φ(z_t)ᵀ per joint.

* **Fit** (35): ω = (ΦᵀΦ + λI)⁻¹ΦᵀY per joint. The paper's (35) is the plain least-squares
  solution; a small ridge λ keeps it well posed when D approaches the number of samples or the
  trajectory barely excites an edge basis.
* **Distribution** (31): ω ~ N(μ_ω, Σ_ω); the trajectory's mean is Φμ_ω and its variance
  diag(ΦΣ_ωΦᵀ) + σ_y² (the "mean and standard deviation for plots").
* **Weighted update** (36)-(37): μ = Σ w_i ω_i, Σ = Σ w_i (ω_i − μ)(ω_i − μ)ᵀ + εI with the
  weights of eq. (34), normalized to sum 1. The εI (``cov_reg``) keeps Σ positive definite when the
  weights concentrate on a few trajectories (one trajectory alone has Σ = 0 otherwise).
* **Conditioning** on a via point (the start pose): with observation y* = Φ_0 ω + ε, ε ~ N(0, Σ*),
  K = ΣΦ_0ᵀ(Σ* + Φ_0ΣΦ_0ᵀ)⁻¹, μ ← μ + K(y* − Φ_0μ), Σ ← Σ − KΦ_0Σ: the standard Gaussian update, so
  every sampled reference starts where the patient is (to within σ*).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]


def basis(z: Vec, n_basis: int, width: float = 1.0) -> tuple[Vec, Vec, Vec]:
    """φ(z), dφ/dz and d²φ/dz², each (len(z), D), of the normalized Gaussian bases (eq. 28)."""
    z = np.asarray(z, dtype=float)[:, None]
    c = np.linspace(0.0, 1.0, n_basis)[None, :]
    h = (width / max(n_basis - 1, 1)) ** 2
    b = np.exp(-((z - c) ** 2) / (2.0 * h))
    db = -(z - c) / h * b  # d b / dz
    ddb = ((z - c) ** 2 / h**2 - 1.0 / h) * b
    s = b.sum(axis=1, keepdims=True)
    ds = db.sum(axis=1, keepdims=True)
    dds = ddb.sum(axis=1, keepdims=True)
    phi = b / s
    dphi = (db * s - b * ds) / s**2
    # d²(b/s) = (b''s − b s'')/s² − 2 s'(b's − b s')/s³
    ddphi = (ddb * s - b * dds) / s**2 - 2.0 * ds * (db * s - b * ds) / s**3
    return phi, dphi, ddphi


def ridge_fit(phi: Vec, y: Vec, ridge: float) -> Vec:
    """Eq. (35) with a ridge: ω (D·n,) for a trajectory y (N, n) sampled at the rows of φ (N, D)."""
    d = phi.shape[1]
    a = phi.T @ phi + ridge * np.eye(d)
    w = np.linalg.solve(a, phi.T @ np.asarray(y, dtype=float))  # (D, n)
    return np.ascontiguousarray(w.T).reshape(-1)  # joint-major: [ω_1, ω_2, ...]


def weighted_moments(omegas: Vec, weights: Vec, cov_reg: float) -> tuple[Vec, Vec]:
    """Eqs. (36)-(37): the weighted mean and covariance of the rows of ``omegas`` (weights summing to
    1), plus ``cov_reg``·I so that Σ stays positive definite."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    om = np.asarray(omegas, dtype=float)
    mu = w @ om
    dev = om - mu
    cov = (dev * w[:, None]).T @ dev
    cov = 0.5 * (cov + cov.T) + cov_reg * np.eye(om.shape[1])
    return mu, cov


def cost_weights(costs: Vec, temperature: float) -> Vec:
    """Eq. (34): w_i ∝ exp(−S_i/λ_p), normalized. The minimum cost is subtracted first, so the
    largest weight is exp(0) = 1 before normalizing and no cost underflows every weight to 0."""
    s = np.asarray(costs, dtype=float)
    e = np.exp(-(s - s.min()) / temperature)
    return e / e.sum()


@dataclass
class ProMP:
    """A distribution over trajectories of ``n_joints`` joints lasting ``duration_s``."""

    n_basis: int
    n_joints: int
    duration_s: float
    mu: Vec  # (D·n,) joint-major
    cov: Vec  # (D·n, D·n)
    width: float = 1.0

    @property
    def dim(self) -> int:
        return self.n_basis * self.n_joints

    # ------------------------------------------------------------------ construction
    @classmethod
    def fit(
        cls,
        trajectories: list[Vec],
        duration_s: float,
        n_basis: int,
        *,
        ridge: float = 1e-6,
        cov_reg: float = 1e-8,
        width: float = 1.0,
    ) -> ProMP:
        """Fit each trajectory ((N_i, n) on a uniform phase grid 0..1) with (35) and take the
        unweighted moments of the weights: the demonstrations' distribution."""
        omegas = np.stack([fit_weights(y, n_basis, ridge=ridge, width=width) for y in trajectories])
        mu, cov = weighted_moments(omegas, np.ones(len(omegas)), cov_reg)
        return cls(n_basis, trajectories[0].shape[1], duration_s, mu, cov, width)

    # ------------------------------------------------------------------ evaluation
    def phases(self, n: int) -> Vec:
        return np.linspace(0.0, 1.0, n)

    def trajectory(self, omega: Vec, n: int) -> tuple[Vec, Vec, Vec]:
        """q, q̇, q̈ (each (n, n_joints)) of the weights ω on n uniform samples of [0, T]."""
        phi, dphi, ddphi = basis(self.phases(n), self.n_basis, self.width)
        w = np.asarray(omega, dtype=float).reshape(self.n_joints, self.n_basis).T  # (D, n_j)
        t = self.duration_s
        return phi @ w, (dphi @ w) / t, (ddphi @ w) / t**2

    def mean_std(self, n: int) -> tuple[Vec, Vec]:
        """The trajectory's mean and standard deviation on n samples (for plots)."""
        phi, _, _ = basis(self.phases(n), self.n_basis, self.width)
        mean = self.trajectory(self.mu, n)[0]
        std = np.empty_like(mean)
        d = self.n_basis
        for j in range(self.n_joints):
            c = self.cov[j * d : (j + 1) * d, j * d : (j + 1) * d]
            std[:, j] = np.sqrt(np.maximum(np.einsum("nd,de,ne->n", phi, c, phi), 0.0))
        return mean, std

    def sample(self, rng: np.random.Generator, size: int | None = None) -> Vec:
        """ω ~ N(μ_ω, Σ_ω) (Algorithm 3, line 10); Σ is symmetrized and factored by eigenvalues so a
        nearly singular Σ still samples."""
        vals, vecs = np.linalg.eigh(0.5 * (self.cov + self.cov.T))
        root = vecs * np.sqrt(np.maximum(vals, 0.0))
        z = rng.standard_normal((1 if size is None else size, self.dim))
        out = self.mu + z @ root.T
        return out[0] if size is None else out

    def condition(self, z: float, y: Vec, std: float) -> ProMP:
        """The distribution given that the trajectory passes through ``y`` (n_joints,) at phase z
        with observation std ``std`` (module docstring)."""
        phi, _, _ = basis(np.array([z]), self.n_basis, self.width)
        h = np.kron(np.eye(self.n_joints), phi)  # (n_j, D·n_j), the block-diagonal Φ_z
        s = h @ self.cov @ h.T + std**2 * np.eye(self.n_joints)
        k = np.linalg.solve(s, h @ self.cov).T  # Σ hᵀ s⁻¹
        mu = self.mu + k @ (np.asarray(y, dtype=float) - h @ self.mu)
        cov = self.cov - k @ h @ self.cov
        return ProMP(self.n_basis, self.n_joints, self.duration_s, mu, 0.5 * (cov + cov.T), self.width)


def fit_weights(y: Vec, n_basis: int, *, ridge: float = 1e-6, width: float = 1.0) -> Vec:
    """ω of one trajectory y ((N, n) on a uniform phase grid over [0, 1]) by eq. (35)."""
    y = np.asarray(y, dtype=float)
    phi, _, _ = basis(np.linspace(0.0, 1.0, y.shape[0]), n_basis, width)
    return ridge_fit(phi, y, ridge)


def rmse_between(a: Vec, b: Vec) -> float:
    """RMSE over samples and joints of two trajectories (same shape), in their unit."""
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))
