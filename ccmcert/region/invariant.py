"""Invariant regions of attraction that are unions of leaves (docs/theory.md, section 12).

The leaves are boxes in a frame z = T (x - x*) (ccmcert.region.frame), the leaves of a split
tree of a box about z = 0 (ccmcert.claims.proof). R is the set of member leaves with

1. every member leaf's enclosure in x inside X, discharging contraction, Q <= -delta I
   (ccmcert.claims.contraction), and, under actuator limits U, the controller's enclosure inside U;
2. on every exposed face of a member leaf (ccmcert.region.leaves) the outward component of
   z' = T F(x) <= 0 over the whole face, for every parameter in the box;
3. x*'s enclosure inside R (every leaf that meets it a member), and every member joined to it
   through adjacent members.

Then R is forward invariant (Nagumo), the actuator never saturates on it, and every trajectory
from x(0) in a member leaf B satisfies |x(t) - x*(t)|_M <= exp(-rho t) L(B), where x*(t) is the
trajectory from x* (x* itself where F(x*) = 0) and L(B) the chain length of
ccmcert.region.leaves.chain_lengths. `check` establishes 1-3 from the frame, the tree, the
member flags and the closed loop alone; `find` builds the tree by a search that leaves out the
boxes that fail, peels members with an outward exposed face and splits them, in each candidate
frame, and each result is `check`'s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from ccmcert.arith import interval as iv
from ccmcert.arith.interval import Interval
from ccmcert.claims import proof as pf
from ccmcert.claims.contraction import Contraction
from ccmcert.claims.obligations import InProcess
from ccmcert.errors import ConfigError
from ccmcert.model.enclosures import controller_jacobian_box, controller_value_box
from ccmcert.model.loop import ClosedLoop
from ccmcert.region import frame as fr
from ccmcert.region import leaves as lv
from ccmcert.region.frame import Frame
from ccmcert.region.limits import v_lower

Tensor = torch.Tensor
DTYPE = torch.float64

BATCH = 2048   # boxes per enclosure call
GROWTH = 0.005  # a round grows the region when it adds more than this share of its volume
STALL = 4       # rounds running without growth that end the search


class NotApplicable(ConfigError):
    """The loop or its domain is outside what an invariant region of leaves covers."""


@dataclass(frozen=True)
class InvariantOptions:
    """The search's budget: leaves in a partition, depth of the split tree, the most refinement
    rounds (each splits the frontier of the last region; the search ends earlier after STALL
    rounds running that grow it by under GROWTH), wall time, and the frames tried."""

    max_leaves: int = 40_000
    max_depth: int = 0            # 0: 9 levels per state
    coarse_depth: int = 0         # 0: the full depth; failing boxes are split past it only near the region
    rounds: int = 30
    time_limit: float | None = None
    frames: tuple = ("modal", "state")

    def depth(self, n: int) -> int:
        return self.max_depth if self.max_depth > 0 else 9 * n

    def coarse(self, n: int) -> int:
        return self.coarse_depth if self.coarse_depth > 0 else self.depth(n)


@dataclass(frozen=True)
class InvariantRegion:
    """A checked invariant region (module docstring). `leaves` (in z) and `member` are the
    partition and its member flags; `length` the chain length L of each leaf (inf outside R)."""

    domain: Tensor
    frame: Frame
    rho: float
    bits: np.ndarray
    dims: np.ndarray
    leaves: Tensor
    member: Tensor
    length: Tensor
    volume: float                  # a lower bound of R's volume in x
    faces_checked: int             # exposed faces of members, each with its outward flow <= 0

    @property
    def share(self) -> float:
        return self.volume / float((self.domain[:, 1] - self.domain[:, 0]).prod())

    @property
    def n_members(self) -> int:
        return int(self.member.sum())

    @property
    def length_bound(self) -> float:
        """max L over R: |x(t) - x*(t)|_M <= exp(-rho t) * this, from every start in R."""
        return float(self.length[self.member].max())

    def contains(self, x: Tensor) -> Tensor:
        """(B, n) -> (B,) bool: whether each point lies in a member leaf (in float)."""
        return self.leaf_bound(x) < math.inf

    def leaf_bound(self, x: Tensor) -> Tensor:
        """(B, n) -> (B,): the least L over the member leaves containing each point (inf outside R)."""
        z = self.frame.points_to_z(x)
        out = torch.full((z.shape[0],), math.inf, dtype=DTYPE)
        boxes, L = self.leaves[self.member], self.length[self.member]
        for s in range(0, boxes.shape[0], 4096):
            b = boxes[s:s + 4096]
            inside = ((z[:, None, :] >= b[None, :, :, 0]) & (z[:, None, :] <= b[None, :, :, 1])).all(-1)
            cand = torch.where(inside, L[s:s + 4096][None, :], math.inf)
            out = torch.minimum(out, cand.min(-1).values)
        return out

    def summary(self) -> dict:
        return {"kind": "invariant", "frame": self.frame.name, "volume": self.volume, "share_of_X": self.share,
                "leaves": int(self.leaves.shape[0]), "members": self.n_members,
                "exposed_faces_checked": self.faces_checked, "length_bound": self.length_bound, "rho": self.rho,
                "claim": "every trajectory from R stays in R with u in U, and |x(t) - x*(t)|_M <= exp(-rho t) L"}


def outside_ellipsoid(region: InvariantRegion, centre: Tensor, M: Tensor, level: float) -> float:
    """A lower bound of the volume of R outside the ellipsoid (x - c)' M (x - c) <= level: the
    member leaves on whose enclosure a sound lower bound of that quadratic exceeds the level.
    Both sets are forward invariant, so their union is, and vol(E) plus this bounds its volume."""
    mem = region.leaves[region.member]
    if mem.shape[0] == 0 or not math.isfinite(level):
        return 0.0
    hull = _x_boxes(region.frame, mem)
    apart = v_lower(M.to(DTYPE), centre.to(DTYPE), hull) > level
    return lv.volume_lower(mem[apart]) * region.frame.det_inverse_lower()


# ------------------------------------------------------------------ what the leaves must show


def why_not(loop: ClosedLoop, domain: Tensor) -> str | None:
    """Why an invariant region of leaves does not apply to this loop, or None."""
    if not bool(torch.isfinite(domain).all()):
        return "X has an infinite side (a global certificate needs no region)"
    if loop.metric.fixed() is None:
        return "the metric varies with x (this release bounds path lengths for a constant metric)"
    if loop.plant.spec.disturbance is not None:
        return "the system has a disturbance (trajectories converge to a tube, not to x*)"
    return None


def _limits(loop: ClosedLoop) -> Tensor | None:
    U = loop.plant.spec.input_bounds
    return None if U is None else torch.as_tensor(np.asarray(U, dtype=np.float64))


def _x_boxes(frame: Frame, z: Tensor) -> Tensor:
    """(N, n, 2) boxes of z -> (N, n, 2) enclosures of their parallelotopes in x."""
    h = frame.to_x(Interval(z[..., 0], z[..., 1]))
    return torch.stack([h.lo, h.hi], -1)


def leaf_passes(loop: ClosedLoop, delta: float, frame: Frame, z: Tensor, domain: Tensor) -> Tensor:
    """(N, n, 2) boxes of z -> (N,) bool: the enclosure in x inside X, contraction discharged on
    it and, under limits, u's enclosure inside U."""
    boxes = _x_boxes(frame, z)
    inside = ((boxes[..., 0] >= domain[:, 0]) & (boxes[..., 1] <= domain[:, 1])).all(-1)
    ok = torch.zeros(boxes.shape[0], dtype=torch.bool)
    if bool(inside.any()):
        ob = Contraction(loop, delta)
        ok[inside] = InProcess(BATCH).bounds([ob], boxes[inside])[:, 0] <= ob.threshold
    U = _limits(loop)
    if U is not None and boxes.shape[0]:
        with torch.no_grad():
            for s in range(0, boxes.shape[0], BATCH):
                b = boxes[s:s + BATCH]
                u = controller_value_box(loop.controller, Interval(b[..., 0], b[..., 1]))
                ok[s:s + BATCH] &= ((u.lo >= U[:, 0]) & (u.hi <= U[:, 1])).all(-1)
    return ok


