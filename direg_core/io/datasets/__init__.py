"""direg_core.io.datasets"""
