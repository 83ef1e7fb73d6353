"""The controller's activation, in one place: the smooth leaky ReLU

    sigma(s) = alpha s + (1 - alpha) softplus(s),   sigma'(s) = alpha + (1 - alpha) sigmoid(s) in (alpha, 1),
    sigma''(s) = (1 - alpha) sigmoid(s) (1 - sigmoid(s)) in [0, (1 - alpha) / 4],

as point functions (the controller evaluates them), as interval rules (enclosures over
intervals of the pre-activation), as piece bounds with their margins (for the affine forms'
mean value linearisation, `affine.linearise`), and as those linearisations themselves.
"""

from __future__ import annotations

import torch

from ccmcert.arith import affine as af
from ccmcert.arith import interval as iv
from ccmcert.arith._rounding import REL, TINY, UNIT
from ccmcert.arith.interval import Interval

Tensor = torch.Tensor


def softplus(s: Tensor) -> Tensor:
    """log(1 + e^s) to full precision for every s (torch's softplus returns s above a
    threshold of 20, an error of up to 2e-9 that no round-off margin covers)."""
    return torch.clamp(s, min=0.0) + torch.log1p(torch.exp(-s.abs()))


def leaky_softplus(s: Tensor, alpha: float) -> Tensor:
    """The paper's smooth leaky ReLU sigma(s) = alpha s + (1 - alpha) log(1 + e^s)."""
    return alpha * s + (1.0 - alpha) * softplus(s)


def leaky_softplus_slope(s: Tensor, alpha: float) -> Tensor:
    """sigma'(s) = alpha + (1 - alpha) sigmoid(s), increasing, in (alpha, 1)."""
    return alpha + (1.0 - alpha) * torch.sigmoid(s)


def activation(a: Interval, alpha: float) -> Interval:
    """[sigma(lo), sigma(hi)] (sigma is increasing). sigma = alpha s + (1 - alpha) softplus(s)
    cancels near its root, so its round-off is relative to alpha |s| + (1 - alpha) softplus(s),
    not to |sigma(s)|: the margin uses that magnitude."""
    def widened(s: Tensor, sign: float) -> Tensor:
        sp = softplus(s)
        return alpha * s + (1.0 - alpha) * sp + sign * ((alpha * s.abs() + (1.0 - alpha) * sp) * REL + TINY)
    return iv.outward(widened(a.lo, -1.0), widened(a.hi, 1.0))


def activation_slope(a: Interval, alpha: float) -> Interval:
    """Enclosure of sigma' over a: [sigma'(lo), sigma'(hi)], clipped to [alpha, 1]."""
    r = iv.outward(leaky_softplus_slope(a.lo, alpha), leaky_softplus_slope(a.hi, alpha))
    return Interval(torch.clamp(r.lo, min=alpha), torch.clamp(r.hi, max=1.0))


# The activation's derivatives over the pieces [t_i, t_(i+1)] of a non-decreasing grid t, as
# the affine linearisation (affine.linearise) takes them: raw bounds from the logistic
# function's values s = sigmoid(t) at the grid points, each within a stated margin of an
# enclosure. sigmoid is increasing and torch's is within s REL of the true value.


def slope_margin(alpha: float) -> float:
    """|(alpha + (1 - alpha) s) - sigma'(t)| for the computed s: (1 - alpha) s REL plus two roundings."""
    return (1.0 - alpha) * REL + 4 * UNIT


def slope_pieces_raw(s: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    """sigma' = alpha + (1 - alpha) s is increasing: its values at the ends of each piece."""
    sl = alpha + (1.0 - alpha) * s
    return sl[..., :-1], sl[..., 1:]


def curvature_margin(alpha: float) -> float:
    """|s - sigmoid(t)| <= REL s and q(s) = s (1 - s) is 1-Lipschitz on [0, 1]; plus the
    roundings of s (1 - s) and of the factor 1 - alpha."""
    return (1.0 - alpha) * (2 * REL + 4 * UNIT)


def _q_range(slo: Tensor, shi: Tensor) -> tuple[Tensor, Tensor]:
    # q(s) = s (1 - s) is concave with its peak 1/4 at s = 1/2: over [slo, shi] its minimum
    # is at an end, its maximum at the end nearer 1/2 or at 1/2 itself.
    qlo, qhi = slo * (1.0 - slo), shi * (1.0 - shi)
    inside = (slo <= 0.5) & (shi >= 0.5)
    return torch.minimum(qlo, qhi), torch.where(inside, 0.25, torch.maximum(qlo, qhi))


def curvature_pieces_raw(s: Tensor, alpha: float) -> tuple[Tensor, Tensor]:
    """Bounds of sigma'' = (1 - alpha) q(s), q(s) = s (1 - s), over each piece."""
    q_lo, q_hi = _q_range(s[..., :-1], s[..., 1:])
    return (1.0 - alpha) * q_lo, (1.0 - alpha) * q_hi


# ----------------------------------------------- affine forms of sigma and sigma'


def linearise_slope(p: af.Affine, t: Tensor, finite: Tensor, s: Tensor, alpha: float) -> af.Affine:
    """sigma'(p) as an affine form, from the grid t over p's range and s = sigmoid(t) on it:
    sigma' = alpha + (1 - alpha) s on the grid, sigma'' over its pieces, |sigma''| <= (1 - alpha) / 4."""
    return af.linearise(p, t, finite, alpha + (1.0 - alpha) * s, *curvature_pieces_raw(s, alpha),
                        curvature_margin(alpha), 0.25 * (1.0 - alpha))


def linearise_value(p: af.Affine, t: Tensor, finite: Tensor, s: Tensor, alpha: float) -> af.Affine:
    """sigma(p) as an affine form on the same grid: sigma' = alpha + (1 - alpha) s is increasing,
    within (alpha, 1); sigma cancels near its root, so its round-off scales with its terms."""
    sp = softplus(t)
    return af.linearise(p, t, finite, alpha * t + (1.0 - alpha) * sp, *slope_pieces_raw(s, alpha),
                        slope_margin(alpha), 1.0, alpha * t.abs() + (1.0 - alpha) * sp)
