"""One exception hierarchy. Every error a user can cause is a `CcmcertError`;
the CLI turns it into a one-line message and exit code 2."""

from __future__ import annotations

import reprlib

_repr = reprlib.Repr()
_repr.maxstring, _repr.maxother, _repr.maxlist, _repr.maxdict, _repr.maxlevel = 80, 80, 8, 8, 3
MAX_MESSAGE = 600


def shown(value) -> str:
    """A bounded repr of a user's value for messages (a hostile value cannot flood the output)."""
    return _repr.repr(value)


def one_line(text: str) -> str:
    """Messages are one line and bounded in length."""
    text = str(text).replace("\r", "\\r").replace("\n", "\\n")
    return text if len(text) <= MAX_MESSAGE else text[: MAX_MESSAGE - 3] + "..."


class CcmcertError(Exception):
    """Base class: a problem with the user's input, never a bug."""


class SpecError(CcmcertError):
    """A system file is malformed. The message names the file, the key and the bad value."""

    def __init__(self, path: str, key: str, message: str):
        self.path, self.key = str(path), one_line(key)
        super().__init__(one_line(f"{path}: {self.key}: {message}"))


class UnsupportedOpError(CcmcertError):
    """An operation without a sound interval rule (fail closed rather than guess)."""


class ArtifactError(CcmcertError):
    """A certificate file cannot be read, or is not one this version understands."""

    def __init__(self, path: str, message: str):
        self.path = str(path)
        super().__init__(one_line(f"{path}: {message}"))


class ConfigError(CcmcertError):
    """An option or setting has a value the tool cannot use."""


class NotCertifiedError(CcmcertError):
    """An operation that needs a CERTIFIED certificate was given another verdict (the CLI exits 1)."""


class ExportError(CcmcertError):
    """An exported controller cannot be written or read. The message names the file."""

    def __init__(self, path: str, message: str):
        self.path = str(path)
        super().__init__(one_line(f"{path}: {message}"))


class ExportCheckError(ExportError):
    """The exported function disagrees with the certificate's controller; nothing was written (the CLI exits 1)."""
