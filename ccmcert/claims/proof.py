"""The proof of a region certificate: a partition of the domain X into leaf boxes, stored as
split trees (docs/theory.md, section 5.4).

A `Tree` partitions one root box: one bit per node in breadth-first order (1 = bisected,
0 = leaf), the side bisected at each split node, and each leaf's recorded bound per
obligation. A `Proof` is a forest keyed by root boxes: a top tree (bits and sides only) whose
leaves are the roots, in order, and one tree per root. The roots partition X by construction,
and each tree can be checked on its own, which is what lets a search or a re-check be sharded
(one root today: the top tree is a single leaf, X itself).

X may be unbounded: a cut of an unbounded side (`split_points`) leaves a bounded piece and a
half-line, so the leaves partition X into bounded boxes and unbounded ones, and the decoder
regenerates both from X alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ccmcert.arith.interval import inside_point

Tensor = torch.Tensor


def split_points(lo: Tensor, hi: Tensor) -> Tensor:
    """Where a side [lo, hi] is cut: its midpoint if bounded; on an unbounded side a finite
    point inside it (`interval.inside_point`, docs/theory.md section 10): 0 on the whole line,
    lo + max(1, |lo|) on [lo, inf), hi - max(1, |hi|) on (-inf, hi]. Repeated cuts of a
    half-line thus leave bounded pieces whose distance from 0 doubles, and one half-line beyond
    them. Every point is finite and lies in [lo, hi], so the two children of a cut cover their
    parent."""
    return inside_point(lo, hi)


def centres(boxes: Tensor) -> Tensor:
    """A finite point of each box (N, n, 2) -> (N, n): the centre of a bounded box, and on an
    unbounded side the point where it would be cut (`split_points`)."""
    return split_points(boxes[..., 0], boxes[..., 1])


def shares(boxes: Tensor, domain: Tensor) -> Tensor:
    """Each side's share of the domain's side (N, n, 2) -> (N, n), in [0, 1]: its length over
    the domain's on a bounded coordinate; on an unbounded one its mass under the Cauchy law
    (atan(hi) - atan(lo)) / pi over the domain's. The product over the sides measures a box
    (the certified fraction of X, the widest side)."""
    lo, hi = boxes[..., 0], boxes[..., 1]
    bounded = torch.isfinite(domain[:, 0]) & torch.isfinite(domain[:, 1])
    length = (hi - lo) / (domain[:, 1] - domain[:, 0]).clamp(min=1e-300)
    mass = (torch.atan(hi) - torch.atan(lo)) / (torch.atan(domain[:, 1]) - torch.atan(domain[:, 0])).clamp(min=1e-300)
    return torch.where(bounded, length, mass)


def unbounded(boxes: Tensor) -> Tensor:
    """(N, n, 2) -> (N,) whether a box has an infinite side."""
    return torch.isinf(boxes).flatten(1).any(1)


def split(boxes: Tensor, dims: Tensor) -> Tensor:
    """Cut each box (N, n, 2) along its side dims[i] at `split_points` (the midpoint of a bounded
    side). Children in order: lower part, upper part. The decoder of a proof calls this with
    the recorded dims."""
    idx = torch.arange(boxes.shape[0])
    mid = split_points(boxes[idx, dims, 0], boxes[idx, dims, 1])
    lower, upper = boxes.clone(), boxes.clone()
    lower[idx, dims, 1] = mid
    upper[idx, dims, 0] = mid
    return torch.stack([lower, upper], dim=1).reshape(-1, *boxes.shape[1:])


@dataclass(frozen=True)
class Tree:
    """A split tree of one root box (module docstring)."""

    bits: np.ndarray                                # uint8 of 0/1, one per node
    dims: np.ndarray                                # uint8, the side bisected at each split node
    margins: dict = field(default_factory=dict)     # obligation name -> float64 (leaves,), in leaf order

    @property
    def n_nodes(self) -> int:
        return int(self.bits.shape[0])

    @property
    def n_leaves(self) -> int:
        return int(self.bits.shape[0] - self.bits.astype(np.int64).sum())


LEAF = Tree(np.zeros(1, dtype=np.uint8), np.zeros(0, dtype=np.uint8))  # the top tree of a single root


@dataclass(frozen=True)
class Proof:
    """A forest keyed by root boxes: the top tree's leaves are the roots of `trees`."""

    top: Tree
    trees: tuple

    @property
    def n_leaves(self) -> int:
        return sum(t.n_leaves for t in self.trees)

    @property
    def n_nodes(self) -> int:
        return sum(t.n_nodes for t in self.trees)

    def margins(self, name: str) -> np.ndarray:
        """The recorded bounds of one obligation over every leaf, tree after tree."""
        parts = [t.margins[name] for t in self.trees]
        return np.concatenate(parts) if parts else np.zeros(0)

    def summary(self) -> dict:
        worst = {k: float(self.margins(k).max()) for k in (self.trees[0].margins if self.trees else {})
                 if self.n_leaves}
        return {"roots": len(self.trees), "nodes": self.n_nodes, "leaves": self.n_leaves, "worst_leaf_bound": worst}


