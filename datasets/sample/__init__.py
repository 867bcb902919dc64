"""Helpers of datasets/make_sample_session.py (the synthetic rig session): the rig and its
motions (:mod:`.scene`), the images (:mod:`.imaging`) and the tracker streams and bags
(:mod:`.recording`). The script loads this folder by path as a package; it is not part of the
installed ``pipelines`` distribution."""
