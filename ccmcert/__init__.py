"""ccmcert: certified neural control with contraction metrics.

Public API: `load_system(path)`, `certify(spec, run, output)` with its `Run`, and
`load_certificate(path)`; see docs/artifact.md. The names are
imported on first use (PEP 562), so that `import ccmcert` alone is light: the command line
installs its signal handlers before torch and CasADi load (ccmcert.__main__).
"""

from __future__ import annotations

import importlib

from ._version import __version__

_EXPORTS = {"Certificate": "artifact", "load_certificate": "artifact", "ArtifactError": "errors",
            "CcmcertError": "errors", "ConfigError": "errors", "SpecError": "errors", "UnsupportedOpError": "errors",
            "SystemSpec": "spec", "load_system": "spec", "loads_system": "spec", "certify": "pipeline",
            "Certified": "pipeline", "Run": "run"}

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
