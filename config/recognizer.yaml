# Parameters of the recognizer (ros2 run ocr_nodes recognizer --ros-args --params-file ...)
# Ranges are in the parameter descriptors (ros2 param describe); out-of-range values are
# refused at start-up (exit 2) and at run time. particles, obs_std, likelihood,
# mode_proposal, process_std_*, mean_dwell_steps and nominal_rate apply at run time (every
# body's filter restarts).
/**:   # any node that loads this file, in any namespace (-r __ns:=/lab1)
  ros__parameters:
    primitives_file: ""        # primitive library YAML; "" = the shipped config/primitives.yaml
    particles: 1000            # particles per body (N_s; 1000 in thesis sec. 4.3)
    seed: 0                    # random seed; body b uses seed + crc32(b)
    obs_std: 0.025             # m; hand observation noise per axis (Sigma_n = obs_std^2 I)
    likelihood: mixture        # p(y | x): mixture (Gaussian + uniform outliers), student_t
                               #    (multivariate t, 4 dof) or gaussian; ocr fit-noise ranks them
    velocity_window: 0.0       # s; observe the hand's mean velocity over this window beside its
                               #    position (noise sqrt(2) obs_std / window); 0 = position only
    mode_proposal: prior       # next modes: prior (drawn from the switching chain) or all
                               #    (every mode of every particle, chosen with the frame; K x solves)
    process_std_q: 0.05        # rad/sqrt(s); joint-angle process noise (Sigma_w)
    process_std_qd: 0.6        # rad/s/sqrt(s); joint-velocity process noise (Sigma_w)
    mean_dwell_steps: 0.0      # tau of eq. (4.2), steps at the library's step_rate_hz; 0 = library (10)
    height: 0.0                # m; subject height; 0 = library default
    mass: 0.0                  # kg; subject mass; 0 = library default (70 kg, sec. 4.3)
    nominal_rate: 30.0         # Hz; frame rate assumed for a body's first step
    rest_mode: true            # append the rest mode ("rest": a reach back to the relaxed stance)
    plan_path: joint           # plans: joint (the joints' cubics), hand (straight hand
                               #    paths; ~10x the step cost, compiles ~2.5 min per height)
                               #    auto (each mode the family of its cheaper plan from rest)
                               #    or both (each mode on both families, summed)
    solver_threads: 1          # threads of a step's chord solves (wall time only; > 1 for one
                               #    body per process on free cores)
    body_id: ""                # only this body (one recognizer per body); "" = all bodies
    max_bodies: 4              # bodies tracked at once by this process
    side: r                    # arm modelled: r or l
    body_timeout: 5.0          # s; a body unseen this long (while the node runs) is dropped
    min_interval: 0.003        # s; frames of a body closer than this are dropped as bursts
                               #    (120 Hz trackers send a frame every 8.3 ms)
    max_clock_jump: 5.0        # s; a frame further from its body's clock is rejected;
                               #    3 frames in a row that follow each other restart the body
    joint_naming: model        # model (r_shoulder_z, ...) or ros4hri (r_y_shoulder_<id>, ...)
    input_queue_depth: 100     # skeleton subscription depth (0.8 s of a 120 Hz body)
    input_reliable: false      # true (with a large depth) to replay bags without loss
    diagnostics_period: 1.0    # s between /diagnostics messages
    max_fold: 8                # frames of a body folded into one filter step when they arrive
                               #    while a step runs (all in the likelihood); 1 = step per frame
    min_particles: 200         # particles a body may be cut to when folded steps cannot keep
                               #    up (WARN on /diagnostics); >= particles = never cut