def single_root(tree: Tree) -> Proof:
    return Proof(LEAF, (tree,))


def decode(bits: np.ndarray, dims: np.ndarray, root: Tensor, max_nodes: int):
    """Regenerate the leaves of a split tree of `root` (n, 2), level by level: yields (N, n, 2)
    tensors. Raises ValueError if the bits and sides do not describe a finished tree."""
    n = root.shape[0]
    level = root[None].clone()
    pos, dpos = 0, 0
    total, n_dims = int(bits.shape[0]), int(dims.shape[0])
    if total > max_nodes:
        raise ValueError(f"the proof has {total} nodes, over the limit {max_nodes}")
    if bits.size and int(bits.max()) > 1:
        raise ValueError("the proof's split bits are not 0 or 1")
    if dims.size and int(dims.max()) >= n:
        raise ValueError(f"the proof names a side {int(dims.max())} of a {n}-state box")
    while level.shape[0]:
        k = level.shape[0]
        if pos + k > total:
            raise ValueError("the proof's split tree ends early: some boxes have no bit")
        b = torch.from_numpy(bits[pos:pos + k].astype(bool))
        pos += k
        yield level[~b]
        s = int(b.sum())
        if dpos + s > n_dims:
            raise ValueError("the proof records fewer split sides than split nodes")
        d = torch.from_numpy(dims[dpos:dpos + s].astype(np.int64))
        dpos += s
        level = split(level[b], d) if s else level[:0]
    if pos != total:
        raise ValueError(f"the proof's split tree has {total - pos} bits left over")
    if dpos != n_dims:
        raise ValueError(f"the proof records {n_dims - dpos} split sides too many")


def roots(proof: Proof, domain: Tensor, max_nodes: int) -> Tensor:
    """The root boxes (R, n, 2): the leaves of the top tree over the domain, which must number
    as many as the trees."""
    parts = list(decode(proof.top.bits, proof.top.dims, domain, max_nodes))
    boxes = torch.cat(parts) if parts else domain[None][:0]
    if boxes.shape[0] != len(proof.trees):
        raise ValueError(f"the proof's top tree has {boxes.shape[0]} roots but it holds {len(proof.trees)} trees")
    return boxes


def leaves(proof: Proof, domain: Tensor, max_nodes: int = 50_000_000):
    """Every leaf box of the proof, tree after tree and level by level: yields (tree index,
    (N, n, 2) tensor)."""
    budget = max_nodes
    for i, (root, tree) in enumerate(zip(roots(proof, domain, max_nodes), proof.trees)):
        for level in decode(tree.bits, tree.dims, root, budget):
            yield i, level
        budget -= tree.n_nodes
