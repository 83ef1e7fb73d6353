"""The export formats `ccmcert export --format` offers, one module each behind codegen.Format.

A new format is a module with a class that has the protocol's name, suffix, available,
check_name, main_file, build, evaluate and read_metadata, and one entry below: the command's
choices, the file-name checks, `export --check` and `verify --against` all come from here.
"""

from __future__ import annotations

from ccmcert.export.codegen import Format
from ccmcert.export.export_c import CFormat
from ccmcert.export.export_casadi import CasadiFormat
from ccmcert.export.export_onnx import OnnxFormat

FORMATS: dict[str, Format] = {f.name: f for f in (CasadiFormat(), CFormat(), OnnxFormat())}
