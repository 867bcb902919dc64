"""Parts of the synthetic rig session of :mod:`pipelines.samples.rig_session`: the rig and its
motions (:mod:`.scene`), the images (:mod:`.imaging`) and the tracker streams and bags
(:mod:`.recording`)."""
