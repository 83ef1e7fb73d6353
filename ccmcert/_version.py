"""The version of ccmcert (one place; pyproject.toml reads it)."""

__version__ = "0.3.0"
