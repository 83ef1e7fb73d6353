"""The certificate file: the typed record, safe load and atomic save, and verify."""
