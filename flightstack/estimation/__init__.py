"""State estimation: ``truth`` (the sensors as they come, and the motor observer), and an error-state EKF (PX4 EKF2's structure) with SymForce-generated Jacobians.

``kernels``: compiled nominal step, covariance prediction, replay and gated fusion;
``ekf``: the filter with its fusion-horizon buffer; ``stage``: the flight stack's estimator stage;
``generated``: SymForce output (committed); ``derivation``: the generator (needs the dev extra).
"""

from flightstack.estimation.ekf import EkfParams, ErrorStateEKF, Fusion, RejectReason
from flightstack.estimation.stage import EkfEstimator

__all__ = ["EkfEstimator", "EkfParams", "ErrorStateEKF", "Fusion", "RejectReason"]
