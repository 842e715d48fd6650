"""The problem itself: DH kinematics, studies and robot presets, the sampler, deviation and Pf.

Imports nothing else from ``app``.
"""
