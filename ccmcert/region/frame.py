"""The linear frame z = T (x - x*) in which a region's leaves are boxes (docs/theory.md, section 12).

A union of boxes in the state's own coordinates cannot be forward invariant for a mechanical
system: where theta' = omega, a bounded region's right-hand faces at omega > 0 all have the
flow leaving (docs/theory.md, section 12.3, proves it). In the frame of the closed loop's linearisation at x*
(its real eigenvectors, or the real Jordan basis of a complex pair) the flow near x* is
diagonal, or a rotation slower than the decay, and boxes can be invariant. T is any invertible
float64 matrix, taken at its exact value: its inverse S is enclosed by an interval matrix with a
residual bound, so every box of z maps to a sound enclosure of its parallelotope in x.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

import math

from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import gamma
from ccmcert.arith.interval import Interval

Tensor = torch.Tensor
DTYPE = torch.float64

MAX_CONDITION = 1e6   # an eigenvector basis worse conditioned than this is not used


class SingularFrame(ValueError):
    """T's computed inverse cannot be verified."""


@dataclass(frozen=True)
class Frame:
    """T (n, n) exact, x* (n,), and an enclosure S of T^-1. The state frame (`identity`) is z = x
    itself, with no subtraction and no rounding: a leaf is then a box of x exactly."""

    T: Tensor
    x_star: Tensor
    S: Interval
    name: str
    exact: bool = False

    @staticmethod
    def of(T: Tensor, x_star: Tensor, name: str = "") -> "Frame":
        return Frame(T.to(DTYPE).clone(), x_star.to(DTYPE).clone(), inverse_enclosure(T.to(DTYPE)), name)

    @property
    def n(self) -> int:
        return self.T.shape[0]

    @property
    def z_star(self) -> Tensor:
        """x* in the frame: 0, or x* itself in the state frame."""
        return self.x_star.clone() if self.exact else torch.zeros_like(self.x_star)

    def to_x(self, z: Interval) -> Interval:
        """x* + S z over boxes of z (N, n) -> enclosures of x (N, n)."""
        if self.exact:
            return z
        zc = Interval(z.lo.unsqueeze(-1), z.hi.unsqueeze(-1))
        Sz = iv.matmul(Interval(self.S.lo.expand(z.lo.shape[0], -1, -1), self.S.hi.expand(z.lo.shape[0], -1, -1)), zc)
        return iv.add(Interval(Sz.lo[..., 0], Sz.hi[..., 0]), iv.point(self.x_star.expand_as(z.lo)))

    def to_z(self, x: Interval) -> Interval:
        """T (x - x*) over boxes of x (N, n) -> enclosures of z (N, n)."""
        if self.exact:
            return x
        d = iv.sub(x, iv.point(self.x_star.expand_as(x.lo)))
        r = iv.matmul_point(self.T, Interval(d.lo.unsqueeze(-1), d.hi.unsqueeze(-1)))
        return Interval(r.lo[..., 0], r.hi[..., 0])

    def points_to_z(self, x: Tensor) -> Tensor:
        """T (x - x*) at points, in float (for sampling a region, not for proofs)."""
        if self.exact:
            return x.to(DTYPE)
        return (x.to(DTYPE) - self.x_star) @ self.T.T

    def rotate(self, J: Interval) -> Interval:
        """T J S over interval matrices J (N, n, n): the Jacobian in the frame."""
        if self.exact:
            return J
        TJ = iv.matmul_point(self.T, J)
        N = J.lo.shape[0]
        return iv.matmul(TJ, Interval(self.S.lo.expand(N, -1, -1), self.S.hi.expand(N, -1, -1)))

    def det_inverse_lower(self) -> float:
        """A lower bound of |det S| = 1 / |det T| (volumes of x are |det S| times those of z)."""
        if self.exact:
            return 1.0
        d = det_abs_upper(self.T)
        return 0.0 if not math.isfinite(d) or d <= 0 else 1.0 / d * (1.0 - 4 * gamma(1))


