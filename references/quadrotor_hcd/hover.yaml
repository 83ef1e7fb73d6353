name: hover
system: quadrotor_hcd
description: >
  The peer's "hover" reference (github.com/gtfactslab/neural_contraction, plots.py, hover(t) and
  the `curves` list): flat outputs p(t) = 0, psi(t) = 0 for t in [0, 15]. Through the peer's
  flat-output map (plots.py, flat_to_x_u) this is the equilibrium x = (0, 0, 0, 0, 0, 0, grav, 0,
  0, 0), u = 0, held for 15 s. Same dynamics and z-down convention as the peer's quadrotor.py.
t: [0, 15]
x:
  px: 0
  py: 0
  pz: 0
  vx: 0
  vy: 0
  vz: 0
  f: grav
  phi: 0
  theta: 0
  psi: 0
u: solve
path: [px, py, pz]
