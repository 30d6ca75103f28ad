"""Least squares over planes and global parameters: the points several flight lines saw of one
surface must lie on one plane.

Observation equation of point i on plane k (unit normal n_k, through c_k + rho_k n_k)::

    r_i = n_k . (p_i(x) - c_k) - rho_k

where p_i(x) is the georeferenced point as a function of the global parameters x (the lidar's
mounting, or trajectory corrections: the caller's model gives p and n . dp/dx). Plane k has
three parameters: two tilts (a, b) of its normal in the tangent basis (u_k, v_k), n_k <-
normalize(n_k + a u_k + b v_k), and the offset rho_k.

Stochastic model. A point's residual has variance sigma_p^2 / w_i (range noise; w_i a robust
Cauchy weight) and all points of one (plane, line) group share one offset of variance s_g^2 =
sigma_g^2 + v_g: the trajectory's error during the few seconds that line saw that patch, v_g
what the caller propagates from the trajectory's own covariance (its attitude sd times the
range: far patches share larger errors) and sigma_g^2 what the residuals show beyond it. Within
a group Sigma = diag(sigma_p^2 / w) + s_g^2 11^T, whose inverse is closed-form (Sherman-Morrison):
Sigma^-1 = diag(a) - c a a^T with a_i = w_i / sigma_p^2, c = s_g^2 / (1 + s_g^2 sum a).
Without the shared offset, a thousand points of one patch would count as a thousand independent
measurements of what is one trajectory error, and the standard deviations would be optimistic
by the square root of the points per patch. sigma_p and sigma_g are estimated from the residuals
at every iteration (robustly: median absolute deviations); whole groups far from their plane get
a Cauchy weight too (a patch of another surface that happened to pass the association).

Solution: Gauss-Newton with Levenberg-Marquardt damping on the global parameters; the plane
parameters are eliminated plane by plane (3x3 blocks, Schur complement), so the reduced normal
matrix N of the global parameters is what the flight's geometry determines about them once every
plane may move. Optional Gaussian priors P on global parameters (the strip adjustment's trajectory
uncertainty; diagonal) are added after the elimination: Cov(x) = k (N + P)^-1, k the Cauchy
M-estimator's factor E[psi^2] E[w] / E[psi']^2 from the standardized residuals (sigma_p is
estimated robustly, so k is about 1 for Gaussian noise; sigma_0^2 = r^T Sigma^-1 r / dof is
reported but not used: the robust weights shrink it below 1 even for Gaussian noise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numba as nb
import numpy as np
from threadpoolctl import threadpool_limits

from aeromap.cloud.planes import Planes
from aeromap.robust import robust_sd

CAUCHY_C = 2.385  # Cauchy constant with 95 % efficiency at the normal distribution


@dataclass
class Adjustment:
    """Result: global parameters ``x`` with covariance ``cov`` (zero rows/columns for those held
    fixed), the reduced normal matrix ``normal_matrix`` of the estimated ones (information from
    the planes alone) and their ``prior_information``, how far each parameter moves the points
    along their planes' normals per unit (``jacobian_scale``), the planes' normals and offsets, the
    per-point residuals and weights, and the noise levels found."""

    x: np.ndarray
    cov: np.ndarray
    estimated: np.ndarray
    normal_matrix: np.ndarray
    prior_information: np.ndarray
    jacobian_scale: np.ndarray  # per global parameter: RMS over the points it moves of |n . dp/dx|
    cov_robust: np.ndarray | None  # cluster-robust (sandwich) covariance, when clusters were given
    plane_normal: np.ndarray
    plane_offset: np.ndarray
    residual: np.ndarray
    weight: np.ndarray
    group_weight: np.ndarray
    sigma_point: float
    sigma_group: float
    sigma0: float
    iterations: int
    converged: bool

    @property
    def sd(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def correlation(self) -> np.ndarray:
        sd = self.sd
        with np.errstate(invalid="ignore", divide="ignore"):
            c = self.cov / np.outer(sd, sd)
        return np.where(np.outer(sd, sd) > 0, c, 0.0)


@nb.njit(cache=True)
def _normal_equations(group_start, group_plane, cols, r, a, Jp, Jg, group_w, sigma_g2, Npp, Npg, bp, Ngg, bg,
                      group_b):
    """Accumulate the normal equations of the (plane, line) groups (and each group's right-hand side
    ``group_b``: 3 plane entries then its q global columns); returns r^T Sigma^-1 r."""
    q = Jg.shape[1]
    nl = 3 + q
    A = np.empty((nl, nl))
    S = np.empty(nl)
    b = np.empty(nl)
    J = np.empty(nl)
    cost = 0.0
    for g in range(len(group_start) - 1):
        A[:, :] = 0.0
        S[:] = 0.0
        b[:] = 0.0
        sr = 0.0
        sa = 0.0
        rr = 0.0
        for i in range(group_start[g], group_start[g + 1]):
            ai = a[i]
            J[0], J[1], J[2] = Jp[i, 0], Jp[i, 1], Jp[i, 2]
            for u in range(q):
                J[3 + u] = Jg[i, u]
            for u in range(nl):
                aj = ai * J[u]
                S[u] += aj
                b[u] += aj * r[i]
                for v in range(u, nl):
                    A[u, v] += aj * J[v]
            sr += ai * r[i]
            sa += ai
            rr += ai * r[i] * r[i]
        c = sigma_g2[g] / (1.0 + sigma_g2[g] * sa)
        wg = group_w[g]
        k = group_plane[g]
        for u in range(nl):
            bu = wg * (b[u] - c * S[u] * sr)
            group_b[g, u] = bu
            if u < 3:
                bp[k, u] += bu
            else:
                bg[cols[g, u - 3]] += bu
            for v in range(u, nl):
                e = wg * (A[u, v] - c * S[u] * S[v])
                if u < 3 and v < 3:
                    Npp[k, u, v] += e
                    if u != v:
                        Npp[k, v, u] += e
                elif u < 3:
                    Npg[k, u, cols[g, v - 3]] += e
                else:
                    cu, cv = cols[g, u - 3], cols[g, v - 3]
                    Ngg[cu, cv] += e
                    if cu != cv:
                        Ngg[cv, cu] += e
        cost += wg * (rr - c * sr * sr)
    return cost


def tangent_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) orthogonal to each normal and to each other."""
    helper = np.where(np.abs(normal[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normal, u)


class _Problem:
    """The fixed structure of one adjustment and the evaluation of its residuals."""

    def __init__(self, planes: Planes, model: Callable, columns: np.ndarray, n_global: int, group_variance):
        self.planes, self.model, self.columns, self.n_global = planes, model, np.ascontiguousarray(columns), n_global
        self.group_variance = np.zeros(len(planes.group_plane)) if group_variance is None else \
            np.asarray(group_variance, np.float64)
        self.plane_of_point = planes.plane_of_point
        self.group_of_point = planes.group_of_point
        self.group_size = np.diff(planes.group_start)
        lines_per_plane = np.bincount(planes.group_plane, minlength=planes.count)
        self.mean_correction = lines_per_plane[planes.group_plane] / np.maximum(lines_per_plane[planes.group_plane] - 1, 1)

    def residuals(self, x, normal, offset, jacobian: bool = False):
        """Residuals (m,), points relative to their plane centroids (m, 3), and with ``jacobian`` the
        derivatives along the normals by the local global parameters (m, q)."""
        k = self.plane_of_point
        if jacobian:
            p, J = self.model(x, normal[k])
        else:
            p, J = self.model(x), None
        rel = p - self.planes.centroid[k]
        r = np.einsum("ij,ij->i", rel, normal[k]) - offset[k]
        return r, rel, J

    def group_means(self, r):
        return np.bincount(self.group_of_point, weights=r, minlength=len(self.group_size)) / np.maximum(self.group_size, 1)

    def noise(self, r):
        """sigma_p (within groups) and sigma_g (between), robustly, from residuals."""
        mean_g = self.group_means(r)
        d = r - mean_g[self.group_of_point]
        n_bar = float(np.mean(self.group_size))
        sigma_p = robust_sd(d) * np.sqrt(n_bar / max(n_bar - 1.0, 1.0))
        spread = robust_sd(mean_g * np.sqrt(self.mean_correction)) ** 2 - \
            float(np.median(sigma_p ** 2 / self.group_size + self.group_variance))
        return max(sigma_p, 1e-6), float(np.sqrt(max(spread, 0.0))), mean_g, d

    def weights(self, r, sigma_p, sigma_g, mean_g, d):
        a = 1.0 / (1.0 + (d / (CAUCHY_C * sigma_p)) ** 2) / sigma_p ** 2
        sd_mean = np.sqrt(sigma_g ** 2 + self.group_variance + sigma_p ** 2 / self.group_size)
        group_w = 1.0 / (1.0 + (mean_g / (CAUCHY_C * sd_mean)) ** 2)
        return a, group_w

    def normal_equations(self, r, rel, Jg, normal, a, group_w, sigma_g):
        """From :meth:`residuals` (with ``jacobian``) at the current estimate."""
        k = self.plane_of_point
        u, v = tangent_basis(normal)
        Jp = np.stack([np.einsum("ij,ij->i", rel, u[k]), np.einsum("ij,ij->i", rel, v[k]), -np.ones(len(r))], 1)
        Jg = np.ascontiguousarray(Jg)
        K, m = self.planes.count, self.n_global
        Npp, Npg, bp = np.zeros((K, 3, 3)), np.zeros((K, 3, m)), np.zeros((K, 3))
        Ngg, bg = np.zeros((m, m)), np.zeros(m)
        self.group_b = np.zeros((len(self.group_size), 3 + Jg.shape[1]))
        cost = _normal_equations(self.planes.group_start, self.planes.group_plane, self.columns, r, a, Jp, Jg,
                                 group_w, sigma_g ** 2 + self.group_variance, Npp, Npg, bp, Ngg, bg, self.group_b)
        return cost, (Npp, Npg, bp, Ngg, bg), u, v, Jg

    def cluster_scores(self, blocks, inv, est, clusters) -> np.ndarray:
        """Per cluster of groups: the sum of its groups' gradient contributions with the plane
        parameters projected out (clusters, estimated parameters)."""
        Npg = blocks[1]
        k = self.planes.group_plane
        t = np.einsum("gij,gj->gi", inv[k], self.group_b[:, :3])
        score = -np.einsum("gim,gi->gm", Npg[k], t)
        np.add.at(score, (np.arange(len(k))[:, None], self.columns), self.group_b[:, 3:])
        ids, which = np.unique(clusters, return_inverse=True)
        out = np.zeros((len(ids), self.n_global))
        np.add.at(out, which, score)
        return out[:, est]

    def jacobian_scale(self, Jg) -> np.ndarray:
        cols = self.columns[self.group_of_point]
        total = np.bincount(cols.ravel(), weights=(Jg ** 2).ravel(), minlength=self.n_global)
        count = np.bincount(cols.ravel(), minlength=self.n_global)
        return np.sqrt(total / np.maximum(count, 1))

    def cost(self, x, normal, offset, a, group_w, sigma_g):
        r, _, _ = self.residuals(x, normal, offset)
        sa = np.bincount(self.group_of_point, weights=a, minlength=len(self.group_size))
        sr = np.bincount(self.group_of_point, weights=a * r, minlength=len(self.group_size))
        rr = np.bincount(self.group_of_point, weights=a * r * r, minlength=len(self.group_size))
        s2 = sigma_g ** 2 + self.group_variance
        c = s2 / (1.0 + s2 * sa)
        return float(np.sum(group_w * (rr - c * sr * sr)))


def _reduce(blocks, est):
    """Eliminate the planes: the reduced normal matrix and right-hand side of the estimated globals,
    and what is needed to back-substitute the plane updates."""
    Npp, Npg, bp, Ngg, bg = blocks
    ridge = 1e-12 * np.trace(Npp, axis1=1, axis2=2)[:, None, None] * np.eye(3)
    inv = np.linalg.inv(Npp + ridge)
    Npg_e = Npg[:, :, est]
    T = inv @ Npg_e
    flat = Npg_e.reshape(-1, len(est))
    N = Ngg[np.ix_(est, est)] - flat.T @ T.reshape(-1, len(est))
    b = bg[est] - flat.T @ np.einsum("kij,kj->ki", inv, bp).reshape(-1)
    return 0.5 * (N + N.T), b, inv, Npg_e


def _sandwich(prob: _Problem, blocks, inv, est, clusters, H_inv) -> np.ndarray:
    """Cluster-robust covariance H^-1 (sum_c s_c s_c^T) H^-1 of the estimated parameters, s_c the
    clusters' scores. Clusters are what shares an error the model treats as independent (the
    flight lines: one trajectory error while each was flown). Scaled by C / (C - 1) for the number
    of clusters, by L / (L - 1) for the part of each cluster's error the planes absorb (L: mean
    clusters per plane), and by (t_0.975,C-1 / z_0.975)^2 since C clusters estimate a variance only
    so well (a flight of four lines: 1.6x in standard deviation, of forty: 1.01x)."""
    scores = prob.cluster_scores(blocks, inv, est, clusters)
    n_clusters = len(scores)
    pairs = np.unique(np.stack([prob.planes.group_plane, clusters]), axis=1)
    per_plane = np.bincount(pairs[0], minlength=prob.planes.count)
    L = float(np.mean(per_plane[prob.planes.group_plane]))
    factor = n_clusters / max(n_clusters - 1, 1) * L / max(L - 1.0, 1.0) * _few_clusters(n_clusters) ** 2
    return factor * H_inv @ (scores.T @ scores) @ H_inv


def _few_clusters(n_clusters: int) -> float:
    """How much wider a 95 % interval is with a variance estimated from ``n_clusters`` clusters
    (Student t, n - 1 degrees of freedom) than with a known one."""
    from scipy.stats import norm, t

    return float(t.ppf(0.975, max(n_clusters - 1, 1)) / norm.ppf(0.975))


def _m_estimator_factor(u: np.ndarray) -> float:
    """Covariance factor of the Cauchy M-estimator relative to the weighted normal matrix, from the
    standardized residuals u: E[psi^2] E[w] / E[psi']^2 (about 1 for Gaussian residuals; larger with
    heavy tails). The a-posteriori variance factor r^T W r / dof would be wrong here: the robust
    weights shrink it even for perfectly Gaussian residuals."""
    z = (u / CAUCHY_C) ** 2
    w = 1.0 / (1.0 + z)
    psi = u * w
    dpsi = (1.0 - z) * w ** 2
    return float(np.mean(psi ** 2) * np.mean(w) / max(np.mean(dpsi), 1e-3) ** 2)


def _ridge(N: np.ndarray) -> np.ndarray:
    return 1e-12 * max(float(np.trace(N)) / max(len(N), 1), 1e-300) * np.eye(len(N))


def adjust(planes: Planes, model: Callable, columns: np.ndarray, x0: np.ndarray, estimate: np.ndarray, *,
           prior_information: np.ndarray | None = None, clusters: np.ndarray | None = None,
           group_variance: np.ndarray | None = None, max_iterations: int = 30,
           tolerance: float = 1e-2) -> Adjustment:
    """Robust Gauss-Newton / Levenberg-Marquardt over the planes and the global parameters.

    ``model(x) -> p (m, 3)``: the points of ``planes.point`` (in that order) for parameters x;
    ``model(x, normal) -> (p, J)`` with J (m, q) = normal . dp/dx, the derivatives along the points'
    plane normals (m, 3) by the q global parameters whose indices, per (plane, line) group, are
    ``columns`` (G, q). ``estimate`` (bool, n_global) selects the parameters to adjust (the others stay at
    ``x0``); ``prior_information`` (n_global: 1/sd^2, 0 for none) adds a Gaussian prior of zero mean
    (the parameters are corrections). ``clusters`` (G,) labels the groups that share an error the
    model does not describe (flight lines) for the cluster-robust covariance ``cov_robust``;
    ``group_variance`` (G,) m^2 the a-priori variance of each group's shared offset. Converged when every
    step is below ``tolerance`` standard deviations.
    """
    with threadpool_limits(1):  # small dense matrices: BLAS threads only contend with the numba kernels
        return _adjust(planes, model, columns, x0, estimate, prior_information, clusters, group_variance,
                       max_iterations, tolerance)


def _adjust(planes, model, columns, x0, estimate, prior_information, clusters, group_variance, max_iterations,
            tolerance) -> Adjustment:
    x = np.asarray(x0, np.float64).copy()
    est = np.flatnonzero(np.asarray(estimate, bool))
    prob = _Problem(planes, model, columns, len(x), group_variance)
    normal, offset = planes.normal.copy(), np.zeros(planes.count)
    prior_info = np.zeros(len(est)) if prior_information is None else np.asarray(prior_information, np.float64)[est]
    lam = 1e-4
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        r, rel, J = prob.residuals(x, normal, offset, jacobian=True)
        sigma_p, sigma_g, mean_g, d = prob.noise(r)
        a, group_w = prob.weights(r, sigma_p, sigma_g, mean_g, d)
        cost, blocks, u, v, _ = prob.normal_equations(r, rel, J, normal, a, group_w, sigma_g)
        N, b, inv, Npg_e = _reduce(blocks, est)
        N_prior = N + np.diag(prior_info)
        b_prior = b + prior_info * x[est]
        while True:
            damped = N_prior + lam * np.diag(np.maximum(np.diag(N_prior), 1e-12))
            step = np.linalg.solve(damped, -b_prior) if len(est) else np.zeros(0)
            dplane = -np.einsum("kij,kj->ki", inv, blocks[2] + np.einsum("kim,m->ki", Npg_e, step))
            x_new = x.copy()
            x_new[est] += step
            n_new = normal + dplane[:, :1] * u + dplane[:, 1:2] * v
            n_new /= np.linalg.norm(n_new, axis=1, keepdims=True)
            o_new = offset + dplane[:, 2]
            prior_cost = float(np.sum(prior_info * x_new[est] ** 2))
            new_cost = prob.cost(x_new, n_new, o_new, a, group_w, sigma_g) + prior_cost
            old_cost = cost + float(np.sum(prior_info * x[est] ** 2))
            if new_cost <= old_cost * (1 + 1e-12) or lam > 1e8:
                break
            lam *= 8.0
        x, normal, offset = x_new, n_new, o_new
        lam = max(lam / 4.0, 1e-9)
        sd = np.sqrt(np.maximum(np.diag(np.linalg.inv(N_prior + _ridge(N_prior))), 0.0)) if len(est) else np.zeros(0)
        if np.all(np.abs(step) <= tolerance * sd) and it > 1:
            converged = True
            break
    r, rel, J = prob.residuals(x, normal, offset, jacobian=True)
    sigma_p, sigma_g, mean_g, d = prob.noise(r)
    a, group_w = prob.weights(r, sigma_p, sigma_g, mean_g, d)
    cost, blocks, _, _, Jg = prob.normal_equations(r, rel, J, normal, a, group_w, sigma_g)
    N, _, inv, _ = _reduce(blocks, est)
    dof = max(len(r) - 3 * planes.count - len(est), 1)
    sigma0 = float(np.sqrt(cost / dof))
    factor = _m_estimator_factor(d / sigma_p)
    cov = np.zeros((len(x), len(x)))
    cov_robust = None
    if len(est):
        H_inv = np.linalg.pinv(N + np.diag(prior_info))
        cov[np.ix_(est, est)] = factor * H_inv
        if clusters is not None:
            cov_robust = np.zeros_like(cov)
            cov_robust[np.ix_(est, est)] = _sandwich(prob, blocks, inv, est, np.asarray(clusters), H_inv)
    mask = np.zeros(len(x), bool)
    mask[est] = True
    return Adjustment(x=x, cov=cov, estimated=mask, normal_matrix=N, prior_information=prior_info,
                      jacobian_scale=prob.jacobian_scale(Jg),
                      plane_normal=normal, plane_offset=offset,
                      cov_robust=cov_robust, residual=r, weight=a * sigma_p ** 2, group_weight=group_w, sigma_point=sigma_p,
                      sigma_group=sigma_g, sigma0=sigma0, iterations=it, converged=converged)
