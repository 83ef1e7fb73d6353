name: two_link_arm
description: >
  Two-link planar arm in a horizontal plane (no gravity), uniform rods, viscous joint damping,
  torques at both joints: M(q) qdd + C(q, qd) qd + cd qd = tau, so g(x) = [0; M(q)^-1] depends on
  the elbow angle q2 (Spong, Hutchinson and Vidyasagar, Robot Modeling and Control, section 7.4;
  Murray, Li and Sastry, section 4.2). Held at rest at q = (0, pi/2), joints +-0.3, rates +-0.5
  (at +-0.5 and +-1 a 900 s training certified 0.2 % of X).
states: [q1, q2, dq1, dq2]
inputs: [tau1, tau2]
parameters:
  m1: 1.0
  m2: 1.0
  l1: 1.0
  lc1: 0.5
  lc2: 0.5
  I1: 1/12
  I2: 1/12
  cd: 0.1
  a: I1 + I2 + m1*lc1**2 + m2*(l1**2 + lc2**2)
  b: m2*l1*lc2
  d: I2 + m2*lc2**2
f:
  - dq1
  - dq2
  - (d*(b*sin(q2)*(2*dq1*dq2 + dq2**2) - cd*dq1) - (d + b*cos(q2))*(-b*sin(q2)*dq1**2 - cd*dq2)) / (a*d - d**2 - b**2*cos(q2)**2)
  - (-(d + b*cos(q2))*(b*sin(q2)*(2*dq1*dq2 + dq2**2) - cd*dq1) + (a + 2*b*cos(q2))*(-b*sin(q2)*dq1**2 - cd*dq2)) / (a*d - d**2 - b**2*cos(q2)**2)
g:
  - [0, 0]
  - [0, 0]
  - [d / (a*d - d**2 - b**2*cos(q2)**2), -(d + b*cos(q2)) / (a*d - d**2 - b**2*cos(q2)**2)]
  - [-(d + b*cos(q2)) / (a*d - d**2 - b**2*cos(q2)**2), (a + 2*b*cos(q2)) / (a*d - d**2 - b**2*cos(q2)**2)]
equilibrium:
  x: [0, pi/2, 0, 0]
domain:
  q1: [-0.3, 0.3]
  q2: [pi/2 - 0.3, pi/2 + 0.3]
  dq1: [-0.5, 0.5]
  dq2: [-0.5, 0.5]
certificate: {rho: 0.1}
