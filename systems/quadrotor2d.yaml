name: quadrotor2d
description: >
  Planar quadrotor in the world frame (x, z, pitch theta and their rates), two rotor thrusts; the
  thrust direction, and so g(x), depends on theta. Hover equilibrium, each thrust limited to
  [0, 2.5 m g / 2] (Tedrake, Underactuated Robotics, ch. 3; parameters as in pvtol.yaml). On
  positions and velocities +-0.2, theta +-0.1 (at +-0.3, +-0.15 the LQR part alone certifies 6 % of X
  within the baseline budget).
states: [x, z, theta, vx, vz, w]
inputs: [u1, u2]
parameters: {mass: 0.486, J: 0.00383, arm: 0.25, grav: 9.81}
f:
  - vx
  - vz
  - w
  - 0
  - -grav
  - 0
g:
  - [0, 0]
  - [0, 0]
  - [0, 0]
  - [-sin(theta)/mass, -sin(theta)/mass]
  - [cos(theta)/mass, cos(theta)/mass]
  - [arm/J, -arm/J]
equilibrium:
  x: [0, 0, 0, 0, 0, 0]
  u: [mass*grav/2, mass*grav/2]
domain:
  x: [-0.2, 0.2]
  z: [-0.2, 0.2]
  theta: [-0.1, 0.1]
  vx: [-0.2, 0.2]
  vz: [-0.2, 0.2]
  w: [-0.2, 0.2]
input_bounds:
  u1: [0, 2.5*mass*grav/2]
  u2: [0, 2.5*mass*grav/2]
certificate: {rho: 0.1}
