"""The proof of a region certificate: a partition of the domain X into leaf boxes, stored as
split trees (docs/theory.md, section 5.4).

A `Tree` partitions one root box: one bit per node in breadth-first order (1 = bisected,
0 = leaf), the side bisected at each split node, and each leaf's recorded bound per
obligation. A `Proof` is a forest keyed by root boxes: a top tree (bits and sides only) whose
leaves are the roots, in order, and one tree per root. The roots partition X by construction,
and each tree can be checked on its own, which is what lets a search or a re-check be sharded
(one root today: the top tree is a single leaf, X itself).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

Tensor = torch.Tensor


def split(boxes: Tensor, dims: Tensor) -> Tensor:
    """Bisect each box (N, n, 2) along its side dims[i]. Children in order: lower half,
    upper half. The decoder of a proof calls this with the recorded dims."""
    idx = torch.arange(boxes.shape[0])
    mid = 0.5 * (boxes[idx, dims, 0] + boxes[idx, dims, 1])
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
