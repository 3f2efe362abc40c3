"""direg_core.training"""
