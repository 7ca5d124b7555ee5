"""The estimator's old address, kept for code outside this repository (``from pipeline.estimator import
ArticulationEstimator``): it lives in :mod:`pipeline.estimation.estimator`."""

from pipeline.estimation.estimator import ArticulationEstimate, ArticulationEstimator, EstimatorConfig

__all__ = ["ArticulationEstimate", "ArticulationEstimator", "EstimatorConfig"]
