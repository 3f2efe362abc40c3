"""direg_core.solvers"""
