# A second law on the same runtime: six robots reach a hexagon by consensus, without
# leaders and without a trajectory (docs/laws.md). Each robot listens to the positions of
# its two ring neighbours and its opposite robot:
#   e_i = Σ_j ((z_i − z_j) − (c_i − c_j)),   u_i = −k tanh(e_i) + ψ_i
# ψ is the containment law's unstable-focus field (the fleet's avoidance section), so every
# pair stays ≥ d apart. Claim: the formation error ‖(z_i − z̄) − (c_i − c̄)‖ < tolerance_m
# for t ≥ claims.transient_s and at the end.
version: 1
name: consensus6
rate_hz: 100            # Hz
duration_s: 30          # s

limits: {l: 0.15}       # m; unlimited speed and turn rate (as sim8)

robots:                 # no roles: the law has no leaders
  - {id: R1}
  - {id: R2}
  - {id: R3}
  - {id: R4}
  - {id: R5}
  - {id: R6}

law:
  kind: consensus
  settings:
    k: 1.0              # m/s; ‖ν_i‖ ≤ √2 k
    tolerance_m: 0.001  # m
    offsets:            # c_i, m: a hexagon of radius 0.6 m (neighbours 0.6 m apart > d + w)
      R1: [0.6, 0.0]
      R2: [0.3, 0.5196]
      R3: [-0.3, 0.5196]
      R4: [-0.6, 0.0]
      R5: [-0.3, -0.5196]
      R6: [0.3, -0.5196]
    neighbours:         # undirected: every edge listed both ways
      R1: [R2, R6, R4]
      R2: [R3, R1, R5]
      R3: [R4, R2, R6]
      R4: [R5, R3, R1]
      R5: [R6, R4, R2]
      R6: [R1, R5, R3]

avoidance: {d: 0.2, epsilon: 0.5, w: 0.1, rho_max: 50}

pose_source: {kind: sim}
robot_link: {kind: sim}

sim:
  initial:              # front point z(0) (m) and heading (rad): shuffled, some paths cross
    R1: {front: [-1.0, 0.8], theta: 0.0}
    R2: {front: [1.1, -0.6], theta: 2.0}
    R3: {front: [0.2, -1.2], theta: 1.0}
    R4: {front: [1.2, 0.9], theta: -2.5}
    R5: {front: [-0.4, 1.1], theta: -1.2}
    R6: {front: [-1.1, -0.9], theta: 0.6}

claims: {transient_s: 15}
