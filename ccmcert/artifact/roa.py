"""`ccmcert roa`: the invariant region of a certificate's closed loop on its system's X, beside
the ellipsoid the certificate records, and their union (docs/theory.md, section 12): both are
forward invariant sets on which the loop contracts, so the union is one too.

The certificate is verified first; the region is then searched and checked from the loop alone
(ccmcert.region.invariant), so nothing about it is read from the file. The region's claim holds
for the controller u = clip_U(pi(x)) as well as for pi: the actuator never saturates on it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from ccmcert.artifact.artifact import Certificate
from ccmcert.region import invariant as inv
from ccmcert.run import Run

DTYPE = torch.float64


@dataclass(frozen=True)
class RoaResult:
    """What `roa` found: the region (None where none contains x*), the certificate's ellipsoid
    volume, and why there is no region when there is none."""

    system: str
    certificate_verdict: str
    region: inv.InvariantRegion | None
    ellipsoid_volume: float
    union_volume: float            # a lower bound of the volume of the union of the region and the ellipsoid
    domain_volume: float
    reason: str
    seconds: float
    limited: bool = False          # whether the system has input limits

    @property
    def certified(self) -> bool:
        return self.region is not None

    @property
    def gain(self) -> float:
        """The region's volume over the ellipsoid's (inf where the certificate records none)."""
        if self.region is None:
            return 0.0
        return self.region.volume / self.ellipsoid_volume if self.ellipsoid_volume > 0 else math.inf

    def to_dict(self) -> dict:
        return {"verdict": "CERTIFIED" if self.certified else "NOT CERTIFIED", "system": self.system,
                "certificate_verdict": self.certificate_verdict, "reason": self.reason,
                "region": None if self.region is None else self.region.summary(),
                "ellipsoid_volume": self.ellipsoid_volume, "union_volume": self.union_volume,
                "domain_volume": self.domain_volume,
                "gain_over_ellipsoid": self.gain if math.isfinite(self.gain) else None, "seconds": self.seconds}


def roa(cert: Certificate, options: inv.InvariantOptions | None = None, run: Run | None = None) -> RoaResult:
    """Verify the certificate, then search its loop's invariant region on the system's X."""
    from ccmcert.artifact.verify import Options, verify_certificate

    options, run, start = options or inv.InvariantOptions(), run or Run(), time.monotonic()
    domain = torch.as_tensor(cert.system.domain, dtype=DTYPE)
    ell = cert.region_of_attraction
    ell_volume = 0.0 if ell is None else float(ell.volume)
    vol_x = float((domain[:, 1] - domain[:, 0]).prod())

    def result(region, reason: str, verdict: str) -> RoaResult:
        union = ell_volume
        if region is not None:
            M = cert.metric.fixed()
            union = max(region.volume, ell_volume)
            if ell is not None and ell.matrix is not None:  # the ellipsoid alone, not its ball: no double count
                extra = inv.outside_ellipsoid(region, ell.center, M.detach(), ell.level)
                union = max(union, ell.ellipsoid_volume + extra)
        return RoaResult(cert.system.name, verdict, region, ell_volume, union, vol_x, reason, time.monotonic() - start,
                         cert.system.input_bounds is not None)

    checked = verify_certificate(cert, Options(), run)
    if not checked.report.certified:
        return result(None, f"the certificate does not verify: {checked.report.reason}", checked.report.verdict)
    loop = cert.loop()
    why = inv.why_not(loop, domain)
    if why is not None:
        return result(None, why, checked.report.verdict)
    run.progress.start(description="invariant region")
    try:
        region = inv.find(loop, cert.delta, domain, options, progress=lambda **f: run.progress.update(**f))
    finally:
        run.progress.stop()
    if region is None:
        return result(None, "no union of leaves holding x* passed (every candidate frame tried)", checked.report.verdict)
    return result(region, "", checked.report.verdict)
