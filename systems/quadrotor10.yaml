name: quadrotor10
description: >
  10-state quadrotor (as in C3M, Sun, Jha and Fan 2021): position, velocity, mass-normalised thrust f
  and roll, pitch, yaw, with the thrust rate and the three angle rates as inputs, so that g is
  constant; z points down. Stabilized at hover on a small box; all certificate, controller and
  train defaults (box, rho = 0.1, constant metric). CERTIFIED with the defaults in about 10 s
  (docs/results.md: also on the box scaled by 2 and by 4).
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
  px: [-0.2, 0.2]
  py: [-0.2, 0.2]
  pz: [-0.2, 0.2]
  vx: [-0.2, 0.2]
  vy: [-0.2, 0.2]
  vz: [-0.2, 0.2]
  f: [grav - 0.2, grav + 0.2]
  phi: [-0.05, 0.05]
  theta: [-0.05, 0.05]
  psi: [-0.05, 0.05]