def det_abs_upper(T: Tensor) -> float:
    """An upper bound of |det T|: Gaussian elimination in interval arithmetic (rows swapped by the
    float pivot, which leaves |det| unchanged), the product of the pivots' magnitudes rounded up;
    inf where a pivot's interval holds 0."""
    n = T.shape[0]
    A = [[iv.point(T[i, j].reshape(1)) for j in range(n)] for i in range(n)]
    out = 1.0
    for k in range(n):
        p = max(range(k, n), key=lambda i: float(A[i][k].mid.abs()))
        A[k], A[p] = A[p], A[k]
        piv = A[k][k]
        if float(piv.lo) <= 0.0 <= float(piv.hi):
            return math.inf
        out *= float(piv.mag) * (1.0 + 4 * gamma(1))
        for i in range(k + 1, n):
            factor = iv.div(A[i][k], piv)
            for j in range(k + 1, n):
                A[i][j] = iv.sub(A[i][j], iv.mul(factor, A[k][j]))
    return out


def inverse_enclosure(T: Tensor) -> Interval:
    """An interval matrix containing T^-1: with X the computed inverse and R = I - X T enclosed,
    T^-1 = (I - R)^-1 X, so |T^-1 - X| <= |R|_inf |X|_inf / (1 - |R|_inf) entry-wise."""
    n = T.shape[0]
    try:
        X = torch.linalg.inv(T)
    except torch.linalg.LinAlgError:
        raise SingularFrame("the frame's matrix is singular in float64") from None
    XT = iv.matmul_point(X, iv.point(T))
    R = iv.sub(iv.point(torch.eye(n, dtype=DTYPE)), XT)
    r = float(R.mag.sum(-1).max()) * (1.0 + gamma(n))
    if not r < 0.5:
        raise SingularFrame(f"the frame's inverse has a residual {r:.3g} (>= 0.5)")
    x = float(X.abs().sum(-1).max()) * (1.0 + gamma(n))
    e = r * x / (1.0 - r) * (1.0 + 4 * gamma(n)) + 1e-300
    return iv.outward(X - e, X + e)


def identity(x_star: Tensor) -> Frame:
    n = x_star.shape[0]
    I = torch.eye(n, dtype=DTYPE)
    return Frame(I, x_star.to(DTYPE).clone(), Interval(I, I), "state", exact=True)


def modal(A: Tensor, x_star: Tensor) -> Frame | None:
    """The frame of A's real eigenvectors, of unit length (a complex pair by the real and
    imaginary parts of one eigenvector, scaled so that its real part has unit length); None
    where the basis is worse conditioned than MAX_CONDITION."""
    w, V = torch.linalg.eig(A.to(DTYPE))
    n = A.shape[0]
    cols = []
    for k in torch.argsort(w.real).tolist():  # a complex pair by its member with imag > 0 alone
        if abs(float(w[k].imag)) <= 1e-12 * max(1.0, abs(float(w[k].real))):
            cols.append(V[:, k].real / V[:, k].real.norm())
        elif float(w[k].imag) > 0:  # one factor for both parts, so that the block stays [[a, b], [-b, a]]
            v = V[:, k] / V[:, k].real.norm()
            cols += [v.real, v.imag]
    if len(cols) != n:
        return None
    B = torch.stack(cols[:n], 1)
    if not bool(torch.isfinite(B).all()) or float(torch.linalg.cond(B)) > MAX_CONDITION:
        return None
    try:
        return Frame.of(torch.linalg.inv(B), x_star, "modal")
    except SingularFrame:
        return None


def root_box(frame: Frame, domain: Tensor) -> Tensor:
    """The split tree's root in z: the enclosure of X's image, made symmetric about x*'s image z*
    (and widened where rounding left it short of X's), so that the first cuts pass through z*:
    exactly in the modal frame (z* = 0) and wherever x*'s coordinate is 0 in the state frame."""
    z = frame.to_z(Interval(domain[None, :, 0], domain[None, :, 1]))
    c = frame.z_star
    r = torch.maximum(c - z.lo[0], z.hi[0] - c)
    if not bool(torch.isfinite(r).all()):
        raise SingularFrame("X's image in the frame is not bounded")
    return torch.stack([torch.minimum(c - r, z.lo[0]), torch.maximum(c + r, z.hi[0])], -1)
