"""The method: screw math, factors, the online articulation estimator; later flow, segmentation, motion, control.

Never imports ``sim`` or ``app``: everything here must run on a real robot's data.
"""
