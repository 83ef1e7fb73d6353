name: pendulum_global
description: Damped pendulum, set-point stabilization at (pi/4, 0) (paper, section IV-A); X = R^2, a global certificate.
states: [theta, omega]
inputs: [tau]
parameters: {grav: 9.81, m: 0.15, l: 0.5, c: 0.1}
f:
  - omega
  - (-m*grav*l*sin(theta) - c*omega) / (m*l**2)
g:
  - [0]
  - [1/(m*l**2)]
equilibrium:
  x: [pi/4, 0]
domain:
  theta: [-.inf, .inf]
  omega: [-.inf, .inf]
certificate: {method: box, rho: 0.5, metric: constant}
controller: {hidden: [32, 32], alpha: 0.3, prestabilize: lqr}
