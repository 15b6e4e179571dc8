"""A real (or simulated) arm behind one small interface, and the fixed-rate loop that runs a policy on it.

``interface.py`` (what a user implements), ``observation.py`` (robot observation -> policy
TensorDict: the same crop/FPS path as simulation), ``control.py`` (fixed-rate chunk execution,
safety stops, recording), ``realsense.py`` (optional RealSense camera). See docs/deployment.md.
"""
