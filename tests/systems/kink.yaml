name: kink
description: >
  A test system whose df/dx jumps: CasADi turns sqrt((x1 - 0.3)**2) into |x1 - 0.3|, whose
  derivative sign(x1 - 0.3) has zero second derivative in the expression graph. Bounds that
  rest on d2f/dx2 (Lipschitz constants, mean value forms) must not be used for it.
states: [x1, x2]
inputs: [u1]
f:
  - x2
  - 3*sqrt((x1 - 0.3)**2) - x2
g:
  - [0]
  - [1]
equilibrium:
  x: [0.3, 0]
domain:
  x1: [-1, 1]
  x2: [-1, 1]
certificate: {metric: identity}
