name: coupled_oscillators_box
description: >
  Fully actuated (m = n = 2) and unstable in open loop: two coupled nonlinear oscillators. Its
  Jacobian is globally bounded, so both Theorem 2 (coupled_oscillators.yaml) and the box method on
  unbounded boxes (this file) certify contraction on all of R^2.
states: [x1, x2]
inputs: [u1, u2]
f:
  - 0.5*x1 + sin(x2)
  - x1 + 0.3*x2 - tanh(x1)
g:
  - [1, 0]
  - [0, 1]
equilibrium:
  x: [0, 0]
domain:
  x1: [-.inf, .inf]
  x2: [-.inf, .inf]
certificate: {method: box, rho: 0.2, metric: constant}
controller: {hidden: [16], alpha: 0.3, prestabilize: lqr}
