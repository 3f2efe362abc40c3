"""Accuracy evaluations against ground truth: the core table, its held-out and run-selection
checks, and the real data sets (3DMatch, Oxford Radar RobotCar)."""
