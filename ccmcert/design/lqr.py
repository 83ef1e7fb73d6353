"""LQR on the linearization at x*: the prestabilizing gain of the controller and its Riccati
metric (docs/theory.md, section 8), and the plain LQR baseline of `simulate --compare lqr`."""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch

DTYPE = torch.float64


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, shift: float = 0.0):
    """LQR gain K and Riccati solution X for (A + shift I, B): the closed loop A - B K then
    has every eigenvalue's real part below -shift (prescribed degree of stability)."""
    As = A + shift * np.eye(A.shape[0])
    X = scipy.linalg.solve_continuous_are(As, B, Q, R)
    K = np.linalg.solve(R, B.T @ X)
    return K, X


def weights(spec) -> tuple[np.ndarray, np.ndarray]:
    """Q and R of controller.lqr (validated by spec: diagonals are expanded), else identities."""
    Q = np.asarray(spec.controller.lqr.get("Q", np.eye(spec.n)), dtype=float)
    R = np.asarray(spec.controller.lqr.get("R", np.eye(spec.m)), dtype=float)
    return Q, R


def linearization(spec) -> tuple[np.ndarray, np.ndarray]:
    """A = df/dx(x*) + sum_j u*_j dg_j/dx(x*) and B = g(x*), at the nominal parameters."""
    plant = spec.plant
    xs, us = plant.x_star[None], plant.u_star[None]
    A = plant.jacobian(xs)[0] + plant.input_jacobian(xs, us)[0]
    return A.numpy(), np.asarray(spec.g, dtype=float)


def prestabilizing(spec, rho: float) -> tuple[torch.Tensor, torch.Tensor] | None:
    """K and the normalised Riccati metric M0 of an LQR with prescribed degree of stability 1.5 rho;
    if the linearization cannot reach it, a weaker one (1.05 rho, then 0), and failing that None:
    training and the verifier then say what holds (an uncontrollable mode slower than rho makes
    the claim false at x*)."""
    A, B = linearization(spec)
    Q, R = weights(spec)
    for shift in (1.5 * rho, 1.05 * rho, 0.0):
        try:
            K, X = lqr(A, B, Q, R, shift=shift)
        except (np.linalg.LinAlgError, ValueError):
            continue
        if np.all(np.isfinite(K)) and np.all(np.isfinite(X)):
            return torch.tensor(K, dtype=DTYPE), torch.tensor(_scaled(X, spec.certificate.eps), dtype=DTYPE)
    return None


def _scaled(X: np.ndarray, eps: float) -> np.ndarray:
    """The Riccati matrix scaled to lambda_max 1, or, where that leaves lambda_min below 1.5 eps,
    to lambda_min 1.5 eps: the metric M = P'P + eps I reproduces it only while lambda_min > eps
    (below, the small eigenvalues were lost to eps I, and the metric of an X with condition
    number above 1/eps no longer contracted at x*: quadrotor2d, cond 663)."""
    ev = np.linalg.eigvalsh(X)
    M0 = X / ev[-1]
    low = ev[0] / ev[-1]
    return M0 * (1.5 * eps / low) if low < 1.5 * eps else M0


def plain_gain(spec) -> np.ndarray:
    """K of the plain (unshifted) LQR u = u* - K (x - x*); raises LinAlgError or ValueError where
    the linearization is not stabilizable."""
    A, B = linearization(spec)
    Q, R = weights(spec)
    return lqr(A, B, Q, R)[0]
