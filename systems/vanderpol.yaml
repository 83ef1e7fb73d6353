name: vanderpol
description: Controlled Van der Pol oscillator (unstable limit cycle in open loop), stabilized at the origin.
states: [x1, x2]
inputs: [u]
parameters: {mu: 1.0}
f:
  - x2
  - mu*(1 - x1**2)*x2 - x1
g:
  - [0]
  - [1]
equilibrium:
  x: [0, 0]
domain:
  x1: [-2, 2]
  x2: [-2, 2]
