name: spiral
system: quadrotor_hcd
description: >
  The peer's "spiral" reference (github.com/gtfactslab/neural_contraction, plots.py, spiral(t)
  and the `curves` list): flat outputs px = R sin(2 pi t/T), py = R cos(2 pi t/T),
  pz = t/2 - 7.5, psi = 0 with R = 5, T = 7.5, for t in [0, 15] (two turns of radius 5 m at
  about 4.19 m/s). The states come from the flat outputs exactly as in the peer's flat_to_x_u:
  v = pdot, a = pddot, f = sqrt(ax^2 + ay^2 + (grav - az)^2), theta = asin(-ax/f),
  phi = atan2(ay, grav - az); u = (fdot, phidot, thetadot, psidot). quadrotor_hcd has the
  peer's dynamics (quadrotor.py) with z pointing down, so pz rising from -7.5 to 0 is a descent
  of 7.5 m at 0.5 m/s onto the hover point, as in the peer's run.
t: [0, 15]
parameters: {R: 5.0, T: 7.5}
let:
  s: 2*pi*t/T
  px_d: R*sin(s)
  py_d: R*cos(s)
  pz_d: t/2 - 7.5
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
