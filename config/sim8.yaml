# The article's numerical simulation (control-law.md §6.1): 8 robots, 72 s.
# Followers R1–R4 converge into the hull of the diamond R5–R8 that follows the lemniscate.
version: 1
name: sim8
rate_hz: 100            # Hz, zero-order hold between ticks
duration_s: 72          # s, default for --duration

limits:
  l: 0.15               # m, front-point distance
  v_max: null           # m/s; none (the article's simulation is unlimited)
  w_max: null           # rad/s

robots:
  - {id: R1, role: follower}
  - {id: R2, role: follower}
  - {id: R3, role: follower}
  - {id: R4, role: follower}
  - {id: R5, role: leader}
  - {id: R6, role: leader}
  - {id: R7, role: leader}
  - {id: R8, role: main_leader}

graph:
  # secondary leaders: neighbour -> formation vector c_ji (m, trajectory frame: x forward)
  R5: {R8: [-0.6, -0.6]}
  R6: {R8: [-1.2, 0.0]}
  R7: {R8: [-0.6, 0.6]}
  # followers: the neighbours they listen to (weight 1)
  R1: [R8, R7, R2]
  R2: [R7, R6, R3]
  R3: [R6, R5, R4]
  R4: [R5, R8, R1]

trajectory:
  kind: lemniscate      # m(t) = c + [a sin wt, b sin wt cos wt]
  center: [0.0, 0.0]
  a: 2.0
  b: 2.0
  period: 72            # s per lap

formation:
  rotation: trajectory_heading
  scaling: {kind: cosine, amplitude: 0.25, period: 72}   # s = 1 + 0.25 (1 - cos 2πt/72)

gains: {k_m: 1.0, k_f: 2.0, k_c: 3.0}

avoidance: {d: 0.2, epsilon: 0.5, w: 0.1, rho_max: 50}

feedforward: nominal
followers: decentralized

pose_source: {kind: sim}
robot_link: {kind: sim}

sim:
  initial:               # front point z(0) (m) and heading (rad)
    R1: {front: [1.2, 1.6], theta: 0.0}
    R2: {front: [-1.6, 1.4], theta: -1.0}
    R3: {front: [-1.4, -1.5], theta: 2.5}
    R4: {front: [1.5, -1.2], theta: 1.6}
    R5: {front: [0.6, 0.2], theta: -2.0}
    R6: {front: [-0.6, 0.5], theta: 0.7}
    R7: {front: [0.2, -0.6], theta: 3.0}
    R8: {front: [-0.9, -0.4], theta: 0.3}

# The article's claims (control-law.md §7): errors below 1 mm after a 10 s transient and
# at the end; followers inside the leaders' hull continuously since some t < 10 s.
claims: {transient_s: 10, tracking_m: 0.001, formation_m: 0.001, containment_m: 0.001}
