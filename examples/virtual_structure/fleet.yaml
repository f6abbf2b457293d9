# Four robots keep a square around a point that drives a circle, with the
# virtual_structure law of this package (install it first: see README.md).
version: 1
name: square4
rate_hz: 100
duration_s: 40

limits: {l: 0.15}

robots:
  - {id: A}
  - {id: B}
  - {id: C}
  - {id: D}

law:
  kind: virtual_structure
  settings:
    k: 1.0
    tolerance_m: 0.001     # m
    offsets:               # m, around m(t): a square of side 0.7 m
      A: [0.35, 0.35]
      B: [-0.35, 0.35]
      C: [-0.35, -0.35]
      D: [0.35, -0.35]

trajectory: {kind: circle, center: [0.0, 0.0], radius: 1.0, period: 40}

avoidance: {d: 0.2, epsilon: 0.5, w: 0.1, rho_max: 50}

pose_source: {kind: sim}
robot_link: {kind: sim}

sim:
  initial:
    A: {front: [-0.5, -0.8], theta: 0.0}
    B: {front: [0.6, -0.9], theta: 1.5}
    C: {front: [1.4, 0.6], theta: 3.0}
    D: {front: [0.2, 0.9], theta: -1.0}

claims: {transient_s: 15}
