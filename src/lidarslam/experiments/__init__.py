"""Experiments over the algorithms, scored with :mod:`lidarslam.eval`'s metrics: the matching benchmark and the
trapezoid platform (2D), the refinements the trapezoid compares (a pose graph over all pairs, virtual scans),
paired comparisons of methods, and the scoring of a depth run."""
