# Parameter defaults of the bi-rotor graph (ros__parameters layout), for every node the launch
# files start. The launch arguments override the run-specific ones (tail, start, goal, duration,
# mode, out, ...); edit this file for the rest, or pass your own with params_file:=...
# Node names as the launch files name them, in any namespace (/** wildcard).
# SI units; "sim seconds" run on the simulator's /clock, "wall seconds" on the steady clock.

/**/sim:
  ros__parameters:
    use_sim_time: true
    tail: false                # the vehicle with the torque-actuated tail (Table 4.2)
    vehicle_json: ""           # JSON object of VehicleParams fields overriding Table 4.2; "" = as specified
    dt: 0.01                   # s, control and physics step (thesis)
    substeps: 10               # pymunk sub-steps per control step
    iterations: 10             # pymunk solver iterations
    mode: lockstep             # lockstep | realtime
    start: [2.0, 0.0]          # [p_x, p_y] m, or the full state vector
    goal: [0.0, 0.0]           # [g_x, g_y] m (terminates when 5 m away from it, Eq. 4.20)
    duration: 4.0              # sim seconds, 0 = forever
    lockstep_timeout: 1.0      # wall seconds to wait for a controller's answer (then: zero-order hold, late step)
    command_timeout: 0.1       # sim seconds: an older command cuts the motors (ESC signal loss)
    wait_for_subscribers: 1    # state subscribers to wait for before the first step: count them all (controllers
                               # + 1 with a recorder: the launch files do), or the run may start without one
    wait_for_recorder: false   # also wait for subscribers of rotor_thrust, odom, /clock, /diagnostics (a recorder)
    settle_time: 0.0           # wall seconds the graph must stay matched before the first step
    exit_when_done: false      # exit after duration (the launch files end the launch with it)
    stop_on_exit: true         # end the run when the vehicle leaves the 10 m box (Eq. 4.20)
    diagnostics_period: 1.0    # sim seconds between /diagnostics reports
    recorder_max_lag: 2.0      # lockstep: sim seconds the sim may run ahead of recorder/progress (0 = never wait)
    realtime_priority: 0       # 1..99: SCHED_FIFO for every thread (needs CAP_SYS_NICE; birotor fly: 10 in realtime)

# One controller node per mux source, named after its controller (pd, policy).
/**/pd:
  ros__parameters:
    use_sim_time: true
    controller: pd
    tail: false
    vehicle_json: ""
    # "" = the shipped gains, controller_nodes/config/pd_gains_no_tail.yaml or pd_gains_tail.yaml
    # (node pd_controller, ros__parameters layout; written by `birotor tune-pd`).
    gains_file: ""
    policy_file: ""
    goal: [0.0, 0.0]
    dt: 0.01                   # s, the control step (the policy's rotor-speed estimate; PD ignores it)
    output: controllers/pd/cmd  # relative topic prefix: <output>/thrust, <output>/tail_torque
    wait_for_subscribers: 1    # readers (the mux) each command topic must match before the state is subscribed
    realtime_priority: 0       # 1..99: SCHED_FIFO for every thread (birotor fly: 10 in realtime)

/**/policy:
  ros__parameters:
    use_sim_time: true
    controller: policy
    tail: false
    vehicle_json: ""
    gains_file: ""
    policy_file: ""            # required: a policy .npz (or its .json), or a shipped policy's name
    goal: [0.0, 0.0]
    dt: 0.01
    output: controllers/policy/cmd
    wait_for_subscribers: 1
    realtime_priority: 0

/**/mux:
  ros__parameters:
    use_sim_time: true
    sources: [pd]              # controller names, highest priority first
    tail: false
    select: ""                 # "" = by priority; live: topic mux/select (std_msgs/String) or this parameter
    swap_at: -1.0              # sim seconds of a scheduled swap to swap_to; < 0 = none
    swap_to: ""
    output: cmd                # relative prefix: forwards to cmd/thrust, cmd/tail_torque (the simulator's input)
    wait_for_sources: true
    wait_for_subscribers: 0    # readers each output must match before the first forward (launch: sim + recorder)
    wait_for_recorder: false   # also a /diagnostics reader besides its own (the recorder's) before the first forward
    realtime_priority: 0       # 1..99: SCHED_FIFO for every thread (birotor fly: 10 in realtime)
    pd:
      topic: controllers/pd/cmd
      priority: 2              # the higher, the earlier it is chosen when the selected source is dead
      timeout: 0.5             # wall seconds without a message: the source is dead, fall back
    policy:
      topic: controllers/policy/cmd
      priority: 1
      timeout: 0.5

/**/recorder:
  ros__parameters:
    use_sim_time: true
    out: birotor_run.mcap      # the run file (MCAP, rosbag2-compatible); refused if it exists with content
    tail: false
    metadata_file: ""          # JSON run description (runlog.metadata.run_metadata); the launch files pass metadata_json
    metadata_json: ""
    wait_for_publishers: true
    nice: 0                    # >0: lower the recorder's CPU priority to this niceness (birotor fly: 10 in lockstep)
