name: linear2
description: A damped double integrator, xdot = A x + B u (tests of tracking with known answers).
states: [p, v]
inputs: [u]
f: [v, -0.5*v]
g: [[0], [1]]
equilibrium:
  x: [0, 0]
domain:
  p: [-2, 2]
  v: [-2, 2]
input_bounds:
  u: [-6, 6]
certificate: {method: box, rho: 0.5, metric: constant}
controller: {hidden: [8], prestabilize: lqr}
train: {region_rounds: 0, falsify: 2000}
