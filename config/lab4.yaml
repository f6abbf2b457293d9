# The article's experiment (control-law.md §6.2): 4 AmigoBots on a lemniscate of Gerono.
# R1 follows into the triangle R2, R3, R4; R4 is the main leader.
#   fleetctl run --fleet config/lab4.yaml --dry-run   # simulated poses and robots
#   fleetctl run --fleet config/lab4.yaml --limits 0.4 0.8   # the lab: OptiTrack + AmigoBots
# The addresses below are loopback, where the fake lab answers on the same ports as the
# real hardware (rehearse with: python -m tools.fakelab --fleet config/lab4.yaml). In the
# lab, set pose_source.settings.server to the Motive PC and each robot's link to its
# serial port or wireless bridge. A lab run needs limits (here or --limits 0.4 0.8).
version: 1
name: lab4
rate_hz: 100
duration_s: 72

limits:
  l: 0.15               # m
  v_max: null           # m/s; the article's figures are unlimited (set 0.4 for the lab)
  w_max: null           # rad/s (set 0.8 for the lab: an AmigoBot turns at ~0.87 rad/s)

robots:
  # body: the Motive rigid body (name or streaming id); link: /dev/ttyUSB0 or socket://bridge:port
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

pose_source:
  kind: natnet
  settings:
    server: 127.0.0.1     # the Motive PC (its command port 1510): set to yours
    multicast: null       # as Motive reports it (239.255.42.99:1511 by default)
    up_axis: y            # Motive's default
robot_link:
  kind: aria
  settings:
    baud: 9600            # AmigoBot's serial rate (also behind a wireless bridge)
    command_rate_hz: 20   # setpoints/s; 9600 baud carries about 23

safety:
  geofence: {min: [-2.5, -2.0], max: [2.5, 2.0], margin: 0.15}   # m, the arena

sim:
  initial:               # a row at y = -1.0 m, all facing +y
    R1: {front: [-0.9, -1.0], theta: 1.5707963267948966}
    R2: {front: [-0.3, -1.0], theta: 1.5707963267948966}
    R3: {front: [0.3, -1.0], theta: 1.5707963267948966}
    R4: {front: [0.9, -1.0], theta: 1.5707963267948966}
