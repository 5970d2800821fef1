# One camera, the paper's set-up: in front of the work area, looking down at it.
near: 0.05
far: 4.0
cameras:
  - name: front
    width: 640
    height: 480
    K: [[620.0, 0.0, 320.0], [0.0, 620.0, 240.0], [0.0, 0.0, 1.0]]
    look_at: {eye: [1.35, 0.12, 0.6], target: [0.6, 0.0, 0.21], up: [0, 0, 1]}
