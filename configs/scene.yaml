# The paper's scene for the PyBullet Panda harness. Lengths in m, masses in kg, angles in rad,
# forces in N. World frame = robot base, z up, table top at z = 0. Poses: [x, y, z, yaw].
# Every key has a built-in default (tptorch/sim/config.py); this file spells them all out. A scene
# of your own needs only what differs, e.g. just an `objects:` section (which then replaces this
# object set): see "Your own skills and scene" in the README.

physics:
  time_step: 0.001          # simulation and control both run at 1 kHz
  gravity: -9.81
  solver_iterations: 50
  reference_rate_hz: 50     # rate of references given to SimEnv.track and of recordings

robot:
  urdf: franka_panda/panda.urdf        # relative to pybullet_data
  tcp_link: panda_grasptarget          # 0.105 m from panda_hand along its z, 7 mm short of the fingertips
  rest_joints: [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]   # null-space posture and IK seed
  reach: 0.85                          # max distance of the TCP from the shoulder (0, 0, 0.333)
  start: null               # [x, y, z, qw, qx, qy, qz, gripper] where plans start; null = home:
                            # centre of demonstrator.start_region, hand down, gripper open

controller:
  position_stiffness: 1500.0       # N/m   (stable range here: 1000-2000)
  position_damping: null           # N·s/m; null = 2·sqrt(stiffness)
  orientation_stiffness: 100.0     # N·m/rad (50-150)
  orientation_damping: 4.0         # N·m·s/rad (2-6; above ~8 it goes unstable at 1 ms)
  nullspace_stiffness: 10.0        # N·m/rad towards rest_joints
  nullspace_damping: 1.0           # N·m·s/rad
  pinv_damping: 0.01               # damping of the Jacobian pseudo-inverse in the null-space projector
  torque_limits: [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
  support_clearance: 0.002         # m; learned references are raised so the fingers' lowest point
                                   # stays this far above the table / platform under the TCP

gripper:
  force: 20.0               # per finger
  max_velocity: 0.1         # m/s per finger; without the cap the closing impact peaks above 200 N
  max_opening: 0.08         # finger distance
  squeeze: 0.01             # a reference opening w is commanded as (w - squeeze)·max/(max - squeeze)
  lateral_friction: 1.0

objects:                    # by name; shape box | slot | bin | urdf; with `mass` it can move, else static
  o:                        # the box
    shape: box
    size: [0.06, 0.04, 0.02]
    mass: 0.05
    lateral_friction: 1.0
    pose: [0.5, 0.0, 0.01, 0.0]           # box: its centre
    color: [0.85, 0.35, 0.1, 1.0]
  platform:                 # static post (a support surface), small enough that a side grasp's hand
    shape: box              # stays off its top wherever the box lies on it (docs/design.md, "The default scene's geometry")
    size: [0.085, 0.085, 0.05]
    lateral_friction: 1.0
    pose: [0.40, -0.30, 0.025, 0.0]
    color: [0.55, 0.55, 0.6, 1.0]
  b1:                       # tight slot for insert: pedestal + U-shaped walls, open towards -x (local)
    shape: slot
    pose: [0.55, 0.25, 0.05, 0.43]     # centre of the cavity at floor level; yaw = insertion direction
    inner: [0.045, 0.046]   # depth along the insertion direction, width (3 mm clearance per side)
    wall_height: 0.025
    wall_thickness: 0.01
    lip: 0.015              # floor plate in front of the opening
    lateral_friction: 0.5
    color: [0.2, 0.45, 0.8, 1.0]
  b2:                       # open bin for drop
    shape: bin
    pose: [0.30, 0.40, 0.0, 0.0]       # centre of the floor's underside
    inner: [0.14, 0.14]
    wall_height: 0.05
    wall_thickness: 0.008
    floor_thickness: 0.005
    lateral_friction: 0.8
    color: [0.25, 0.65, 0.3, 1.0]

success:
  lift_height: 0.03         # grasped: box raised at least this much
  rest_speed: 0.02          # m/s; at rest below this (and below 10x this in rad/s)
  place_position_tolerance: 0.02
  place_yaw_tolerance: 0.26
  max_contact_force: 25.0   # N; a skill fails if the robot presses on anything (bar its fingers on
                            # the box) harder: peak over the run of the normal force summed per
                            # (robot link, body) pair at each 1 ms step

camera:
  width: 640
  height: 480
  target: [0.4, 0.0, 0.1]
  distance: 1.1
  yaw: 50.0                 # degrees
  pitch: -35.0

demonstrator:
  # Regions the scripted demonstrator draws from: [x_min, x_max], [y_min, y_max].
  table_region: {x: [0.38, 0.60], y: [-0.12, 0.10], yaw: [-0.6, 0.6]}
  platform_region: {x: [0.397, 0.403], y: [-0.31, -0.29], yaw: [-0.2, 0.2]}   # on the post, clear of its rim
  side_region: {x: [0.397, 0.403], y: [-0.31, -0.29], yaw: [-0.2, 0.2]}       # grasp_side demos: the whole post top
  start_region: {x: [0.30, 0.50], y: [-0.15, 0.15], z: [0.25, 0.40]}
  central_start_region: {x: [0.38, 0.46], y: [-0.06, 0.06], yaw: [-0.6, 0.6]}   # drop starts where grasp_top ends for a box here
  top_grasp_height: 0.006   # top grasp: TCP this far above the box's centre. The fingers' collision
                            # meshes reach 8.25 mm past the TCP, so a box lying on a surface is
                            # gripped with its fingertips 7.75 mm clear of that surface
  side_pitch: 0.07          # side grasp: approach pitched down by this angle
  side_grip_depth: 0.010    # side grasp: fingertips this far past the box's rear face (in b1 they stop 8 mm short of its mouth)
  noise: 0.002              # amplitude of smooth path noise (m)
  dwell: [0.4, 0.6]         # s: pause after the gripper closed (grasps) / opened (translate, insert, drop)
  max_attempts_factor: 4    # give up after num x this many attempts
