"""direg_core.sparse"""
