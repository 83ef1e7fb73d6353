"""Outward-rounded arithmetic: round-off allowances, intervals, affine forms, definiteness tests."""
