"""Loaders for the real data in ``../shared/data``, one module per dataset.

``oxford`` (Oxford Radar RobotCar scans, GT by composing odometry), ``hires2019`` (Astyx HiRes2019
3+1D radar frames), ``threedmatch`` (gt.log and the demo fragment pairs). Each returns the shared
``Scan`` / ``ScanPair`` types; none copies data into the repository.
"""
