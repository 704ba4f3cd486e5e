# The default machine: the paper's 2PRR Orthoglide (L = 1 m, sliders 0..1.5 m on the x and
# y axes from a common origin) with a table travelling -1..1 m. The paper does not give the
# table's axis; this one (45 degrees, origin (-0.5, -1.0)) lets all four strategies do the
# paper's circle within limits, see the README ("Choosing the table axis").
geometry:
  link_lengths: [1.0, 1.0]            # L_a (AC), L_b (BC), metres
  slider_a: {origin: [0.0, 0.0], direction_deg: 0.0}    # rho2 axis
  slider_b: {origin: [0.0, 0.0], direction_deg: 90.0}   # rho3 axis
  table:    {origin: [-0.5, -1.0], direction_deg: 45.0} # rho1 axis
  working_mode: [1, 1]                # sigma_a, sigma_b

joints:                               # metres, m/s, m/s^2, m/s^3; each may set soft_margin (m, default
                                      # 10 um): the planner keeps every pose that far inside min..max
  table:    {min: -1.0, max: 1.0, max_velocity: 1.0, max_acceleration: 5.0, max_jerk: 100.0}
  slider_a: {min: 0.0, max: 1.5, max_velocity: 2.0, max_acceleration: 20.0, max_jerk: 500.0}
  slider_b: {min: 0.0, max: 1.5, max_velocity: 2.0, max_acceleration: 20.0, max_jerk: 500.0}

drives:                               # CANopen node ids; counts per metre of joint travel; each may
                                      # set eds (its EDS or DCF, relative to this file; default the
                                      # project's), fatal_statusword_bits (e.g. [7, 11]),
                                      # quick_stop_deceleration (m/s^2, the E-stop's ramp,
                                      # 0x6085; default the joint's max_acceleration) and
                                      # homing: absolute (the default: the position is trusted) or
                                      # {method, position, speeds, acceleration} and a top-level
                                      # homing_order (see the README, "Commissioning")
  table:    {node_id: 1, counts_per_meter: 100000000, following_error: 0.002}
  slider_a: {node_id: 2, counts_per_meter: 100000000, following_error: 0.002}
  slider_b: {node_id: 3, counts_per_meter: 100000000, following_error: 0.002}

bus:
  interface: local                    # local (between processes of this machine), socketcan, virtual
                                      # (one process), or any python-can interface (pcan, kvaser, ...)
  channel: orthoglide
  simulated_drives: true              # on the local bus, run starts simulated drives in a process of their own
  bitrate: 1000000
  # options: {}                       # more keyword arguments for can.Bus (see the README)
  load_ceiling: 0.80                  # worst case 74.8 % at 1 Mbit/s, 1 ms, 3 drives: see the README
  heartbeat_period: 0.1               # s, produced by each drive
  controller_node_id: 127             # the controller's own heartbeat, which each drive consumes:
  controller_heartbeat_period: 0.1    # s; a drive faults 3 periods after the last one it got
  nmt_reset: communication            # at bring-up: communication (default), node or none
  feedback_timeout_cycles: 100         # cycles without a TPDO before the job stops (see README)

motion:
  cycle_time: 0.001                   # s, the CSP bus cycle
  waypoint_interval: 0.005            # s, spacing of the planned poses Ruckig follows
  path_tolerance: 10.0e-6             # m, largest deviation of the tool from the path
  singularity_margin: 0.02            # smallest |sin| between links / |cos| link-slider
  max_path_acceleration: 2.0          # m/s^2, tool along the path (time law)
  max_path_jerk: 50.0                 # m/s^3
  blend_tolerance: 20.0e-6            # m, how far a blended corner may leave the programmed path
                                      # (G64 P and Q where the program gives none; 0: exact stops)
  engage_z: 0.0                       # m, a program's Z at or below this is the tool cutting
  rate_reserve: 0.2                   # of the joints' acceleration and jerk, kept for hold/override ramps
  max_override: 1.5                   # feed override ceiling (the job's own limits may lower it)

servo:                                # how this computer runs the servo loop (see the README, "The servo's core")
  keep_core_awake: false              # true: its core only polls when idle (faster wake-ups, a third of its CPU;
                                      # here, a virtual machine whose other core is busy misses cycles with it)
  # busy_tail: 150.0e-6               # s spun before each cycle (default 100 us on a core kept awake, else 150 us)

home: [0.0, 0.75, 0.75]               # rho1, rho2, rho3 (m): the rest pose; jobs start with a move from it
# outputs:                            # optional: where spindle, coolant and tool-engaged events switch
#   spindle: {node_id: 2, object: '0x60FE:1', bit: 16, settle: 2.0}   # (see the README, "Tool outputs")
