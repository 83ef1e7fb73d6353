name: swing
system: pendulum
description: >
  A smooth swing of the damped pendulum about its set point pi/4: theta_d = pi/4 + A sin(w t)
  with A = 0.5 rad and w = 2 rad/s (period pi s) for t in [0, 10], omega_d its derivative, and
  the torque from `solve`, tau_d = m l^2 omegadot_d + m grav l sin(theta_d) + c omega_d, which
  stays in about [0.26, 0.69] N m (the set point's torque is 0.52). theta_d uses a third of the
  domain's half-width 1.5 around pi/4, omega_d a quarter of the domain's 4.
t: [0, 10]
parameters: {A: 0.5, w: 2.0}
let:
  theta_r: pi/4 + A*sin(w*t)
  omega_r: {derivative: theta_r}
x:
  theta: theta_r
  omega: omega_r
u: solve
path: [theta, omega]
