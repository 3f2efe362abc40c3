"""direg_core.io"""
