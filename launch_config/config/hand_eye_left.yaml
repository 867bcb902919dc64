parent: microscope_marker
child: microscope_left
transform_type: rigid
units: m
matrix:
- [-0.008723545132608868, -0.9993607455127331, -0.03466987292381998, 0.0312]
- [-0.9996192610877438, 0.0078076919932327845, 0.026464557584296163, -0.0764]
- [-0.026176948307873163, 0.03488753751661601, -0.9990483607430191, 0.1195]
- [0.0, 0.0, 0.0, 1.0]
translation: [0.0312, -0.0764, 0.1195]
quaternion_xyzw: [0.7040094323972476, -0.7098555483105101, -0.02160724644856726, 0.002991074957489732]
method: hand-eye (Park)
n_samples: 24
residuals: {rotation_rms_rad: 0.0009, translation_rms_m: 0.00062}
covariance:
- [2.5e-07, 0.0, 0.0, 0.0, 0.0, 0.0]
- [0.0, 2.5e-07, 0.0, 0.0, 0.0, 0.0]
- [0.0, 0.0, 2.5e-07, 0.0, 0.0, 0.0]
- [0.0, 0.0, 0.0, 6.4e-07, 0.0, 0.0]
- [0.0, 0.0, 0.0, 0.0, 6.4e-07, 0.0]
- [0.0, 0.0, 0.0, 0.0, 0.0, 6.4e-07]
note: 'example values: replace with `ambfpp calibrate hand-eye` (X = T_marker_camera, OpenCV camera frame)'
