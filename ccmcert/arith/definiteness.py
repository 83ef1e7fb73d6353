"""Definiteness tests for a symmetric interval matrix [C - R, C + R] in centre-radius form
(docs/theory.md, section 5.2): the majorant lambda_max(diag C + |offdiag C| + R), Rohn's exact
vertex test, and the radius sums the structured test builds R from. Every bound carries the
eigenvalue solver's error and fails closed (inf) on non-finite data.
"""

from __future__ import annotations

import itertools

import torch

from ccmcert.arith._rounding import TINY, UNIT, eig_slack

DTYPE = torch.float64
Tensor = torch.Tensor
ROHN_MAX_N = 8  # Rohn's test costs 2^(n-1) eigenvalue problems per box


SIGNIFICANT = 1e-9  # weights below this share of the batch's largest get the cheap bound


def sym_abs_terms(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """An entry-wise upper bound of sum_{i,j} w[:, i, j] |a_i b_j^T + b_j a_i^T| with
    a (B, n, I), b (B, n, J), w (B, I, J) >= 0.

    Exact (each rank-two term's absolute value) for the pairs (i, j) whose weight is
    significant somewhere in the batch; for the others, |a_i b_j^T + b_j a_i^T| <=
    |a_i| |b_j|^T + |b_j| |a_i|^T, which sums by matrix products. Constant entries of df/dx
    carry only round-off-sized weights, so on sparse Jacobians most pairs take the cheap path."""
    peak = w.amax(0)  # (I, J)
    sig = (peak > SIGNIFICANT * peak.max()) | ~torch.isfinite(peak)
    ii, jj = sig.nonzero(as_tuple=True)
    R = torch.zeros(a.shape[0], a.shape[1], b.shape[1], dtype=a.dtype)
    if ii.numel():
        T = torch.einsum("bpk,bqk->bkpq", a[:, :, ii], b[:, :, jj])
        T = (T + T.transpose(-1, -2)).abs()
        R = torch.einsum("bk,bkpq->bpq", w[:, ii, jj], T)
    if ii.numel() < sig.numel():
        rest = torch.where(sig, torch.zeros_like(w), w)
        A, Bm = a.abs(), b.abs()
        cheap = A @ rest @ Bm.transpose(-1, -2)
        R = R + cheap + cheap.transpose(-1, -2)
    return R


def rohn_lambda_max(C: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """max over sign vectors z (z_1 = 1) of lambda_max(C + T_z R T_z): exact lambda_max bound
    of the symmetric interval matrix [C - R, C + R] (Rohn 1994)."""
    n = C.shape[-1]
    signs = torch.tensor([(1.0,) + s for s in itertools.product((1.0, -1.0), repeat=n - 1)], dtype=DTYPE)
    zz = signs.unsqueeze(-1) * signs.unsqueeze(-2)  # (S, n, n)
    mats = C.unsqueeze(1) + zz.unsqueeze(0) * R.unsqueeze(1)  # (B, S, n, n)
    lam = torch.linalg.eigvalsh(mats)[..., -1]
    norm = mats.flatten(-2).norm(dim=-1)
    lam = torch.where(torch.isfinite(mats).flatten(-2).all(-1), lam + 16 * n * UNIT * norm + TINY,
                      torch.full_like(lam, float("inf")))  # eigvalsh may hide a NaN
    return lam.max(dim=1).values


def majorant_lambda_max(C: Tensor, R: Tensor) -> Tensor:
    """An upper bound of lambda_max over [C - R, C + R] (B, n, n), R >= 0 symmetric.

    For every unit v and symmetric E with |E| <= R: v^T (C + E) v <= |v|^T X |v| with
    X = diag(C) + |offdiag(C)| + R, so lambda_max <= lambda_max(X) (X has non-negative
    off-diagonals: the Collatz-Wielandt bound). It is no larger than Gershgorin's row sums
    of X nor than lambda_max(C) + lambda_max(R), and where the eigenvalues of C are apart
    the off-diagonal radii enter only to second order. X is formed with non-negative sums
    (inflated by their round-off: lambda_max(X) grows with its off-diagonals) and the
    eigenvalue solver's error is covered by `eig_slack`. Returns (bound, X finite)."""
    diagC = C.diagonal(dim1=-2, dim2=-1)
    P = ((C - torch.diag_embed(diagC)).abs() + R) * (1.0 + 4 * UNIT)
    X = torch.diag_embed(diagC) + P
    ub = torch.linalg.eigvalsh(X)[..., -1] + eig_slack(X)
    # eigvalsh may return finite values for a matrix with NaN entries: fail closed explicitly
    return ub, torch.isfinite(X).flatten(1).all(1)
