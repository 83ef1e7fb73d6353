"""The kinds of contraction metric a file may name (certificate.metric), one module each.

A new kind is a module that subclasses ccmcert.model.metrics.Metric (with `kind`, `fixed_kind`,
`learned`, `for_system`, `from_config`, and where it needs them `check_loaded` and
`check_system`) and one entry in KINDS below: the system file's choices, the warm start of
training, the rebuilding of a record in `verify` and in worker processes all come from here.
"""

from __future__ import annotations

from ccmcert.model.metric_constant import ConstantMetric
from ccmcert.model.metric_identity import IdentityMetric
from ccmcert.model.metric_neural import NeuralMetric
from ccmcert.model.metrics import Metric, Tensor

KINDS: dict[str, type[Metric]] = {cls.kind: cls for cls in (IdentityMetric, ConstantMetric, NeuralMetric)}


def kind(name: str) -> type[Metric]:
    """The class of the metric kind `name` (a ValueError naming the allowed kinds otherwise)."""
    try:
        return KINDS[name]
    except (KeyError, TypeError):
        raise ValueError(f"metric kind {name!r}; allowed: {', '.join(KINDS)}") from None


def metric_for(spec, M0: Tensor | None = None, seed: int = 0) -> Metric:
    """The file's metric kind, for training on `spec`, warm-started from M0 where the kind learns."""
    return kind(spec.certificate.metric).for_system(spec, M0, seed)


def metric_from_config(cfg: dict, spec, x_star: Tensor) -> Metric:
    """A record's metric, before its state is loaded (ValueError names a wrong field)."""
    return kind(cfg.get("kind") if isinstance(cfg, dict) else cfg).from_config(cfg, spec, x_star)
