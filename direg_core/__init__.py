"""direg_core: unsupervised point-cloud registration by self-distillation (DiReg), without ROS."""
__version__ = "0.1.0"
