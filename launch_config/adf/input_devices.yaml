# AMBF input devices (haptic devices) of the sample scene: none. The tools are driven by the AMBF++
# plugin from tracker poses instead. AMBF's launch-file loader requires this file.
input devices: []
