name: swing
system: inverted_pendulum
description: >
  A smooth swing of the inverted pendulum about its set point 2: theta_d = 2 + A sin(w t) with
  A = 0.5 rad and w = 2 rad/s (period pi s) for t in [0, 10], omega_d its derivative, and the
  torque from `solve`, tau_d = m l^2 omegadot_d - m grav l sin(theta_d) + c omega_d, which stays in about
  [-0.78, -0.49] N m. theta_d
  uses a third of the domain's half-width 1.5 around 2, omega_d a quarter of the domain's 4.
t: [0, 10]
parameters: {A: 0.5, w: 2.0}
let:
  theta_r: 2 + A*sin(w*t)
  omega_r: {derivative: theta_r}
x:
  theta: theta_r
  omega: omega_r
u: solve
path: [theta, omega]
