# Two fixed cameras viewing the work area (robot base at the origin, nail at x = 0.65) from
# either side: a stereo pair, the standard UVS set-up (one camera cannot observe depth along
# its viewing ray). Move or add cameras here; see covgs_sim/cameras.py for the format.
near: 0.05
far: 4.0
cameras:
  - name: left
    width: 640
    height: 480
    K: [[620.0, 0.0, 320.0], [0.0, 620.0, 240.0], [0.0, 0.0, 1.0]]
    look_at: {eye: [1.2, 0.5, 0.58], target: [0.6, 0.0, 0.21], up: [0, 0, 1]}
  - name: right
    width: 640
    height: 480
    K: [[620.0, 0.0, 320.0], [0.0, 620.0, 240.0], [0.0, 0.0, 1.0]]
    look_at: {eye: [1.2, -0.5, 0.58], target: [0.6, 0.0, 0.21], up: [0, 0, 1]}
