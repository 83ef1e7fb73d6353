name: linear2_damping
description: The damped double integrator of linear2.yaml with its damping known to [0.4, 0.6] and actuator limits (invariant regions under uncertain parameters).
states: [p, v]
inputs: [u]
parameters: {c: {range: [0.4, 0.6], nominal: 0.5}}
f: [v, -c*v]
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
