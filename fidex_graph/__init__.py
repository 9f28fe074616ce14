"""fidex_graph: robot state from camera images of a robot wearing a fiducial exoskeleton.

One subpackage per layer. Data flows one way through the first four, each arrow a small typed
value crossing one boundary:

    image --vision--> BoardObservation per board --graph--> frame factors --solve--> estimate

    model       the robot before any image: URDF kinematics, the exoskeleton's boards, robot.toml
                (`load_robot`)
    vision      image -> marker detections -> board observations with their PnP poses; the camera
                and its calibration (`detect_markers`, `group_by_board`, `CameraIntrinsics`)
    graph       board observations -> GTSAM factors: keys, the factors with their Jacobians, what
                one image adds to any graph (`frame_graph`), the settings (`EstimatorConfig`)
    solve       factors -> estimate, through five entry points:
                  estimate_frame    one image alone (`fidex estimate`); beside it estimate_views,
                                    several cameras' images of one instant in one graph
                  FixedLagTracker   each frame from the frames up to it (`fidex serve`)
                  solve_batch       one graph over every frame of a recording
                  EpisodeSmoother   the tracker's pass, then the batch (`fidex smooth`)
                  fit_motor_map     a recording's raw servo readings -> URDF angles

Beside the flow, importing from it and never imported by it:

    synthetic   worlds with a known truth for tests and benchmarks; never imports graph or solve
    design      where to put an arm's boards (`design_layout`, `fidex design`)
    recordings  videos, image folders and LeRobotDatasets read as episodes (`open_recording`)

Each layer imports only those listed above it. Nothing here talks to a network or a serial port:
fidex.service runs the solves as processes on Zenoh, fidex.tools is the `fidex` command, and the
repository's scripts/ (not installed) measure. docs/architecture.md has the whole picture.
"""
