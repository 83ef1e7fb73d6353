"""Linear designs: LQR, the convex synthesis, the constant-metric obstruction, the prestabilization."""
