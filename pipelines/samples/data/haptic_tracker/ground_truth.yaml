parent: tracker
child: haptic
transform_type: affine
units: m
matrix:
- [0.35065383993649835, -0.48503802012212793, -0.8063460499879251, 0.412]
- [0.14154877011567976, 0.8624151839598787, -0.473890346081661, -0.153]
- [0.9386958134648982, 0.055454210944298345, 0.37051718929015154, 1.347]
- [0.0, 0.0, 0.0, 1.0]
translation: [0.412, -0.153, 1.347]
quaternion_xyzw: [0.1634440910403976, -0.5373170013298608, 0.194809958467459, 0.8041303061493027]
method: ground truth
n_samples: 408
residuals: {}
generator:
  module: pipelines.samples.haptic_tracker
  seed: 20180611
  groups: 68
  points_per_group: 6
  sigma_haptic_mm_per_axis: 0.06
  sigma_tracker_mm_per_axis: 0.05
  outlier_rows: [53, 121, 132, 198, 391]
  outlier_groups: [g09, g21, g23, g34, g66]
  outlier_mm_range: [0.8, 2.5]
