"""direg_core.evaluation"""
