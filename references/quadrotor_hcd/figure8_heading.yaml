name: figure8_heading
system: quadrotor_hcd
description: >
  The peer's "figure_eight_heading" reference (github.com/gtfactslab/neural_contraction,
  plots.py, figure_eight_heading(t) and the `curves` list): with s = 2 pi t/T, flat outputs
  px = R sin s, py = (R/2) sin 2s, pz = 0 and the heading of the velocity,
  psi = atan2(cos 2s, cos s), with R = 3, T = 15, for t in [0, 15] (one lap of a horizontal
  figure eight 6 m by 3 m, nose along the path). The other states come from the flat outputs
  exactly as in the peer's flat_to_x_u. The peer's psi is atan2's value in (-pi, pi], which
  jumps by 2 pi where the heading crosses pi (t = 5.625 and t = 9.375); a reference must be
  smooth, so psi here is the continuous heading atan2(cos s, -cos 2s) - pi/2, equal to the
  peer's psi modulo 2 pi (the same for t < 5.625 and t > 9.375, 2 pi less in between), with the
  same psidot = u4 as the peer's. The heading turns from pi/4 down to -5 pi/4 and back, so it
  leaves the certified psi range [-pi/2, pi/2] at t = 3.75 (the peer's wrapped psi leaves it
  there too): this reference is outside the certified domain by the peer's own definition.
t: [0, 15]
parameters: {R: 3.0, T: 15.0}
let:
  s: 2*pi*t/T
  px_d: R*sin(s)
  py_d: R*sin(2*s)/2
  psi_d: atan2(cos(s), -cos(2*s)) - pi/2
  vx_d: {derivative: px_d}
  vy_d: {derivative: py_d}
  ax_d: {derivative: px_d, order: 2}
  ay_d: {derivative: py_d, order: 2}
  f_d: sqrt(ax_d**2 + ay_d**2 + grav**2)
  theta_d: asin(-ax_d/f_d)
  phi_d: atan2(ay_d, grav)
x:
  px: px_d
  py: py_d
  pz: 0
  vx: vx_d
  vy: vy_d
  vz: 0
  f: f_d
  phi: phi_d
  theta: theta_d
  psi: psi_d
u: solve
path: [px, py, pz]
