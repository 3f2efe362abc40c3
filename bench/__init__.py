"""direg benches, run as modules from the repository root: ``python -m bench.<folder>.<script>``.

``bench.perf``: speed (latency, throughput, threads, I/O, the ROS node); ``bench.accuracy``:
scores against ground truth (the core table and its checks, the real data sets);
``bench.experiments``: one-off ablations behind a chosen option. Shared code: ``bench.common``.
See bench/README.md.
"""
