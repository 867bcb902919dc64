parent: pointer_marker
child: pointer_tip
transform_type: rigid
units: m
matrix:
- [1.0, 0.0, 0.0, -0.00042]
- [0.0, 1.0, 0.0, 0.00063]
- [0.0, 0.0, 1.0, 0.13951]
- [0.0, 0.0, 0.0, 1.0]
translation: [-0.00042, 0.00063, 0.13951]
quaternion_xyzw: [0.0, 0.0, 0.0, 1.0]
method: pivot (algebraic one-step)
n_samples: 356
residuals: {rms_m: 0.00024}
covariance:
- [8.100000000000001e-09, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 8.100000000000001e-09, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 8.100000000000001e-09, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
note: 'example values: replace with `ambfpp calibrate pivot`'
