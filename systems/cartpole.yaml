name: cartpole
description: >
  Cart-pole (frictionless cart, point-mass pole), upright equilibrium, force on the cart. The pole
  angle phi is measured from upright; g(x) depends on phi (Tedrake, Underactuated Robotics, ch. 3,
  with theta = pi + phi).
states: [p, phi, v, omega]
inputs: [force]
parameters: {mc: 1.0, mp: 0.1, l: 0.5, grav: 9.81}
f:
  - v
  - omega
  - -mp*sin(phi)*(l*omega**2 - grav*cos(phi)) / (mc + mp*sin(phi)**2)
  - (-mp*l*omega**2*cos(phi)*sin(phi) + (mc + mp)*grav*sin(phi)) / (l*(mc + mp*sin(phi)**2))
g:
  - [0]
  - [0]
  - [1 / (mc + mp*sin(phi)**2)]
  - [cos(phi) / (l*(mc + mp*sin(phi)**2))]
equilibrium:
  x: [0, 0, 0, 0]
domain:
  p: [-0.5, 0.5]
  phi: [-0.3, 0.3]
  v: [-0.5, 0.5]
  omega: [-0.5, 0.5]
certificate: {rho: 0.1}
