name: quadrotor_hcd_steep
description: >
  systems/quadrotor_hcd.yaml (the model of arXiv 2603.28011) with roll and pitch up to +- pi/3, at
  rate 0.1: no constant metric contracts on this region with any controller (ccmcert.obstruction
  proves it on the grid, docs/theory.md 8.3), so the region is grown towards X
  (certificate.region: grow); the LMI designed for each sub-box certifies up to 7/8 of X. The
  peer's LQR weights, defaults otherwise.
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
  phi: [-pi/3, pi/3]
  theta: [-pi/3, pi/3]
  psi: [-pi/2, pi/2]
certificate: {rho: 0.1, region: grow}
controller: {lqr: {Q: [0.25, 0.25, 0.25, 1, 1, 1, 1, 1, 1, 1], R: [1, 1, 1, 1]}}
