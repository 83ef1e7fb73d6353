"""One exception hierarchy. Every error a user can cause is a `CcmcertError`;
the CLI turns it into a one-line message and exit code 2."""

from __future__ import annotations


class CcmcertError(Exception):
    """Base class: a problem with the user's input, never a bug."""


class SpecError(CcmcertError):
    """A system file is malformed. The message names the file, the key and the bad value."""

    def __init__(self, path: str, key: str, message: str):
        self.path, self.key = str(path), key
        super().__init__(f"{path}: {key}: {message}")


class UnsupportedOpError(CcmcertError):
    """An operation without a sound interval rule (fail closed rather than guess)."""


class ArtifactError(CcmcertError):
    """A certificate file cannot be read, or is not one this version understands."""

    def __init__(self, path: str, message: str):
        self.path = str(path)
        super().__init__(f"{path}: {message}")


class ConfigError(CcmcertError):
    """An option or setting has a value the tool cannot use."""
