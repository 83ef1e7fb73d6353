name: quadrotor_hcd
description: >
  10-state quadrotor of Harapanahalli, Coogan and Davydov (arXiv 2603.28011), model as in
  github.com/gtfactslab/neural_contraction, quadrotor.py: position, velocity, mass-normalised
  thrust f and roll, pitch, yaw, with the thrust rate and the three angle rates as inputs (g
  constant); z points down and the thrust direction does not depend on yaw. Hover equilibrium,
  the peer's LQR weights, and the peer's verified region (training.py: p +- 10, v +- 5,
  f in grav (1 +- 1/3), phi, theta +- pi/8, psi +- pi/2), at rate 0.1 instead of the peer's 0.001.
states: [px, py, pz, vx, vy, vz, f, phi, theta, psi]
inputs: [u1, u2, u3, u4]
parameters: {grav: 9.81}
f:
  - vx
  - vy
  - vz
  - -f*sin(theta)
  - f*cos(theta)*sin(phi)
  - grav - f*cos(theta)*cos(phi)
  - 0
  - 0
  - 0
  - 0
g:
  - [0, 0, 0, 0]
  - [0, 0, 0, 0]
  - [0, 0, 0, 0]
  - [0, 0, 0, 0]
  - [0, 0, 0, 0]
  - [0, 0, 0, 0]
  - [1, 0, 0, 0]
  - [0, 1, 0, 0]
  - [0, 0, 1, 0]
  - [0, 0, 0, 1]
equilibrium:
  x: [0, 0, 0, 0, 0, 0, grav, 0, 0, 0]
  u: [0, 0, 0, 0]
domain:
  px: [-10, 10]
  py: [-10, 10]
  pz: [-10, 10]
  vx: [-5, 5]
  vy: [-5, 5]
  vz: [-5, 5]
  f: [grav - grav/3, grav + grav/3]
  phi: [-pi/8, pi/8]
  theta: [-pi/8, pi/8]
  psi: [-pi/2, pi/2]
certificate: {rho: 0.1}
controller: {lqr: {Q: [0.25, 0.25, 0.25, 1, 1, 1, 1, 1, 1, 1], R: [1, 1, 1, 1]}}
