# Run config for trees/demo.yaml on the fake devices of executive.testing (no tissue model).
backend:
  type: fake
  options:
    lag: 50 ms
rate_hz: 10 Hz
autonomy: supervised
max_duration: 120 s
arms:
  psm1: {tool: pch}
  psm2: {tool: fbf}
