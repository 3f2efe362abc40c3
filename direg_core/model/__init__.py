"""direg_core.model"""
