name: manchester3d
description: >
  The three-state system of Andrieu and Prieur (2008) and Manchester and Slotine (2017), used in the
  paper's section IV-B; LQR pre-stabilized at the origin (cost x'x + u^2), then the NN widens the
  certified region.
states: [x1, x2, x3]
inputs: [u]
f:
  - -x1 + x3
  - x1**2 - x2 - 2*x1*x3 + x3
  - -x2
g:
  - [0]
  - [0]
  - [1]
equilibrium:
  x: [0, 0, 0]
domain:
  x1: [-2, 2]
  x2: [-2, 2]
  x3: [-2, 2]
certificate: {method: box, rho: 0.1, metric: constant}
controller: {hidden: [64], alpha: 0.3, prestabilize: lqr, lqr: {Q: [1, 1, 1], R: [1]}}
