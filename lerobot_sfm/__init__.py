"""Sparse Compositional Flow Matching: trajectories composed from a learned dictionary of motion primitives.

Pure torch. ``model.SFMModel`` is the joint model, ``forecast.Forecaster`` forecasts trajectories,
``library.load_library`` reads a primitive library; the LeRobot plugin lives in
``lerobot_policy_sfm`` and the TorchRL layer in ``lerobot_sfm.rl``.
"""
