"""Round-off allowances shared by the interval, affine and bound modules (docs/theory.md,
"Round-off"): the unit round-off, the relative margin of the elementary rules, Higham's gamma_k
for sums of k products, and the eigenvalue solver's backward error.

Private to the package: the rule modules (interval.py, affine.py) and the bounds built on them
import these names from here, so that every allowance has one definition.
"""

from __future__ import annotations

import math

import torch

Tensor = torch.Tensor

UNIT = 2.0**-53   # unit round-off of float64
REL = 2.0**-49    # 8 ulp: the correctly rounded operations and torch's <= 4 ulp transcendental kernels
TINY = 1e-300     # underflow allowance


def gamma(k: int) -> float:
    """Higham's gamma for a dot product of length k, with two more roundings for safety."""
    return (k + 2) * UNIT / (1.0 - (k + 2) * UNIT)


def down(v: Tensor) -> Tensor:
    """v minus the round-off margin; NaN (undefined, or an overflowed inf - inf) becomes -inf,
    the whole line's lower end (`interval.outward` relies on it)."""
    w = v - v.abs().mul_(REL).add_(TINY)  # in place on a temporary: three passes instead of four
    return torch.where(torch.isnan(w), -math.inf, w)


def up(v: Tensor) -> Tensor:
    w = v + v.abs().mul_(REL).add_(TINY)
    return torch.where(torch.isnan(w), math.inf, w)


def up_sum(v: Tensor, terms: int) -> Tensor:
    """A float sum of `terms` non-negative numbers, rounded up to cover its own round-off."""
    return v * (1.0 + 2.0 * gamma(terms)) + TINY


def nan_matmul(A: Tensor, B: Tensor) -> Tensor:
    """A @ B where zero entries of A times infinite entries of B contribute 0, not NaN."""
    if torch.isinf(B).any():
        A_exp, B_exp = A.unsqueeze(-1), B.unsqueeze(-3)
        prod = torch.nan_to_num(A_exp * B_exp, nan=0.0, posinf=math.inf, neginf=-math.inf)
        return prod.sum(-2)
    return A @ B


def eig_slack(S: Tensor) -> Tensor:
    """A bound of the error of torch.linalg.eigvalsh on the symmetric matrices S (..., n, n):
    the computed eigenvalues are those of S + E with |E|_2 <= 16 n u |S|_F (backward stability
    of the symmetric eigensolver, with a generous constant)."""
    n = S.shape[-1]
    return 16 * n * UNIT * S.flatten(-2).norm(dim=-1) + TINY
