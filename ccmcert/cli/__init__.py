"""The `ccmcert` command line."""
