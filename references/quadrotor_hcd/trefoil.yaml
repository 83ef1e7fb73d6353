name: trefoil
system: quadrotor_hcd
description: >
  The peer's "trefoil" reference (github.com/gtfactslab/neural_contraction, plots.py, trefoil(t)
  and the `curves` list): with s = 2 pi t/T, flat outputs px = R (sin s + 2 sin 2s),
  py = R (cos s - 2 cos 2s), pz = -R sin 3s, psi = 0 with R = 1.75, T = 15, for t in [0, 15]
  (one lap of a trefoil knot). The states come from the flat outputs exactly as in the peer's
  flat_to_x_u: v = pdot, a = pddot, f = sqrt(ax^2 + ay^2 + (grav - az)^2),
  theta = asin(-ax/f), phi = atan2(ay, grav - az); u = (fdot, phidot, thetadot, psidot).
  Same dynamics and z-down convention as the peer's quadrotor.py (pz = -R sin 3s as the peer
  writes it, z down).
t: [0, 15]
parameters: {R: 1.75, T: 15.0}
let:
  s: 2*pi*t/T
  px_d: R*(sin(s) + 2*sin(2*s))
  py_d: R*(cos(s) - 2*cos(2*s))
  pz_d: -R*sin(3*s)
  vx_d: {derivative: px_d}
  vy_d: {derivative: py_d}
  vz_d: {derivative: pz_d}
  ax_d: {derivative: px_d, order: 2}
  ay_d: {derivative: py_d, order: 2}
  az_d: {derivative: pz_d, order: 2}
  f_d: sqrt(ax_d**2 + ay_d**2 + (grav - az_d)**2)
  theta_d: asin(-ax_d/f_d)
  phi_d: atan2(ay_d, grav - az_d)
x:
  px: px_d
  py: py_d
  pz: pz_d
  vx: vx_d
  vy: vy_d
  vz: vz_d
  f: f_d
  phi: phi_d
  theta: theta_d
  psi: 0
u: solve
path: [px, py, pz]
