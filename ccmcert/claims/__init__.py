"""What a certificate claims and how it is decided: bounds, obligations, the search, proofs, reports."""
