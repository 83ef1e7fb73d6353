"""ccmcert: certified neural control with contraction metrics.

Public API: `load_system(path)` and `load_certificate(path)`; see docs/artifact.md.
"""

from ._version import __version__  # noqa: E402
from .artifact import Certificate, load_certificate  # noqa: E402
from .errors import ArtifactError, CcmcertError, ConfigError, SpecError, UnsupportedOpError  # noqa: E402
from .spec import SystemSpec, load_system, loads_system  # noqa: E402

__all__ = ["Certificate", "load_certificate", "load_system", "loads_system", "SystemSpec", "CcmcertError", "ConfigError",
           "SpecError", "ArtifactError", "UnsupportedOpError", "__version__"]
