# The main job: the cholecystectomy dissection in the digital twin (make run).
backend:
  type: sim
  options:
    config: config/sim.yaml
    perception: oracle        # twin ground-truth masks and keypoints through the real pipeline
rate_hz: 10 Hz
autonomy: supervised
max_duration: 600 s
visual_correction: true
energy:
  max_continuous: 1 s
  min_off_gap: 250 ms
  max_per_round: 30 s
  max_total: 300 s
arms:
  psm1:                       # right arm, permanent cautery hook: dissection
    tool: pch
    bias_frame: tool          # the twin's bias is rigid in the instrument (docs/skills.md)
    limits:
      max_step: 0.5 mm
      max_speed: 20 mm/s
  psm2:                       # left arm, fenestrated bipolar forceps: grasp and pull
    tool: fbf
    bias_frame: tool
    limits:
      max_step: 0.5 mm
      max_speed: 20 mm/s
