"""Certified tracking of references: the reference files and the tube a certificate gives them."""
