# The article's experiment (control-law.md §6.2): 4 AmigoBots on a lemniscate of Gerono.
# R1 follows into the triangle R2, R3, R4; R4 is the main leader.
#   fleetctl run --fleet config/lab4.yaml --dry-run   # simulated poses and robots
#   fleetctl run --fleet config/lab4.yaml             # the lab: OptiTrack + AmigoBots
# The addresses below are loopback, where the fake lab answers on the same ports as the
# real hardware (rehearse with: python -m tools.fakelab --fleet config/lab4.yaml). In the
# lab, set pose_source.settings.server to the Motive PC and each robot's link to its
# serial port or wireless bridge. A lab run needs limits: set below, --limits overrides them.
version: 1
name: lab4
rate_hz: 100
duration_s: 72

limits:
  l: 0.15               # m
  v_max: 0.4            # m/s: within an AmigoBot's reach (the article's figures are unlimited)
  w_max: 0.8            # rad/s: an AmigoBot turns at ~0.87 rad/s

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
    # Setpoints/s written to each robot: 9600 baud carries 23.3 beside the SIPs. The
    # loop runs at 100 Hz and the link sends its newest command 20 times a second; a
    # 20 Hz loop was measured worse (tracking 62 mm vs 8 mm). The link warns
    # (aria.link_saturated requested_hz≈27) because the 100 Hz loop changes its setpoint
    # more often than that: expected here, nothing queues. Lower this, never raise it.
    command_rate_hz: 20

# What a lab run is judged by (control-law.md §7; sim8 keeps the article's 1 mm).
# Measured over the fake lab (python -m tools.fakelab) with OptiTrack-like noise
# (0.5 mm and 3 mrad std), 10 ms of extra network latency, ARIA at 20 setpoints/s and the
# limits above, 72 s: after 10 s the tracking error peaked at 8.1 mm (p95 1.9 mm), the
# leaders' formation errors at 22.7 mm (p95 3.2 mm; the peak when the loop host stalled),
# the containment error at 3.4 mm; final errors 0.8-1.5 mm; the follower inside the hull
# since 3.6 s; closest approach 0.351 m. The tolerances leave 2.2x (formation) to 6x
# (containment) of margin on those peaks. A hold (stale pose, lost link, overrun) stops
# robots and the errors grow while it lasts (11 cm after a 1 s overrun hold; 22 cm in a
# rehearsal on a loaded host): the law is then judged again recovery_s after the hold
# ends, and the hold itself is in the run's table of safety events.
claims:
  transient_s: 10       # s
  tracking_m: 0.02      # m, main leader R4
  formation_m: 0.05     # m, secondary leaders R2, R3
  containment_m: 0.02   # m, follower R1 (‖z_F − W z_L‖), and inside the hull
  recovery_s: 10        # s after a hold before errors count again (measured: back under
                        # the tolerances within 8 s of a 1 s overrun hold)

safety:
  geofence: {min: [-2.5, -2.0], max: [2.5, 2.0], margin: 0.15}   # m, the arena

sim:
  initial:               # a row at y = -1.0 m, all facing +y
    R1: {front: [-0.9, -1.0], theta: 1.5707963267948966}
    R2: {front: [-0.3, -1.0], theta: 1.5707963267948966}
    R3: {front: [0.3, -1.0], theta: 1.5707963267948966}
    R4: {front: [0.9, -1.0], theta: 1.5707963267948966}
