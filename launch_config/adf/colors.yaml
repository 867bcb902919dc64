# Named colours for the AMBF launch file's `color config` (RGBA, 0-255). The sample bodies set their
# colours inline (`color rgba`, 0-1), so nothing refers to these names; AMBF's launch-file loader
# (ADF 1.0) only requires the file to exist.
purple: {r: 123, g: 44, b: 191, a: 255}
amber: {r: 244, g: 161, b: 0, a: 255}
bone: {r: 227, g: 218, b: 201, a: 255}
steel: {r: 170, g: 178, b: 189, a: 255}
