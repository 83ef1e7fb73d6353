name: pendulum_u075
description: Inverted pendulum of Yang et al. (ICML 2024, Verified-Intelligence/Lyapunov_Stable_NN_Controllers, pendulum.py), continuous time, upright at theta = 0, |u| <= 0.75, box [-12, 12]^2.
states: [theta, omega]
inputs: [u]
parameters: {grav: 9.81, m: 0.15, l: 0.5, b: 0.1}
f:
  - omega
  - grav/l*sin(theta) - b/(m*l**2)*omega
g:
  - [0]
  - [1/(m*l**2)]
equilibrium:
  x: [0, 0]
domain:
  theta: [-12, 12]
  omega: [-12, 12]
input_bounds:
  u: [-0.75, 0.75]
