name: pendulum_uncertain
description: >
  The paper's damped pendulum (section IV-A) with its mass and damping known to +-10 %: the
  certificate holds for every m in [0.135, 0.165] and c in [0.09, 0.11]. g = 1/(m l^2) depends on m.
states: [theta, omega]
inputs: [tau]
parameters: {grav: 9.81, m: [0.135, 0.165], l: 0.5, c: [0.09, 0.11]}
f:
  - omega
  - (-m*grav*l*sin(theta) - c*omega) / (m*l**2)
g:
  - [0]
  - [1/(m*l**2)]
equilibrium:
  x: [pi/4, 0]
domain:
  theta: [pi/4 - 1.5, pi/4 + 1.5]
  omega: [-4, 4]
certificate: {method: box, rho: 0.5, metric: constant}
controller: {hidden: [32, 32], alpha: 0.3, prestabilize: lqr}
