"""The geometry of a union of leaves of a partition of X (docs/theory.md, section 12).

The leaves are closed boxes (N, n, 2) with disjoint interiors that cover X (the leaves of a
split tree, ccmcert.claims.proof). Face f = 2 k + s of a leaf is its side k at its lower
(s = 0) or upper (s = 1) end. A face of a member leaf is *exposed* when it lies on the boundary of
X, or when some leaf across it with which it shares a piece of positive (n - 1)-measure is not a
member. Because the leaves partition X, a face that is not exposed is covered by member leaves
on the other side (a closed union of boxes covering a dense part of it covers all of it), which
is what the invariance argument needs. Every test here compares coordinates, never computes an
area, so it is exact.

Two leaves are *adjacent* when one lies across a face of the other on a piece of positive
measure; a path through adjacent member leaves, straight inside each, stays in the union.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from ccmcert.errors import ConfigError

Tensor = torch.Tensor
DTYPE = torch.float64

MAX_PAIRS = 50_000_000   # candidate face pairs examined before the partition is called too large
CHUNK = 1_000_000        # candidate pairs per overlap test


class TooManyLeaves(ConfigError):
    """The partition has more candidate face pairs than MAX_PAIRS."""


def face_boxes(leaves: Tensor) -> Tensor:
    """(N, n, 2) -> (N, 2n, n, 2): face 2k + s is the leaf with side k collapsed to its end s."""
    N, n, _ = leaves.shape
    faces = leaves[:, None].expand(N, 2 * n, n, 2).clone()
    for k in range(n):
        faces[:, 2 * k, k, 1] = leaves[:, k, 0]
        faces[:, 2 * k + 1, k, 0] = leaves[:, k, 1]
    return faces


def on_boundary(leaves: Tensor, domain: Tensor) -> Tensor:
    """(N, 2n) bool: the faces that lie on the boundary of X."""
    lower = leaves[..., 0] <= domain[:, 0]
    upper = leaves[..., 1] >= domain[:, 1]
    return torch.stack([lower, upper], -1).flatten(1)


def across(leaves: Tensor, relevant: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Every (i, f, j) with leaf j across face f of leaf i on a piece of positive measure, for
    both orientations, among the pairs with at least one `relevant` leaf (default: all): three
    (P,) int64 tensors. Every face of a relevant leaf gets all its neighbours."""
    N = leaves.shape[0]
    rel = torch.ones(N, dtype=torch.bool) if relevant is None else relevant
    out = [_across_side(leaves, k, rel) for k in range(leaves.shape[1])]
    i = torch.cat([torch.cat([a, b]) for a, b, _ in out])
    j = torch.cat([torch.cat([b, a]) for a, b, _ in out])
    f = torch.cat([torch.cat([2 * k + 1 + 0 * a, 2 * k + 0 * b]) for k, (a, b, _) in enumerate(out)])
    return i, f, j


def _across_side(leaves: Tensor, k: int, relevant: Tensor) -> tuple[Tensor, Tensor, int]:
    """The pairs (a, b) with leaf a's upper face in side k on leaf b's lower face, overlapping on
    a piece of positive measure, a or b relevant."""
    everyone = torch.arange(leaves.shape[0])
    rel, other = everyone[relevant], everyone[~relevant]
    parts = [_candidates(leaves, k, rel, everyone), _candidates(leaves, k, other, rel)]
    a = torch.cat([p[0] for p in parts])
    b = torch.cat([p[1] for p in parts])
    total = a.shape[0]
    keep = torch.cat([_overlap(leaves, a[s:s + CHUNK], b[s:s + CHUNK], k) for s in range(0, total, CHUNK)]) \
        if total else torch.zeros(0, dtype=torch.bool)
    return a[keep], b[keep], k


