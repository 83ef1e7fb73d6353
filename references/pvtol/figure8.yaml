name: figure8
system: pvtol
description: >
  A small vertical figure eight for the planar VTOL, built from its flat outputs, the position
  (px, pz) (z up): px_d = A sin(w t), pz_d = (A/2) sin(2 w t) with A = 0.2 m, w = 1 rad/s, two
  laps over t in [0, 4 pi]. With the world acceleration (ax, az), the thrust direction gives the
  roll phi_d = atan2(-ax, grav + az) (grav + az > 0 throughout), the body-frame velocities are
  the world velocity rotated by -phi_d (vx = cos(phi) Vx + sin(phi) Vz,
  vz = -sin(phi) Vx + cos(phi) Vz) and phidot_d is the derivative of phi_d. So the four
  unactuated rows (px, pz, phi, vx) hold exactly and `solve` gives the two rotor thrusts
  exactly: u1 + u2 = mass (vzdot + vx phidot + grav cos phi), u1 - u2 = (J/arm) phiddot.
  The reference uses at most 40 % of each state's range around hover (px, vx, vz up to 0.2
  of 0.5, pz 0.1 of 0.5, phi about 0.021 of 0.2, phidot about 0.021 of 0.5); each thrust stays
  in about [2.29, 2.48] N (hover: mass grav / 2 = 2.38 N).
t: [0, 4*pi]
parameters: {A: 0.2, w: 1.0}
let:
  px_r: A*sin(w*t)
  pz_r: A*sin(2*w*t)/2
  Vx_r: {derivative: px_r}
  Vz_r: {derivative: pz_r}
  ax_r: {derivative: px_r, order: 2}
  az_r: {derivative: pz_r, order: 2}
  phi_r: atan2(-ax_r, grav + az_r)
  phidot_r: {derivative: phi_r}
  vx_r: cos(phi_r)*Vx_r + sin(phi_r)*Vz_r
  vz_r: -sin(phi_r)*Vx_r + cos(phi_r)*Vz_r
x:
  px: px_r
  pz: pz_r
  phi: phi_r
  vx: vx_r
  vz: vz_r
  phidot: phidot_r
u: solve
path: [px, pz]
