"""direg_core.sim"""
