# The article's experiment (control-law.md §6.2): 4 AmigoBots on a lemniscate of Gerono.
# R1 follows into the triangle R2, R3, R4; R4 is the main leader.
# Until the lab adapters are configured, this runs on the simulated adapters; the lab's
# real settings are in the comments of pose_source and robot_link below.
version: 1
name: lab4
rate_hz: 100
duration_s: 72

limits:
  l: 0.15               # m
  v_max: null           # m/s (AmigoBot: set to 0.5 for the lab)
  w_max: null           # rad/s (2.0 for the lab)

robots:
  - {id: R1, role: follower,    body: amigo1, link: "socket://127.0.0.1:8101"}
  - {id: R2, role: leader,      body: amigo2, link: "socket://127.0.0.1:8102"}
  - {id: R3, role: leader,      body: amigo3, link: "socket://127.0.0.1:8103"}
  - {id: R4, role: main_leader, body: amigo4, link: "socket://127.0.0.1:8104"}

graph:
  R2: {R4: [-0.8, 0.5]}
  R3: {R4: [-0.8, -0.5]}
  R1: [R2, R3, R4]

trajectory:
  kind: lemniscate
  center: [0.0, 0.0]    # m, the lab's centre in the control frame
  a: 1.2
  b: 1.2
  period: 72

formation:
  rotation: trajectory_heading
  scaling: {kind: cosine, amplitude: 0.125, period: 72}   # 1 -> 1.25 -> 1

gains: {k_m: 1.0, k_f: 2.0, k_c: 3.0}

avoidance: {d: 0.2, epsilon: 0.5, w: 0.1, rho_max: 50}

# In the lab:
#   pose_source: {kind: natnet, settings: {server: 192.168.0.106, multicast: true}}
#   robot_link:  {kind: aria, settings: {baud: 9600}}
#   and each robot's link: /dev/ttyUSB0 or socket://<bridge>:8101
pose_source: {kind: sim}
robot_link: {kind: sim}

sim:
  initial:               # a row at y = -1.0 m, all facing +y
    R1: {front: [-0.9, -1.0], theta: 1.5707963267948966}
    R2: {front: [-0.3, -1.0], theta: 1.5707963267948966}
    R3: {front: [0.3, -1.0], theta: 1.5707963267948966}
    R4: {front: [0.9, -1.0], theta: 1.5707963267948966}
