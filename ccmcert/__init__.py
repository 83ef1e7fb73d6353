"""ccmcert: certified neural control with contraction metrics.

Public API: `load_system(path)`, `certify(spec, run, output)` with its `Run`, and
`load_certificate(path)`; see docs/artifact.md. The names are
imported on first use (PEP 562), so that `import ccmcert` alone is light: the command line
installs its signal handlers before torch and CasADi load (ccmcert.__main__).
"""

from __future__ import annotations

import importlib

from ccmcert._version import __version__

# The floors of the package, from the rules up to the command line: a module imports only
# modules of its own subpackage or of one below (and the ground modules _version, errors, run,
# _interrupt beside this file). tests/test_architecture.py checks it, and that docs/architecture.md
# and the README list the same.
LAYERS = ("arith", "system", "model", "claims", "region", "parallel", "design", "artifact", "track", "sim", "export",
          "train", "cli")

_EXPORTS = {"Certificate": "artifact.artifact", "load_certificate": "artifact.artifact", "ArtifactError": "errors",
            "CcmcertError": "errors", "ConfigError": "errors", "SpecError": "errors", "UnsupportedOpError": "errors",
            "SystemSpec": "model.spec", "load_system": "model.spec", "loads_system": "model.spec",
            "certify": "train.pipeline", "Certified": "train.pipeline", "Run": "run"}

__all__ = ["Certificate", "load_certificate", "load_system", "loads_system", "SystemSpec", "certify", "Certified", "Run",
           "CcmcertError", "ConfigError",
           "SpecError", "ArtifactError", "UnsupportedOpError", "__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
