parent: drill_marker
child: drill_tip
transform_type: rigid
units: m
matrix:
- [1.0, 0.0, 0.0, 0.00231]
- [0.0, 1.0, 0.0, -0.00118]
- [0.0, 0.0, 1.0, 0.18422]
- [0.0, 0.0, 0.0, 1.0]
translation: [0.00231, -0.00118, 0.18422]
quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
method: pivot (algebraic one-step)
n_samples: 412
residuals: {rms_m: 0.00031}
covariance:
- [1.21e-08, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 1.21e-08, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 1.21e-08, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
note: 'example values: replace with `ambfpp calibrate pivot` (T_marker_tip, rotation identity)'
