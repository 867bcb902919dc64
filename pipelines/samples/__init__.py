"""Sample data and the demo, outside the library core: nothing else in ``pipelines`` (nor
``ambf_plugin``) imports this package, and it may import any of them.

- :mod:`.demo` and :mod:`.cli`: ``ambfpp demo``, the whole chain on the sample rig session, judged
  against its ground truth (the ``demo`` subcommand is added through the ``ambfpp.commands`` entry
  point, like the plugin's, so :mod:`pipelines.cli` never imports the demo);
- :mod:`.rig_session` (with :mod:`.rig`): the generator of the synthetic rig session (ROS 1 bags,
  images, TUM files and ground truth), cached on first use (:func:`.rig_session.cache_root`);
- :mod:`.haptic_tracker`: the generator of the recorded haptic → tracker sample, whose files ship
  in ``data/haptic_tracker/`` (package data: :data:`.haptic_tracker.SAMPLE_DIR`);
- :mod:`.synthetic_dataset`: sessions and sphere labels for tests and benchmarks of the packager
  (no OpenGL); :mod:`.synthetic_video`: interlaced board sequences for the deinterlacer's tests.

The other synthetic generators stay beside the code they exercise (:mod:`pipelines.camera.synthetic`,
:mod:`pipelines.calibration.hand_eye_synthetic`).
"""
