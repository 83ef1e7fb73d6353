name: pvtol
description: >
  Planar vertical take-off and landing aircraft with body-frame velocities (Singh, Majumdar, Slotine
  and Pavone 2017), so that the input matrix is constant; stabilized at hover.
states: [px, pz, phi, vx, vz, phidot]
inputs: [u1, u2]
parameters: {mass: 0.486, J: 0.00383, arm: 0.25, grav: 9.81}
f:
  - vx*cos(phi) - vz*sin(phi)
  - vx*sin(phi) + vz*cos(phi)
  - phidot
  - vz*phidot - grav*sin(phi)
  - -vx*phidot - grav*cos(phi)
  - 0
g:
  - [0, 0]
  - [0, 0]
  - [0, 0]
  - [0, 0]
  - [1/mass, 1/mass]
  - [arm/J, -arm/J]
equilibrium:
  x: [0, 0, 0, 0, 0, 0]
domain:
  px: [-0.5, 0.5]
  pz: [-0.5, 0.5]
  phi: [-0.2, 0.2]
  vx: [-0.5, 0.5]
  vz: [-0.5, 0.5]
  phidot: [-0.5, 0.5]