def face_passes(loop: ClosedLoop, frame: Frame, z: Tensor) -> Tensor:
    """(N, n, 2) boxes of z -> (N, 2n) bool: on each face, the enclosure of the outward component
    of z' = T F(x) over the face and the parameter box is <= 0 (Nagumo's condition needs no
    strict sign: docs/theory.md, section 12)."""
    N, n, _ = z.shape
    out = torch.zeros(N, 2 * n, dtype=torch.bool)
    sign = torch.tensor([-1.0, 1.0] * n, dtype=DTYPE)
    comp = torch.arange(2 * n) // 2
    step = max(1, BATCH // (2 * n))
    with torch.no_grad():
        for s in range(0, N, step):
            faces = lv.face_boxes(z[s:s + step])
            k = faces.shape[0]
            zdot = _zdot(loop, frame, faces.reshape(k * 2 * n, n, 2))
            lo, hi = zdot.lo.reshape(k, 2 * n, n), zdot.hi.reshape(k, 2 * n, n)
            pick = comp.expand(k, -1)[..., None]
            upper = torch.where(sign > 0, hi.gather(-1, pick)[..., 0], -lo.gather(-1, pick)[..., 0])
            out[s:s + k] = upper <= 0
    return out


def _zdot(loop: ClosedLoop, frame: Frame, z: Tensor) -> Interval:
    """z' = T F(x) over boxes of z (N, n, 2): the natural enclosure over the parallelotope's
    enclosure, intersected with the mean value form about the box's centre z_c,
    T F(x_c) + (T J S)(z - z_c) with J the closed loop's Jacobian over that enclosure."""
    x = _x_boxes(frame, z)
    natural = _rotate(frame, _flow(loop, x))
    zb = Interval(z[..., 0], z[..., 1])
    zc = zb.mid
    xc = _x_boxes(frame, torch.stack([zc, zc], -1))
    Fc = _rotate(frame, _flow(loop, xc))
    TJS = frame.rotate(_jacobian(loop, x))
    dz = iv.sub(zb, iv.point(zc))
    lin = iv.matmul(TJS, Interval(dz.lo.unsqueeze(-1), dz.hi.unsqueeze(-1)))
    mean = iv.add(Fc, Interval(lin.lo[..., 0], lin.hi[..., 0]))
    return Interval(torch.maximum(natural.lo, mean.lo), torch.minimum(natural.hi, mean.hi))


def _rotate(frame: Frame, F: Interval) -> Interval:
    """T F over enclosures F (N, n)."""
    if frame.exact:
        return F
    r = iv.matmul_point(frame.T, Interval(F.lo.unsqueeze(-1), F.hi.unsqueeze(-1)))
    return Interval(r.lo[..., 0], r.hi[..., 0])


def _flow(loop: ClosedLoop, boxes: Tensor) -> Interval:
    """F = f(x) + g(x) u(x) over each box (N, n, 2), for every parameter in the box. Where g is
    constant and a row of it is zero, F's component is f's enclosure unchanged (no sum, no
    widening: a kinematic row such as F_theta = omega keeps its exact end 0 on a face at omega = 0)."""
    box = Interval(boxes[..., 0], boxes[..., 1])
    plant = loop.plant
    f = plant.f_box(box)
    u = controller_value_box(loop.controller, box)
    gu = iv.matmul(plant.g_box(box), Interval(u.lo[..., None], u.hi[..., None]))
    F = iv.add(f, Interval(gu.lo[..., 0], gu.hi[..., 0]))
    if plant.g_varies:
        return F
    free = (plant.g == 0).all(-1)  # (n,) rows of g that are zero
    return Interval(torch.where(free, f.lo, F.lo), torch.where(free, f.hi, F.hi))


def _jacobian(loop: ClosedLoop, boxes: Tensor) -> Interval:
    """dF/dx = df/dx + g du/dx (+ sum_j u_j dg_j/dx) over each box (N, n, 2) -> (N, n, n)."""
    box = Interval(boxes[..., 0], boxes[..., 1])
    plant = loop.plant
    J = iv.add(plant.jacobian_box(box), iv.matmul(plant.g_box(box), controller_jacobian_box(loop.controller, box)))
    if plant.g_varies:
        J = iv.add(J, plant.input_jacobian_box(box, controller_value_box(loop.controller, box)))
    return J


def _seeds(loop: ClosedLoop, frame: Frame, leaves: Tensor) -> Tensor:
    """The leaves that meet the enclosure of x*'s enclosure in z (closed boxes)."""
    xb = loop.plant.x_star_box
    zb = frame.to_z(Interval(xb[None, :, 0], xb[None, :, 1]))
    meets = ((leaves[..., 0] <= zb.hi[0]) & (leaves[..., 1] >= zb.lo[0])).all(-1)
    return torch.nonzero(meets).flatten()


def diameters(frame: Frame, M: Tensor, leaves: Tensor) -> Tensor:
    """(N,) upper bounds of each leaf's M-diameter in x: |S w|_M <= sqrt(w' |S' M S| w), w the widths."""
    n = M.shape[0]
    StM = iv.matmul_point_right(Interval(frame.S.lo.T, frame.S.hi.T), M)
    G = iv.matmul(StM, frame.S).mag
    w = (leaves[..., 1] - leaves[..., 0]) * (1.0 + 2.0**-52)
    q = torch.einsum("bi,ij,bj->b", w, G, w) * (1.0 + (n * n + 4) * 2.0**-52)
    return q.sqrt() * (1.0 + 2.0**-52)


# ------------------------------------------------------------------ the check


@dataclass(frozen=True)
class _Facts:
    """What the leaves of one partition show: fed to `_members` and `_verdict`."""

    leaves: Tensor
    pairs: tuple
    boundary: Tensor
    leaf_ok: Tensor
    face_ok: Tensor
    seeds: Tensor


def _key(b: Tensor) -> bytes:
    return b.numpy().tobytes()


def _facts(loop: ClosedLoop, delta: float, frame: Frame, domain: Tensor, leaves: Tensor,
           known: dict | None = None, faces_known: dict | None = None) -> _Facts:
    """Each leaf's and each face's test: `leaf_passes` from `known` (explore's results, keyed by
    the leaf's bytes) where given, the face tests of passing leaves from `faces_known` where
    there, and computed otherwise."""
    N, n = leaves.shape[0], leaves.shape[1]
    keys = [_key(b) for b in leaves] if known is not None or faces_known is not None else None
    if known is None:
        leaf_ok = leaf_passes(loop, delta, frame, leaves, domain)
    else:
        leaf_ok = torch.tensor([known[k] for k in keys], dtype=torch.bool)
    face_ok = torch.zeros(N, 2 * n, dtype=torch.bool)
    todo = [k for k in range(N) if leaf_ok[k] and (faces_known is None or keys[k] not in faces_known)]
    if todo:
        idx = torch.tensor(todo, dtype=torch.int64)
        face_ok[idx] = face_passes(loop, frame, leaves[idx])
        if faces_known is not None:
            for k in todo:
                faces_known[keys[k]] = face_ok[k].clone()
    if faces_known is not None:
        for k in range(N):
            if leaf_ok[k] and keys[k] in faces_known:
                face_ok[k] = faces_known[keys[k]]
    boundary = lv.on_boundary(leaves, fr.root_box(frame, domain))
    return _Facts(leaves, lv.across(leaves, leaf_ok), boundary, leaf_ok, face_ok, _seeds(loop, frame, leaves))


def _members(facts: _Facts) -> tuple[Tensor, Tensor]:
    """The largest set of passing leaves joined to x* with no outward exposed face (peeling to
    the fixed point), and the leaves peeled for an outward face."""
    N, n2 = facts.face_ok.shape
    member = facts.leaf_ok.clone()
    peeled = torch.zeros(N, dtype=torch.bool)
    while True:
        member = lv.reachable(N, facts.pairs, member, facts.seeds)
        if not bool(member.any()):
            return member, peeled
        bad = member & (lv.exposed(N, n2 // 2, facts.pairs, member, facts.boundary) & ~facts.face_ok).any(-1)
        if not bool(bad.any()):
            return member, peeled
        peeled |= bad
        member &= ~bad


def check(loop: ClosedLoop, delta: float, domain: Tensor, frame: Frame, bits: np.ndarray, dims: np.ndarray,
          member: np.ndarray, max_nodes: int = 5_000_000) -> InvariantRegion:
    """The invariant region that the frame, the split tree (bits, dims) and the member flags
    state, every condition recomputed (module docstring); ConfigError naming the first that
    fails."""
    why = why_not(loop, domain)
    if why is not None:
        raise NotApplicable(f"no invariant region: {why}")
    x_star = loop.controller.x_star.detach()  # the frame is rebuilt from T alone: its S is never trusted
    frame = fr.identity(x_star) if frame.exact else Frame.of(frame.T, x_star, frame.name)
    try:
        leaves = torch.cat(list(pf.decode(bits, dims, fr.root_box(frame, domain), max_nodes)))
    except ValueError as e:
        raise ConfigError(f"the region's split tree: {e}") from None
    mem = torch.as_tensor(np.asarray(member)).to(torch.bool)
    if mem.shape != (leaves.shape[0],):
        raise ConfigError(f"the region flags {mem.shape[0] if mem.dim() else 0} leaves but its tree has {leaves.shape[0]}")
    return _verdict(loop, domain, frame, bits, dims, _facts(loop, delta, frame, domain, leaves), mem)


def _verdict(loop, domain, frame, bits, dims, facts: _Facts, mem: Tensor) -> InvariantRegion:
    N, n = facts.leaves.shape[0], facts.leaves.shape[1]
    if facts.seeds.numel() == 0 or not bool(mem[facts.seeds].all()):
        raise ConfigError("x* (its enclosure) is not inside the region: a leaf that meets it is not a member")
    if bool((mem & ~facts.leaf_ok).any()):
        k = int(torch.nonzero(mem & ~facts.leaf_ok)[0])
        raise ConfigError(f"member leaf {k} {facts.leaves[k].tolist()} is not inside X, does not discharge "
                          "contraction, or its input may leave the limits")
    if not bool((lv.reachable(N, facts.pairs, mem, facts.seeds) == mem).all()):
        raise ConfigError("the region's members are not all joined to x* through adjacent members")
    out = lv.exposed(N, n, facts.pairs, mem, facts.boundary) & mem[:, None]
    if bool((out & ~facts.face_ok).any()):
        k, f = (int(v) for v in torch.nonzero(out & ~facts.face_ok)[0])
        raise ConfigError(f"member leaf {k} {facts.leaves[k].tolist()} has an exposed face (side {f // 2}, "
                          f"{'upper' if f % 2 else 'lower'}) where the flow may point out of the region")
    M = loop.metric.fixed().detach().to(DTYPE)
    xb = loop.plant.x_star_box  # x* may lie anywhere in its enclosure: the path starts inside it
    start = float(diameters(fr.identity(xb[:, 0]), M, xb[None])[0])
    L = lv.chain_lengths(N, facts.pairs, mem, facts.seeds, diameters(frame, M, facts.leaves), start)
    volume = lv.volume_lower(facts.leaves[mem]) * frame.det_inverse_lower()
    return InvariantRegion(domain.clone(), frame, float(loop.rho), bits, dims, facts.leaves, mem, L, volume,
                           int(out.sum()))


# ------------------------------------------------------------------ the search


@dataclass
class _Tree:
    bits: list = field(default_factory=list)
    dims: list = field(default_factory=list)
    leaves: list = field(default_factory=list)


def explore(loop: ClosedLoop, delta: float, domain: Tensor, frame: Frame, options: InvariantOptions,
            refine: set, cache: dict, deadline: float | None = None) -> tuple[np.ndarray, np.ndarray, Tensor]:
    """A split tree of the frame's root box, breadth first, along each box's widest side: a box
    that fails `leaf_passes` is split down to the coarse depth, and further where it lies in a
    box of `refine` (keys of boxes: the frontier of the last round's region); a box of `refine`
    itself is split; all while the depth and the leaf budget allow. (bits, dims, leaves)."""
    root = fr.root_box(frame, domain)
    tree, level, depth = _Tree(), root[None].clone(), 0
    hot = torch.zeros(1, dtype=torch.bool)
    total, max_depth, width = 0, options.depth(domain.shape[0]), root[:, 1] - root[:, 0]
    coarse = options.coarse(domain.shape[0])
    while level.shape[0]:
        todo = [k for k in range(level.shape[0]) if _key(level[k]) not in cache]
        if todo:
            idx = torch.tensor(todo)
            ok = leaf_passes(loop, delta, frame, level[idx], domain)
            for t, k in enumerate(todo):
                cache[_key(level[k])] = bool(ok[t])
        good = torch.tensor([cache[_key(b)] for b in level], dtype=torch.bool)
        named = torch.tensor([_key(b) in refine for b in level], dtype=torch.bool)
        want = (~good & (hot | (depth < coarse))) | named
        want &= _meets(_x_boxes(frame, level), domain)  # a box wholly outside X holds no member at any depth
        want &= torch.tensor(depth < max_depth and not (deadline is not None and time.monotonic() > deadline))
        split = _within_budget(level, want, named | hot, width, options.max_leaves - total - level.shape[0])
        tree.bits.append(split.numpy().astype(np.uint8))
        tree.leaves.append(level[~split])
        total += int((~split).sum())
        d = ((level[split][..., 1] - level[split][..., 0]) / width).argmax(-1)
        tree.dims.append(d.numpy().astype(np.uint8))
        hot = (hot | named)[split].repeat_interleave(2)
        level = pf.split(level[split], d) if bool(split.any()) else level[:0]
        depth += 1
    return np.concatenate(tree.bits), np.concatenate(tree.dims), torch.cat(tree.leaves)


def _meets(boxes: Tensor, domain: Tensor) -> Tensor:
    """(N,) bool: whether each box (N, n, 2) meets X."""
    return ((boxes[..., 0] <= domain[:, 1]) & (boxes[..., 1] >= domain[:, 0])).all(-1)


def _within_budget(level: Tensor, want: Tensor, first: Tensor, width: Tensor, room: int) -> Tensor:
    """The boxes of `want` to split, at most `room` of them (each split adds one leaf): those of
    `first` (the frontier) first, then the nearest to x* (z = 0) in units of the root's widths."""
    if int(want.sum()) <= room:
        return want
    idx = torch.nonzero(want).flatten()
    if room <= 0:
        return torch.zeros_like(want)
    centre = 0.5 * (level[idx, :, 0] + level[idx, :, 1]) / width
    rank = centre.abs().max(-1).values - first[idx].to(DTYPE)
    chosen = idx[torch.argsort(rank)[:room]]
    out = torch.zeros_like(want)
    out[chosen] = True
    return out


def kinematic_row(loop: ClosedLoop, domain: Tensor) -> int | None:
    """A state i with x_i' = x_j (j != i) at every one of 16 points of X (g's row zero, df_i/dx
    the unit row e_j), or None: a plant for which the state frame cannot succeed (docs/theory.md
    12.3). It only chooses the frames to try, never what is claimed."""
    plant = loop.plant
    if plant.g_varies:
        return None
    x = domain[:, 0] + torch.rand(16, plant.n, generator=torch.Generator().manual_seed(0), dtype=DTYPE) * \
        (domain[:, 1] - domain[:, 0])
    J = plant.jacobian(x)
    for i in range(plant.n):
        row = J[:, i, :]
        unit = ((row == 0) | (row == 1)).all() and bool((row == 1).sum(-1).eq(1).all())
        if bool((plant.g[i] == 0).all()) and unit and bool((row == row[:1]).all()) and float(row[0, i]) == 0.0:
            return i
    return None


def frames(loop: ClosedLoop, names: tuple, domain: Tensor | None = None) -> list[Frame]:
    """The candidate frames: `modal` (the closed loop's linearisation at x*, nominal parameters)
    and `state` (the identity), the state frame left out when others are tried and the plant has
    a kinematic row (`kinematic_row`)."""
    x_star = loop.controller.x_star.detach()
    out = []
    for name in names:
        if name == "state" and len(names) > 1 and domain is not None and kinematic_row(loop, domain) is not None:
            continue
        if name == "state":
            out.append(fr.identity(x_star))
        elif name == "modal":
            with torch.no_grad():
                f = fr.modal(loop.jacobian(x_star[None])[0], x_star)
            if f is not None:
                out.append(f)
        else:
            raise ConfigError(f"unknown frame {name!r} (modal, state)")
    return out


def find(loop: ClosedLoop, delta: float, domain: Tensor, options: InvariantOptions = InvariantOptions(),
         progress: Callable[..., None] = lambda **fields: None) -> InvariantRegion | None:
    """The largest invariant region the search finds in its budget over the candidate frames
    (module docstring); None where none contains x*. `progress` hears round (frame and round),
    boxes (leaves), members and volume after each round."""
    why = why_not(loop, domain)
    if why is not None:
        raise NotApplicable(f"no invariant region: {why}")
    deadline = None if options.time_limit is None else time.monotonic() + options.time_limit
    best = None
    for frame in frames(loop, options.frames, domain):
        r = _find_in(loop, delta, domain, frame, options, progress, deadline)
        if r is not None and (best is None or r.volume > best.volume):
            best = r
    return best


def _frontier(facts: _Facts, member: Tensor) -> Tensor:
    """(N,) bool: the leaves that fail `leaf_passes` across a face of a member (parts of them may
    pass), or, with no member yet, the leaves that meet x*."""
    out = torch.zeros_like(member)
    if not bool(member.any()):
        out[facts.seeds] = True
        return out
    i, _, j = facts.pairs
    out[j[member[i] & ~facts.leaf_ok[j]]] = True
    return out


def _find_in(loop, delta, domain, frame, options, progress, deadline) -> InvariantRegion | None:
    cache_leaf, cache_face, refine, best, stalled = {}, {}, set(), None, 0
    for r in range(options.rounds + 1):
        bits, dims, leaves = explore(loop, delta, domain, frame, options, refine, cache_leaf, deadline)
        facts = _facts(loop, delta, frame, domain, leaves, cache_leaf, cache_face)
        member, peeled = _members(facts)
        region = _verdict(loop, domain, frame, bits, dims, facts, member) if bool(member.any()) else None
        progress(round=f"{frame.name} {r}", boxes=leaves.shape[0], members=int(member.sum()),
                 volume=0.0 if region is None else region.volume)
        grown = region is not None and (best is None or region.volume > (1.0 + GROWTH) * best.volume)
        stalled = 0 if grown or best is None and region is None and r == 0 else stalled + 1
        if region is not None and (best is None or region.volume > best.volume):
            best = region
        grow = {_key(b) for b in leaves[peeled | _frontier(facts, member)]} - refine
        patience = STALL if best is not None else max(STALL, 2 * domain.shape[0])  # before a first region: every side halved twice
        if not grow or stalled >= patience or (deadline is not None and time.monotonic() > deadline):
            break
        refine |= grow
    return best