def _candidates(leaves: Tensor, k: int, uppers: Tensor, lowers: Tensor) -> tuple[Tensor, Tensor]:
    """The pairs (a in uppers, b in lowers) with a's upper end in side k equal to b's lower end."""
    lo_k = leaves[lowers, k, 0]
    order = torch.argsort(lo_k)
    sorted_lo = lo_k[order].contiguous()
    hi_k = leaves[uppers, k, 1].contiguous()
    first = torch.searchsorted(sorted_lo, hi_k, right=False)
    counts = torch.searchsorted(sorted_lo, hi_k, right=True) - first
    total = int(counts.sum())
    if total > MAX_PAIRS:
        raise TooManyLeaves(f"the partition's {leaves.shape[0]} leaves give {total} candidate face pairs in side {k} "
                            f"(over {MAX_PAIRS}): lower --max-leaves")
    a = torch.repeat_interleave(uppers, counts)
    offset = torch.arange(total) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    b = lowers[order[torch.repeat_interleave(first, counts) + offset]]
    return a, b


def _overlap(leaves: Tensor, a: Tensor, b: Tensor, k: int) -> Tensor:
    """Whether boxes a and b overlap with positive length in every side but k."""
    la, lb = leaves[a], leaves[b]
    pos = torch.minimum(la[..., 1], lb[..., 1]) > torch.maximum(la[..., 0], lb[..., 0])
    pos[:, k] = True
    return pos.all(-1) & (a != b)


def exposed(n_leaves: int, n: int, pairs, member: Tensor, boundary: Tensor) -> Tensor:
    """(N, 2n) bool: the faces of the leaves exposed with respect to `member` (module docstring).
    A face of a leaf that is not on X's boundary and has no leaf across (which a partition of X
    never has) counts as exposed."""
    i, f, j = pairs
    slot = i * (2 * n) + f
    outside = torch.zeros(n_leaves * 2 * n, dtype=torch.int64).index_add_(0, slot, (~member[j]).long())
    seen = torch.zeros(n_leaves * 2 * n, dtype=torch.int64).index_add_(0, slot, torch.ones_like(slot))
    return boundary | (outside > 0).reshape(n_leaves, 2 * n) | (seen == 0).reshape(n_leaves, 2 * n)


def _graph(n_leaves: int, pairs, member: Tensor, weight: np.ndarray | None = None):
    i, f, j = pairs
    keep = (member[i] & member[j]).numpy()
    ii, jj = i.numpy()[keep], j.numpy()[keep]
    w = np.ones(ii.shape[0]) if weight is None else weight[jj]
    return coo_matrix((w, (ii, jj)), shape=(n_leaves, n_leaves)).tocsr()


def reachable(n_leaves: int, pairs, member: Tensor, seeds: Tensor) -> Tensor:
    """(N,) bool: the member leaves joined to a seed leaf through adjacent member leaves."""
    if not bool(member[seeds].all()):
        return torch.zeros(n_leaves, dtype=torch.bool)
    _, label = connected_components(_graph(n_leaves, pairs, member), directed=False)
    label = torch.from_numpy(label)
    return member & torch.isin(label, label[seeds])


def chain_lengths(n_leaves: int, pairs, member: Tensor, seeds: Tensor, diameter: Tensor, start: float = 0.0) -> Tensor:
    """(N,) float64: for each member leaf B an upper bound of the length of a path in the union
    from x* to any point of B: `start` (a bound of the path from x* to a point of any seed leaf,
    inside x*'s enclosure, which the seeds cover) plus the least sum of diameters over a chain of
    adjacent member leaves from a seed to B, both ends included (inf where none; the sums are
    rounded up by the relative error of N additions)."""
    graph = _graph(n_leaves, pairs, member, diameter.numpy())
    d = dijkstra(graph, directed=True, indices=seeds.numpy(), min_only=True)
    total = torch.from_numpy(np.asarray(d, dtype=np.float64)) + float(diameter[seeds].max()) + start
    total = torch.where(member, total, torch.full_like(total, float("inf")))
    return total * (1.0 + (n_leaves + 2) * 2.0**-52)


def volume_lower(leaves: Tensor) -> float:
    """A lower bound of the total volume of boxes with disjoint interiors."""
    N, n, _ = leaves.shape
    if N == 0:
        return 0.0
    v = float((leaves[..., 1] - leaves[..., 0]).prod(-1).sum())
    return v * (1.0 - (2 * n + N + 2) * 2.0**-52)
