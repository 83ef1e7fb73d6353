"""The certified region of attraction (docs/theory.md, section 6), input limits and tubes."""
