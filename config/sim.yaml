# Digital twin settings (sim/config.py validates them; unknown keys are errors).
# Quantities take units ("3 mm", "2 deg", "200 ms") or bare SI numbers.
anatomy:
  gallbladder_length: {low: "50 mm", high: "80 mm"}
  gallbladder_width: {low: "20 mm", high: "35 mm"}
  gallbladder_height: {low: "4 mm", high: "7 mm"}
  boundary_deviation: {low: "1.5 mm", high: "5 mm"}   # interface bow before any pull
  liver_radius: {low: "700 mm", high: "1000 mm"}       # gently curved (an ex vivo lobe on a tray)
  liver_extent: "150 mm"
  grid_length: 11        # flex vertices along the gallbladder
  grid_width: 5          # and across it
  texture_size: 256
  precut_attachments: 1  # fundus-end attachments cut by a previous round (shows liver bed)
tissue:
  gallbladder_mass: 0.03          # kg
  young: 3.0e4                    # Pa
  poisson: 0.3
  thickness: "2 mm"
  damping: 0.002                  # s (Rayleigh)
  vertex_radius: "0.8 mm"
  friction: 0.3
  attachment_slack: "20 mm"       # connective links: at most this much slack (tension-only)
  attachment_length: "3 mm"       # link rest length (longer where the interface bulges more)
  attachment_timeconst: "4 ms"   # a taut link's compliance (MuJoCo solref of its limit)
  attachment_damping_ratio: 1.0
  firm_neck_attachments: 1
grasp:
  max_vertices: 4
  half_width: "2.5 mm"
  half_gap: "4.5 mm"              # 9 mm jaws open at 60 deg span 9 mm at the tips
  half_length: "5 mm"
  hold_angle: "20 deg"
  release_margin: "5 deg"
  tear_force: 1.2                 # N
  tear_time: "30 ms"
  jaw_stiffness: 0.5              # N·m/rad
cut:
  r_cut: "1.5 mm"
  t_dwell: "200 ms"
  liver_contact: "1 mm"
  collateral_exclusion: "3 mm"
  burn_radius: "1 mm"
  burn_cell: "0.2 mm"
  power_cut: 30.0                 # W
  power_coag: 30.0                # W
  liver_bed: fossa                # bed over all the liver a freed vertex has left; or strand (docs/sim.md)
esu:
  keep_alive_timeout: "200 ms"
arms:
  psm2:                           # left arm, grasping
    tool: fbf
    # RCM on the left (world -y; the camera sees +y, the interface and the PCH, on the right).
    # At +30 mm it sat on the boundary's side, so the shaft crossed the interface in the view.
    base_offset: ["-90 mm", "-30 mm", "110 mm"]
    home_offset: ["-15 mm", "0 mm", "25 mm"]
    bias_translation: "3 mm"
    bias_rotation: "2 deg"
    noise_translation: "0.05 mm"
    noise_rotation: "0.03 deg"
    lag: "20 ms"
    max_speed: "100 mm/s"
    max_angular_speed: "2 rad/s"
    move_speed: "20 mm/s"
    move_angular_speed: "45 deg/s"
    jaw_lag: "30 ms"
    # measured_cf: the grasped tissue's load on the jaws, N per component (1 sigma). A sensor
    # at the tool's shaft resolves this; the dVRK's estimate from joint efforts does not
    # (docs/sim.md, "Forces").
    force_noise: 0.005
  psm1:                           # right arm, dissecting
    tool: pch
    base_offset: ["90 mm", "30 mm", "110 mm"]
    home_offset: ["15 mm", "20 mm", "25 mm"]
    bias_translation: "3 mm"
    bias_rotation: "2 deg"
    noise_translation: "0.05 mm"
    noise_rotation: "0.03 deg"
    lag: "20 ms"
    max_speed: "100 mm/s"
    max_angular_speed: "2 rad/s"
    move_speed: "20 mm/s"
    move_angular_speed: "45 deg/s"
    jaw_lag: "30 ms"
    force_noise: 0.005            # the hook holds nothing: its measured_cf is noise alone
camera:
  width: 640
  height: 512
  fovy: "50 deg"
  baseline: "5 mm"
  working_distance: {low: "80 mm", high: "120 mm"}
  tilt: {low: "20 deg", high: "34 deg"}
  azimuth: {low: "-14 deg", high: "14 deg"}
  # Half-field fraction kept clear round the gallbladder at rest; where the drawn distance
  # would crop it the camera backs off (up to the far working distance): 13 of seeds 0-120
  # and 2000-2009 (8 were cropped outright, 103 and 2005 among them).
  frame_margin: 0.05
  znear: "10 mm"
  zfar: "500 mm"
  depth: true
  labels: true
  keypoints: true
  keypoint_depth_tolerance: "3 mm"
  keypoint_cover_tolerance: "0.5 mm"
physics:
  timestep: "2 ms"
  control_period: "4 ms"
  iterations: 20
  settle_time: "400 ms"
  gravity: 9.81
