name: figure8
system: quadrotor_hcd
description: >
  The peer's "figure_eight" reference (github.com/gtfactslab/neural_contraction, plots.py,
  figure_eight(t) and the `curves` list): flat outputs px = R sin(2 pi t/T),
  py = (R/2) sin(4 pi t/T), pz = 0, psi = 0 with R = 5, T = 10, for t in [0, 15] (one and a half
  laps of a horizontal figure eight 10 m by 5 m). The states come from the flat outputs exactly
  as in the peer's flat_to_x_u: v = pdot, a = pddot, f = sqrt(ax^2 + ay^2 + (grav - az)^2),
  theta = asin(-ax/f), phi = atan2(ay, grav - az); u = (fdot, phidot, thetadot, psidot).
  Same dynamics and z-down convention as the peer's quadrotor.py. The roll reaches about 0.383
  rad, just inside the certified +-pi/8 (0.3927).
t: [0, 15]
parameters: {R: 5.0, T: 10.0}
let:
  s: 2*pi*t/T
  px_d: R*sin(s)
  py_d: R*sin(2*s)/2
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
  psi: 0
u: solve
path: [px, py, pz]
