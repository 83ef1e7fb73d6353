name: quadrotor2d
description: >
  Planar quadrotor in the world frame (x, z, pitch theta and their rates), two rotor thrusts; the
  thrust direction, and so g(x), depends on theta. Hover equilibrium, each thrust limited to
  [0, 2.5 m g / 2] (Tedrake, Underactuated Robotics, ch. 3; parameters as in pvtol.yaml).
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
  x: [-0.5, 0.5]
  z: [-0.5, 0.5]
  theta: [-0.2, 0.2]
  vx: [-0.5, 0.5]
  vz: [-0.5, 0.5]
  w: [-0.5, 0.5]
input_bounds:
  u1: [0, 2.5*mass*grav/2]
  u2: [0, 2.5*mass*grav/2]
certificate: {rho: 0.1}
