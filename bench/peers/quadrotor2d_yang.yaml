name: quadrotor2d_yang
description: >
  The 2-D quadrotor of Yang et al. (ICML 2024, Verified-Intelligence/Lyapunov_Stable_NN_Controllers,
  quadrotor2d.py) in continuous time: the plant of systems/quadrotor2d.yaml with their box x, z +-0.75,
  theta +-1.57, xdot, zdot +-4, thetadot +-3 and thrusts in [0, 2.5 m g / 2] = [0, 5.9596].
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
  x: [-0.75, 0.75]
  z: [-0.75, 0.75]
  theta: [-1.57, 1.57]
  vx: [-4, 4]
  vz: [-4, 4]
  w: [-3, 3]
input_bounds:
  u1: [0, 2.5*mass*grav/2]
  u2: [0, 2.5*mass*grav/2]
