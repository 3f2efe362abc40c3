"""direg_core.evaluation: metrics (one definition each), baselines and the evaluation runner."""
