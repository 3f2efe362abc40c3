"""From relative poses to a fleet map: the pose graph of a fleet's drives (registration edges
and GNSS priors), its g2o text form, a robust GTSAM optimisation and ``direg align``."""
