"""Performance benches: latency, throughput, thread counts, I/O, the register node."""
