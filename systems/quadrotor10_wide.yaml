name: quadrotor10_wide
description: >
  systems/quadrotor10.yaml's dynamics (the thrust direction turns with yaw) on the region of arXiv
  2603.28011 (p +- 10, v +- 5, f in grav (1 +- 1/3), phi, theta +- pi/8, psi +- pi/2) at rate
  0.01. No constant metric contracts on this region with any controller (ccmcert.obstruction
  proves it on the grid, docs/theory.md 8.3), so the certificate is the largest sub-box
  x* + s (X - x*) that training certifies (region grow): the LMI designed for each sub-box
  certifies up to s = 7/8 (docs/results.md); defaults otherwise.
states: [px, py, pz, vx, vy, vz, f, phi, theta, psi]
inputs: [df, dphi, dtheta, dpsi]
parameters: {grav: 9.81}
f:
  - vx
  - vy
  - vz
  - -f*(cos(phi)*sin(theta)*cos(psi) + sin(phi)*sin(psi))
  - -f*(cos(phi)*sin(theta)*sin(psi) - sin(phi)*cos(psi))
  - grav - f*cos(phi)*cos(theta)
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
certificate: {rho: 0.01, region: grow}
