"""One-off experiments: the ablations behind a chosen option (gates, sigma, label quality,
the simulated world's difficulty)."""
