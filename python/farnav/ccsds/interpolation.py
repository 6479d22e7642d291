"""Lagrange weights and Hermite interpolation of ephemeris samples."""

from __future__ import annotations


import numpy as np


def _lagrange_weights(tn: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Lagrange basis weights (n, m) at times ``t`` (n,) for nodes ``tn`` (n, m)."""
    # Centre the times on the window for conditioning (TT seconds since J2000 are ~4e8).
    c = tn[:, :1]
    x = tn - c
    u = (t[:, None] - c)[:, 0]
    m = tn.shape[1]
    w = np.ones((len(t), m))
    for i in range(m):
        for j in range(m):
            if j != i:
                w[:, i] *= (u - x[:, j]) / (x[:, i] - x[:, j])
    return w


def hermite(tn: np.ndarray, r: np.ndarray, v: np.ndarray, t: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Hermite interpolation of positions with their velocities.

    Args:
        tn: node times (n, m), s.
        r: positions at the nodes (n, m, 3).
        v: velocities at the nodes (n, m, 3) (the derivatives of r).
        t: the times (n,), s.

    Returns:
        (position (n, 3), velocity (n, 3)) of the degree 2m - 1 polynomial through the nodes.
    """
    c0 = tn[:, :1]
    x = tn - c0
    u = t - c0[:, 0]
    n, m = tn.shape
    L = np.ones((n, m))
    dL = np.zeros((n, m))
    cc = np.zeros((n, m))
    for i in range(m):
        for k in range(m):
            if k == i:
                continue
            cc[:, i] += 1.0 / (x[:, i] - x[:, k])
            L[:, i] *= (u - x[:, k]) / (x[:, i] - x[:, k])
            term = 1.0 / (x[:, i] - x[:, k])
            for j in range(m):
                if j != i and j != k:
                    term = term * (u - x[:, j]) / (x[:, i] - x[:, j])
            dL[:, i] += term
    d = u[:, None] - x
    h = (1.0 - 2.0 * cc * d) * L**2
    g = d * L**2
    dh = -2.0 * cc * L**2 + (1.0 - 2.0 * cc * d) * 2.0 * L * dL
    dg = L**2 + d * 2.0 * L * dL
    pos = np.einsum("nk,nkc->nc", h, r) + np.einsum("nk,nkc->nc", g, v)
    vel = np.einsum("nk,nkc->nc", dh, r) + np.einsum("nk,nkc->nc", dg, v)
    return pos, vel
